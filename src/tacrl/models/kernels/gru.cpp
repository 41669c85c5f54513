// Fused GRU layer: forward and backward of one layer over a window, from a zero hidden state,
// for M independent weight sets at once (M = 1 for a single run, the population size under
// vmap). Tensors are feature-major, [M, features, T, B], so each time step of a member is the
// input and hidden projections (gru_cells.cpp's register-blocked matmul) plus one pass of the
// row kernels over contiguous rows; torch's matmuls do only the weight gradients.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

#include "gru_cells.h"

using at::Tensor;

namespace {

void check_inputs(const Tensor& x, const Tensor& w_ih, const Tensor& w_hh, const Tensor& b_ih,
                  const Tensor& b_hh) {
  TORCH_CHECK(x.dim() == 4, "fused GRU: x must be [M, B, T, D], got ", x.sizes());
  for (const Tensor* t : {&x, &w_ih, &w_hh, &b_ih, &b_hh}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                "fused GRU: float32 CPU tensors only");
  }
  const int64_t M = x.size(0), D = x.size(3), H = w_hh.size(2);
  TORCH_CHECK(w_ih.sizes() == at::IntArrayRef({M, 3 * H, D}), "fused GRU: w_ih shape ",
              w_ih.sizes());
  TORCH_CHECK(w_hh.sizes() == at::IntArrayRef({M, 3 * H, H}), "fused GRU: w_hh shape ",
              w_hh.sizes());
  TORCH_CHECK(b_ih.sizes() == at::IntArrayRef({M, 3 * H}) && b_hh.sizes() == b_ih.sizes(),
              "fused GRU: bias shapes ", b_ih.sizes(), " ", b_hh.sizes());
}

// Members are independent; split them over threads when there is enough work per thread.
int64_t member_grain(int64_t M, int64_t work_per_member) {
  const int64_t min_work = 16384;
  return std::max<int64_t>(1, std::min<int64_t>(M, (min_work + work_per_member - 1) / work_per_member));
}

// Column chunks. With fewer members than threads (a single run: M = 1), each member's B windows
// are split into chunks of columns that run on separate threads through the whole window: the
// windows are independent, and a window's arithmetic does not depend on the chunk that holds it
// (the row kernels and the matmul of gru_cells.cpp treat every column alone, in the same order,
// and chunks start at multiples of the matmul's block width, so a column keeps its place in its
// register blocks too), so the results are the same bits whatever the split (tested). Only
// where a chunk has enough work to pay for a second thread: W_hh's multiply-adds of a step.
constexpr int64_t kMinChunkWork = 120'000;

struct Chunks {
  int64_t count, width;  // chunks per member, columns per chunk (the last may be narrower)
};

Chunks column_chunks(int64_t M, int64_t B, int64_t H) {
  const int64_t threads = at::get_num_threads();
  int64_t count = 1;
  if (M < threads && !at::in_parallel_region()) {
    const int64_t wanted = (threads + M - 1) / M;
    const int64_t by_width = B / 64;  // chunks of at least 64 columns
    const int64_t by_work = B * 3 * H * H / kMinChunkWork;
    count = std::max<int64_t>(1, std::min({wanted, by_width, by_work}));
  }
  if (count == 1) return {1, B};
  const int64_t align = rows_matmul_block();
  const int64_t width = ((B + count - 1) / count + align - 1) / align * align;
  return {(B + width - 1) / width, width};
}

// Runs the enclosed ATen calls (the projections and weight gradients) on one thread when the
// layer is small: then two threads cost more than they give, as the second core must first
// fetch operands that sit in the first one's cache (measured, 2-core Xeon, H 30, T 8: a
// backward pass of 128 windows 340 us with two threads, 224 with one; 256 windows 566 vs 462;
// from about 512 windows, or H 64 x T 16, two threads win). Members that parallel_for splits
// over threads keep them. at::set_num_threads is process-wide and cheap (0.2 us a pair).
class SmallLayerOnOneThread {
 public:
  SmallLayerOnOneThread(int64_t M, int64_t B, int64_t T, int64_t H)
      : previous_(at::get_num_threads()) {
    const bool members_split = member_grain(M, 3 * H * B) < M;
    const bool small = M * 3 * H * H * T * B < 8'000'000;  // multiply-adds of W_hh over the window
    restore_ = previous_ > 1 && small && !members_split;
    if (restore_) at::set_num_threads(1);
  }
  ~SmallLayerOnOneThread() {
    if (restore_) at::set_num_threads(previous_);
  }
  SmallLayerOnOneThread(const SmallLayerOnOneThread&) = delete;
  SmallLayerOnOneThread& operator=(const SmallLayerOnOneThread&) = delete;

 private:
  int previous_;
  bool restore_;
};

}  // namespace

// Step t's inputs of columns [b0, b0 + w) of member m, feature-major: xs[d * w + b] = x[m, b0 + b,
// t, d] (x: [M, B, T, D] with any strides), by blocks of 16 windows so that the rows read stay
// in the L1 cache.
void gather_step(const float* x, int64_t m, int64_t t, int64_t b0, int64_t w, int64_t D,
                 const int64_t* stride, float* xs) {
  const float* xm = x + m * stride[0] + t * stride[2];
  for (int64_t bb = 0; bb < w; bb += 16) {
    const int64_t be = std::min(w, bb + 16);
    for (int64_t d = 0; d < D; ++d) {
      const float* col = xm + d * stride[3];
      float* row = xs + d * w;
      for (int64_t b = bb; b < be; ++b) row[b] = col[(b0 + b) * stride[1]];
    }
  }
}

// x: [M, B, T, D] (any strides); w_ih: [M, 3H, D]; w_hh: [M, 3H, H]; b_ih, b_hh: [M, 3H].
// Returns the states [M, H, T, B], the saved gates [M, 4H, T, B] (r, z, n, W_hn h + b_hn) and
// x feature-major [M, D, T, B] (for the weight gradient), each only when asked for (else an
// empty tensor): the backward pass needs all three (for_backward), a next layer the states
// (keep_states); and the last state [M, B, H].
//
// Each step's input projection W_ih x_t is computed in the time loop, per column chunk, by the
// same register-blocked matmul as the hidden one, from the step's inputs gathered into a
// contiguous scratch: no [M, 3H, T, B] projection and no transposed copy of x go through
// memory, and a forward pass without gradients writes nothing but the last state. (At the
// Meta-World preset's B 1028 x h 15 x 44 features, the batched matmul and the transposed copy
// took more time than the whole recurrence.)
std::vector<Tensor> gru_forward(const Tensor& x_in, const Tensor& w_ih_in, const Tensor& w_hh_in,
                                const Tensor& b_ih_in, const Tensor& b_hh_in, bool for_backward,
                                bool keep_states) {
  check_inputs(x_in, w_ih_in, w_hh_in, b_ih_in, b_hh_in);
  const Tensor w_ih = w_ih_in.contiguous(), w_hh = w_hh_in.contiguous();
  const Tensor b_ih = b_ih_in.contiguous(), b_hh = b_hh_in.contiguous();
  const int64_t M = x_in.size(0), B = x_in.size(1), T = x_in.size(2), D = x_in.size(3);
  const int64_t H = w_hh.size(2), TB = T * B;
  keep_states = keep_states || for_backward;
  const Chunks chunks = column_chunks(M, B, H);
  const int64_t units = M * chunks.count, W = chunks.width;
  const auto options = x_in.options();
  // A next layer's input (a layer's states, permuted) is already feature-major: then xt is x.
  const Tensor x_fm = x_in.permute({0, 3, 2, 1});
  const bool x_is_fm = x_fm.is_contiguous();
  Tensor xt = for_backward ? (x_is_fm ? x_fm : at::empty({M, D, T, B}, options)) : at::empty({0}, options);
  Tensor states = keep_states ? at::empty({M, H, T, B}, options) : at::empty({0}, options);
  Tensor saved = for_backward ? at::empty({M, 4 * H, T, B}, options) : at::empty({0}, options);
  Tensor last = at::empty({M, B, H}, options);
  // Per unit: the step's inputs, W_ih x_t, W_hh h_{t-1}, and h_{t-1} and h_t, in contiguous
  // rows (rows of the states are T * B apart, a multiple of 4 KiB for T * B = 1024, where a
  // matmul reading 30 such rows thrashes the L1 cache); and rows that take the outputs a pass
  // does not keep. (Blocks of 64-256 columns per step, for a working set within the L2 cache,
  // were no faster at Meta-World's B 1028.)
  const int64_t per_unit = (D + 8 * H + 5) * W;
  Tensor scratch = at::empty({units, per_unit}, options);
  const Tensor zero = at::zeros({B}, options);
  const int64_t stride[4] = {x_in.stride(0), x_in.stride(1), x_in.stride(2), x_in.stride(3)};
  const float* xp = x_in.data_ptr<float>();
  const float* wip = w_ih.data_ptr<float>();
  const float* whp = w_hh.data_ptr<float>();
  const float* zp = zero.data_ptr<float>();
  const float* bip = b_ih.data_ptr<float>();
  const float* bhp = b_hh.data_ptr<float>();
  float* sp = keep_states ? states.data_ptr<float>() : nullptr;
  float* svp = for_backward ? saved.data_ptr<float>() : nullptr;
  float* xtp = for_backward && !x_is_fm ? xt.data_ptr<float>() : nullptr;
  float* lp = last.data_ptr<float>();
  // Unit u: member u / chunks.count, its columns [b0, b0 + w), through every time step.
  auto run_unit = [&](int64_t u) {
    const int64_t m = u / chunks.count, b0 = (u % chunks.count) * W;
    const int64_t w = std::min(B, b0 + W) - b0;
    float* xs = scratch.data_ptr<float>() + u * per_unit;
    float* gx = xs + D * W;
    float* q = gx + 3 * H * W;
    float* hs[2] = {q + 3 * H * W, q + 4 * H * W};
    float* unused = q + 5 * H * W;  // 5 rows
    const float* bi = bip + m * 3 * H;
    const float* bh = bhp + m * 3 * H;
    for (int64_t t = 0; t < T; ++t) {
      const float* h_prev = hs[(t + 1) % 2];
      float* h = hs[t % 2];
      gather_step(xp, m, t, b0, w, D, stride, xs);
      if (xtp) {
        for (int64_t d = 0; d < D; ++d)
          std::copy(xs + d * w, xs + (d + 1) * w, xtp + (m * D + d) * TB + t * B + b0);
      }
      // gx = W_ih x_t: [3H, D] x [D, w]; q = W_hh h_{t-1}: [3H, H] x [H, w]
      rows_matmul(w, 3 * H, D, wip + m * 3 * H * D, D, 1, xs, w, nullptr, gx);
      if (t > 0) rows_matmul(w, 3 * H, H, whp + m * 3 * H * H, H, 1, h_prev, w, nullptr, q);
      float* s = sp ? sp + m * H * TB + t * B + b0 : nullptr;
      float* sv = svp ? svp + m * 4 * H * TB + t * B + b0 : nullptr;
      for (int64_t j = 0; j < H; ++j) {
        GruRowIn in;
        in.gx_r = gx + j * w;
        in.gx_z = gx + (H + j) * w;
        in.gx_n = gx + (2 * H + j) * w;
        in.q_r = t > 0 ? q + j * w : zp;
        in.q_z = t > 0 ? q + (H + j) * w : zp;
        in.q_n = t > 0 ? q + (2 * H + j) * w : zp;
        in.h_prev = t > 0 ? h_prev + j * w : zp;
        in.bias_r = bi[j] + bh[j];
        in.bias_z = bi[H + j] + bh[H + j];
        in.bias_in = bi[2 * H + j];
        in.bias_hn = bh[2 * H + j];
        GruRowOut out;
        out.r = sv ? sv + j * TB : unused;
        out.z = sv ? sv + (H + j) * TB : unused + W;
        out.n = sv ? sv + (2 * H + j) * TB : unused + 2 * W;
        out.hn = sv ? sv + (3 * H + j) * TB : unused + 3 * W;
        out.h = s ? s + j * TB : unused + 4 * W;
        out.h_next = h + j * w;
        gru_row_forward(w, in, out);
      }
    }
    const float* h_last = hs[(T - 1) % 2];
    for (int64_t b = 0; b < w; ++b)
      for (int64_t j = 0; j < H; ++j) lp[(m * B + b0 + b) * H + j] = h_last[j * w + b];
  };
  const int64_t grain = chunks.count > 1 ? 1 : member_grain(M, 3 * H * B);
  at::parallel_for(0, units, grain, [&](int64_t begin, int64_t end) {
    for (int64_t u = begin; u < end; ++u) run_unit(u);
  });
  return {states, saved, xt, last};
}

// grad_states: [M, H, T, B] (dL/d states) and grad_last: [M, B, H] (dL/d last state), either
// may be absent. Returns the gradients of x ([M, B, T, D]; undefined unless need_dx: a window
// of data needs none, and at the Meta-World preset's 44 features it is a fifth of the pass),
// w_ih, w_hh, b_ih and b_hh.
//
// Member by member: the recurrence writes a member's gate gradients into scratch (its column
// chunks on separate threads, see column_chunks), and the member's weight gradients are
// computed from it at once, while it is still in the cache (members split over threads: see
// below). Over all members at once (every time step of every member, then one batched matmul
// of each weight gradient) a 32-member population (B 128, H 30, T 8) wrote about 24 MB of gate
// gradients and read them back, and its backward pass took 2x what 32 lone members' took.
// The matmuls are the same per member, so a member's gradients are those of a single run.
std::vector<Tensor> gru_backward(const c10::optional<Tensor>& grad_states_in,
                                 const c10::optional<Tensor>& grad_last_in, const Tensor& w_ih_in,
                                 const Tensor& w_hh_in, const Tensor& states, const Tensor& saved,
                                 const Tensor& xt, bool need_dx) {
  const Tensor w_ih = w_ih_in.contiguous(), w_hh = w_hh_in.contiguous();
  const int64_t M = states.size(0), H = states.size(1), T = states.size(2), B = states.size(3);
  const int64_t D = xt.size(1), TB = T * B;
  const Chunks chunks = column_chunks(M, B, H);
  const int64_t W = chunks.width;
  const bool has_states = grad_states_in.has_value() && grad_states_in->defined();
  const bool has_last = grad_last_in.has_value() && grad_last_in->defined();
  const auto options = states.options();
  const Tensor grad_states = has_states ? grad_states_in->contiguous() : Tensor();
  const Tensor grad_last = has_last ? grad_last_in->contiguous() : Tensor();
  Tensor dxt = need_dx ? at::empty({M, D, T, B}, options) : Tensor();
  Tensor dw_ih = at::empty({M, 3 * H, D}, options);
  Tensor dw_hh = at::empty({M, 3 * H, H}, options);
  Tensor db_ih = at::empty({M, 3 * H}, options);
  Tensor db_hn = at::empty({M, H}, options);
  // A member's gate gradients [3H, T, B] (input side, and hidden side for dW_hh); per step and
  // column chunk, dL/dh_t through h_{t+1} (the carry), the part through h_t = n + z (h_{t-1} - n),
  // and dq_t again in contiguous rows (for this step's matmul). One slot for members one after
  // another; one per member when parallel_for splits them over threads.
  const int64_t grain = member_grain(M, 3 * H * B);
  const bool split = grain < M && at::get_num_threads() > 1;
  const int64_t slots = split ? M : 1;
  Tensor dgx = at::empty({slots, 3 * H, T, B}, options);
  Tensor dq = at::empty({slots, 3 * H, T, B}, options);
  Tensor carry = at::empty({slots * chunks.count, H, W}, options);
  Tensor direct = at::empty({slots * chunks.count, H, W}, options);
  Tensor dq_step = at::empty({slots * chunks.count, 3 * H, W}, options);
  const Tensor zero = at::zeros({B}, options);
  const float* gsp = has_states ? grad_states.data_ptr<float>() : nullptr;
  const float* glp = has_last ? grad_last.data_ptr<float>() : nullptr;
  const float* sp = states.data_ptr<float>();
  const float* svp = saved.data_ptr<float>();
  const float* whp = w_hh.data_ptr<float>();
  const float* zp = zero.data_ptr<float>();
  // Member m's columns [b0, b0 + w) of chunk c, every step from the last back.
  auto recurrence = [&](int64_t m, int64_t slot, int64_t c) {
    const int64_t b0 = c * W, w = std::min(B, b0 + W) - b0;
    const int64_t scratch = slot * chunks.count + c;
    float* dg = dgx.data_ptr<float>() + slot * 3 * H * TB + b0;
    float* dqm = dq.data_ptr<float>() + slot * 3 * H * TB + b0;
    float* cr = carry.data_ptr<float>() + scratch * H * W;
    float* dir = direct.data_ptr<float>() + scratch * H * W;
    float* dqs = dq_step.data_ptr<float>() + scratch * 3 * H * W;
    if (has_last) {  // dL/dh_{T-1} from the last state, as if carried from a step T
      const float* gl = glp + m * B * H;
      for (int64_t j = 0; j < H; ++j)
        for (int64_t b = 0; b < w; ++b) cr[j * w + b] = gl[(b0 + b) * H + j];
    }
    for (int64_t t = T - 1; t >= 0; --t) {
      const float* s = sp + m * H * TB + t * B + b0;
      const float* sv = svp + m * 4 * H * TB + t * B + b0;
      const float* gs = has_states ? gsp + m * H * TB + t * B + b0 : nullptr;
      const bool carried = t < T - 1 || has_last;
      for (int64_t j = 0; j < H; ++j) {
        GruRowGradIn in;
        in.r = sv + j * TB;
        in.z = sv + (H + j) * TB;
        in.n = sv + (2 * H + j) * TB;
        in.hn = sv + (3 * H + j) * TB;
        in.h_prev = t > 0 ? s - B + j * TB : zp;
        in.grad_state = has_states ? gs + j * TB : zp;
        in.grad_carry = carried ? cr + j * w : zp;
        GruRowGradOut out;
        out.dgx_r = dg + j * TB + t * B;
        out.dgx_z = dg + (H + j) * TB + t * B;
        out.dgx_n = dg + (2 * H + j) * TB + t * B;
        out.dq_r = dqm + j * TB + t * B;
        out.dq_z = dqm + (H + j) * TB + t * B;
        out.dq_n = dqm + (2 * H + j) * TB + t * B;
        out.dq_r_step = dqs + j * w;
        out.dq_z_step = dqs + (H + j) * w;
        out.dq_n_step = dqs + (2 * H + j) * w;
        out.direct = dir + j * w;
        gru_row_backward(w, in, out);
      }
      // dL/dh_{t-1} = direct + W_hh^T dq_t: [H, 3H] x [3H, w]
      if (t > 0) rows_matmul(w, H, 3 * H, whp + m * 3 * H * H, 1, H, dqs, w, dir, cr);
    }
  };
  // The weight gradients of member m, each one matmul over its (t, b) columns.
  auto weight_gradients = [&](int64_t m, int64_t slot) {
    const SmallLayerOnOneThread threads(M, B, T, H);
    const Tensor dg2 = dgx[slot].view({3 * H, TB});
    const Tensor dq2 = dq[slot].view({3 * H, TB});
    Tensor dw_ih_m = dw_ih[m], dw_hh_m = dw_hh[m], db_ih_m = db_ih[m], db_hn_m = db_hn[m];
    at::mm_out(dw_ih_m, dg2, xt[m].view({D, TB}).t());
    if (T > 1) {  // dW_hh = sum over t >= 1 of dq_t h_{t-1}^T
      at::mm_out(dw_hh_m, dq2.narrow(1, B, TB - B),
                 states[m].view({H, TB}).narrow(1, 0, TB - B).t());
    } else {
      dw_hh_m.zero_();
    }
    if (need_dx) {
      Tensor dx_m = dxt[m].view({D, TB});
      at::mm_out(dx_m, w_ih[m].t(), dg2);
    }
    at::sum_out(db_ih_m, dg2, 1);
    at::sum_out(db_hn_m, dq2.narrow(0, 2 * H, H), 1);
  };
  if (split) {  // the recurrences on all threads, then each weight gradient as one bmm (per
                // member matmuls on two threads were slower: M 8, 2.1 vs 3.0 ms a pass)
    const int64_t units = M * chunks.count;
    at::parallel_for(0, units, chunks.count > 1 ? 1 : grain, [&](int64_t begin, int64_t end) {
      for (int64_t u = begin; u < end; ++u) {
        const int64_t m = u / chunks.count;
        recurrence(m, m, u % chunks.count);
      }
    });
    const Tensor dg2 = dgx.view({M, 3 * H, TB});
    at::bmm_out(dw_ih, dg2, xt.view({M, D, TB}).transpose(1, 2));
    if (T > 1) {
      at::bmm_out(dw_hh, dq.view({M, 3 * H, TB}).narrow(2, B, TB - B),
                  states.view({M, H, TB}).narrow(2, 0, TB - B).transpose(1, 2));
    } else {
      dw_hh.zero_();
    }
    if (need_dx) {
      Tensor dx2 = dxt.view({M, D, TB});
      at::bmm_out(dx2, w_ih.transpose(1, 2), dg2);
    }
    at::sum_out(db_ih, dg2, 2);
    at::sum_out(db_hn, dq.view({M, 3 * H, TB}).narrow(1, 2 * H, H), 2);
  } else {  // member by member, each member's gradients straight from the cache
    for (int64_t m = 0; m < M; ++m) {
      at::parallel_for(0, chunks.count, 1, [&](int64_t begin, int64_t end) {
        for (int64_t c = begin; c < end; ++c) recurrence(m, 0, c);
      });
      weight_gradients(m, 0);
    }
  }
  Tensor db_hh = at::cat({db_ih.narrow(1, 0, 2 * H), db_hn}, 1);
  Tensor dx = need_dx ? dxt.permute({0, 3, 2, 1}) : Tensor();
  return {dx, dw_ih, dw_hh, db_ih, db_hh};
}

// How many threads the kernel's at::parallel_for runs on, for `units` units of one each: what
// the layers get. 1 when the kernel was built without OpenMP, whose pragma parallel_for is.
int64_t parallel_threads(int64_t units) {
  std::vector<int> ran(static_cast<size_t>(at::get_num_threads()), 0);
  at::parallel_for(0, units, 1, [&](int64_t, int64_t) {
    const int thread = at::get_thread_num();
    if (thread < static_cast<int>(ran.size())) ran[thread] = 1;
  });
  int64_t count = 0;
  for (int r : ran) count += r;
  return count;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &gru_forward, "fused GRU layer, forward");
  m.def("backward", &gru_backward, "fused GRU layer, backward");
  m.def("parallel_threads", &parallel_threads, "threads the kernel's parallel_for runs on");
}
