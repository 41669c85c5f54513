// Fused GRU layer: forward and backward of one layer over a window, from a zero hidden state,
// for M independent weight sets at once (M = 1 for a single run, the population size under
// vmap). Tensors are feature-major, [M, features, T, B], so each time step of a member is the
// input and hidden projections (gru_cells.cpp's register-blocked matmul) plus one pass of the
// row kernels over contiguous rows, and backward the same in reverse with the weight gradients
// summed step by step by the same matmul. No ATen matmul runs.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

#include "attention.h"
#include "dropout.h"
#include "gru_cells.h"
#include "heads.h"
#include "sample.h"
#include "trunk.h"
#include "windows.h"

using at::Tensor;

namespace {

// The kernel takes M weight sets ([M, B, T, D] windows, [M, 3H, D] weights, ...) or one
// weight set without the leading M ([B, T, D], [3H, D], ...: a single run's plain call), and
// returns its outputs likewise. Without M the sizes and strides are read as if it were 1 and
// no views are made (each is a dispatcher call, and a Python unsqueeze / squeeze an autograd
// node).
struct Layout {
  bool single;  // no leading M
  int64_t M;
  // The shape of an output [M, rest...], without M when single.
  std::vector<int64_t> shape(std::initializer_list<int64_t> rest) const {
    std::vector<int64_t> out;
    if (!single) out.push_back(M);
    out.insert(out.end(), rest);
    return out;
  }
  // Size d and stride d of a tensor with the leading M (stride 0 for it when single).
  int64_t size(const Tensor& t, int64_t d) const {
    return single ? (d ? t.size(d - 1) : 1) : t.size(d);
  }
  int64_t stride(const Tensor& t, int64_t d) const {
    return single ? (d ? t.stride(d - 1) : 0) : t.stride(d);
  }
};

Layout layout_of(const Tensor& x) {
  TORCH_CHECK(x.dim() == 3 || x.dim() == 4,
              "fused GRU: x must be [M, B, T, D] or [B, T, D], got ", x.sizes());
  return {x.dim() == 3, x.dim() == 3 ? 1 : x.size(0)};
}

void check_inputs(const Layout& L, const Tensor& x, const Tensor& w_ih, const Tensor& w_hh,
                  const Tensor& b_ih, const Tensor& b_hh) {
  for (const Tensor* t : {&x, &w_ih, &w_hh, &b_ih, &b_hh}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                "fused GRU: float32 CPU tensors only");
  }
  const int64_t D = L.size(x, 3), H = L.size(w_hh, 2);
  TORCH_CHECK(w_ih.sizes() == at::IntArrayRef(L.shape({3 * H, D})), "fused GRU: w_ih shape ",
              w_ih.sizes());
  TORCH_CHECK(w_hh.sizes() == at::IntArrayRef(L.shape({3 * H, H})), "fused GRU: w_hh shape ",
              w_hh.sizes());
  TORCH_CHECK(b_ih.sizes() == at::IntArrayRef(L.shape({3 * H})) && b_hh.sizes() == b_ih.sizes(),
              "fused GRU: bias shapes ", b_ih.sizes(), " ", b_hh.sizes());
}

// Members are independent; split them over threads when there is enough work per thread.
int64_t member_grain(int64_t M, int64_t work_per_member) {
  const int64_t min_work = 16384;
  return std::max<int64_t>(1, std::min<int64_t>(M, (min_work + work_per_member - 1) / work_per_member));
}

// Column chunks of the forward pass. With fewer members than threads (a single run: M = 1),
// each member's B windows are split into chunks of columns that run on separate threads through
// the whole window: the
// windows are independent, and a window's arithmetic does not depend on the chunk that holds it
// (the row kernels and the matmul of gru_cells.cpp treat every column alone, in the same order,
// and chunks start at multiples of the matmul's block width, so a column keeps its place in its
// register blocks too), so the results are the same bits whatever the split (tested). Only
// where a chunk has enough work to pay for a second thread: W_hh's multiply-adds of a step.
constexpr int64_t kMinChunkWork = 120'000;

// Windows per unit of the backward pass (see gru_backward): a multiple of every register block
// width, and small enough for the 17 units of a Meta-World batch (1028) to share two threads
// evenly.
constexpr int64_t kGradColumns = 64;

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

}  // namespace

// x: [M, B, T, D] (any strides); w_ih: [M, 3H, D]; w_hh: [M, 3H, H]; b_ih, b_hh: [M, 3H].
// Returns the states [M, H, T, B] and the saved gates [M, T, 4H, B] (r, z, n, W_hn h + b_hn),
// each only when asked for (else an empty tensor): the backward pass needs both
// (for_backward), a next layer the states (keep_states); and the last state [M, B, H]. The saved
// gates are step-major, so that a step writes (and the backward pass reads) one contiguous
// block instead of 4H rows T * B apart: the first pass with gradients inside a run, whose
// buffers are not in the cache, took 7% less time.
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
  const Layout L = layout_of(x_in);
  check_inputs(L, x_in, w_ih_in, w_hh_in, b_ih_in, b_hh_in);
  const Tensor w_ih = w_ih_in.contiguous(), w_hh = w_hh_in.contiguous();
  const Tensor b_ih = b_ih_in.contiguous(), b_hh = b_hh_in.contiguous();
  const int64_t M = L.M, B = L.size(x_in, 1), T = L.size(x_in, 2), D = L.size(x_in, 3);
  const int64_t H = L.size(w_hh, 2), TB = T * B;
  keep_states = keep_states || for_backward;
  const Chunks chunks = column_chunks(M, B, H);
  const int64_t units = M * chunks.count, W = chunks.width;
  const auto options = x_in.options();
  Tensor states = keep_states ? at::empty(L.shape({H, T, B}), options) : at::empty({0}, options);
  Tensor saved =
      for_backward ? at::empty(L.shape({T, 4 * H, B}), options) : at::empty({0}, options);
  Tensor last = at::empty(L.shape({B, H}), options);
  // Per unit: the step's inputs, W_ih x_t, W_hh h_{t-1}, and h_{t-1} and h_t, in contiguous
  // rows (rows of the states are T * B apart, a multiple of 4 KiB for T * B = 1024, where a
  // matmul reading 30 such rows thrashes the L1 cache); and rows that take the outputs a pass
  // does not keep, and a row of zeros (h and W_hh h at t = 0). (Blocks of 64-256 columns per
  // step, for a working set within the L2 cache, were no faster at Meta-World's B 1028.)
  const int64_t per_unit = (D + 8 * H + 6) * W;
  Tensor scratch = at::empty({units, per_unit}, options);
  const int64_t stride[4] = {L.stride(x_in, 0), L.stride(x_in, 1), L.stride(x_in, 2),
                             L.stride(x_in, 3)};
  const float* xp = x_in.data_ptr<float>();
  const float* wip = w_ih.data_ptr<float>();
  const float* whp = w_hh.data_ptr<float>();
  const float* bip = b_ih.data_ptr<float>();
  const float* bhp = b_hh.data_ptr<float>();
  float* sp = keep_states ? states.data_ptr<float>() : nullptr;
  float* svp = for_backward ? saved.data_ptr<float>() : nullptr;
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
    float* zeros = unused + 5 * W;
    std::fill(zeros, zeros + w, 0.0f);
    const float* zp = zeros;
    const float* bi = bip + m * 3 * H;
    const float* bh = bhp + m * 3 * H;
    for (int64_t t = 0; t < T; ++t) {
      const float* h_prev = hs[(t + 1) % 2];
      float* h = hs[t % 2];
      gather_step(xp, m, t, b0, w, D, stride, xs);
      // gx = W_ih x_t: [3H, D] x [D, w]; q = W_hh h_{t-1}: [3H, H] x [H, w]
      rows_matmul(w, 3 * H, D, wip + m * 3 * H * D, D, 1, xs, w, nullptr, gx);
      if (t > 0) rows_matmul(w, 3 * H, H, whp + m * 3 * H * H, H, 1, h_prev, w, nullptr, q);
      float* s = sp ? sp + m * H * TB + t * B + b0 : nullptr;
      float* sv = svp ? svp + (m * T + t) * 4 * H * B + b0 : nullptr;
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
        out.r = sv ? sv + j * B : unused;
        out.z = sv ? sv + (H + j) * B : unused + W;
        out.n = sv ? sv + (2 * H + j) * B : unused + 2 * W;
        out.hn = sv ? sv + (3 * H + j) * B : unused + 3 * W;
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
  return {states, saved, last};
}

// grad_states: [M, H, T, B] (dL/d states) and grad_last: [M, B, H] (dL/d last state), either
// may be absent; x: the layer's input [M, B, T, D] (any strides), states and saved: what the
// forward pass kept. Returns the gradients of x ([M, B, T, D]; undefined unless need_dx: a
// window of data needs none), w_ih, w_hh, b_ih and b_hh.
//
// Units of kGradColumns windows: each runs its columns' recurrence from the last step back
// and adds each step's weight gradients (dW_ih += dgx_t x_t^T, dW_hh += dq_t h_{t-1}^T, and
// the bias sums) into its own accumulators while the step's gate gradients are in the cache,
// through gru_cells.cpp's register-blocked matmul with the accumulators as its initial value;
// the units' sums are then added per member in unit order. No [3H, T, B] gate gradients go
// through memory, no ATen matmul runs (MKL reached about 60% of one core's peak on these long,
// thin products), and as the units are fixed blocks of columns, not the threads' shares, every
// sum runs in the same order whatever the thread count: the gradients are the same bits on
// one thread and on many, and a population member's are those of its single run.
std::vector<Tensor> gru_backward(const c10::optional<Tensor>& grad_states_in,
                                 const c10::optional<Tensor>& grad_last_in, const Tensor& w_ih_in,
                                 const Tensor& w_hh_in, const Tensor& states, const Tensor& saved,
                                 const Tensor& x, bool need_dx) {
  const Layout L = layout_of(x);
  const Tensor w_ih = w_ih_in.contiguous(), w_hh = w_hh_in.contiguous();
  const int64_t M = L.M, H = L.size(states, 1), T = L.size(states, 2), B = L.size(states, 3);
  const int64_t D = L.size(x, 3), TB = T * B;
  const bool has_states = grad_states_in.has_value() && grad_states_in->defined();
  const bool has_last = grad_last_in.has_value() && grad_last_in->defined();
  const auto options = states.options();
  const Tensor grad_states = has_states ? grad_states_in->contiguous() : Tensor();
  const Tensor grad_last = has_last ? grad_last_in->contiguous() : Tensor();
  Tensor dxt = need_dx ? at::empty(L.shape({D, T, B}), options) : Tensor();
  // The accumulators' rows: x_t's D features (h_{t-1}'s H) then a column of ones, whose
  // product is the bias gradient, padded to whole vector registers with zero columns.
  const int64_t lanes = rows_matmul_lanes();
  const int64_t Dp = (D + 1 + lanes - 1) / lanes * lanes, Hp = (H + 1 + lanes - 1) / lanes * lanes;
  const int64_t G = kGradColumns, per_member = (B + G - 1) / G, units = M * per_member;
  // Per unit: the step's gate gradients [r; z; n; r * n-gradient] (4H rows), dL/dh_t through
  // h_{t+1} (the carry), the part through h_t = n + z (h_{t-1} - n), x_t and h_{t-1} window by
  // window (x_t^T, h_{t-1}^T with the ones column), dx_t, and a row of zeros.
  const int64_t per_unit = (4 * H + 2 * H + (need_dx ? D : 0) + 1) * G + G * (Dp + Hp);
  Tensor scratch = at::empty({units, per_unit}, options);
  Tensor acc = at::empty({units, 3 * H * (Dp + Hp)}, options);
  const int64_t stride[4] = {L.stride(x, 0), L.stride(x, 1), L.stride(x, 2), L.stride(x, 3)};
  const float* xp = x.data_ptr<float>();
  const float* gsp = has_states ? grad_states.data_ptr<float>() : nullptr;
  const float* glp = has_last ? grad_last.data_ptr<float>() : nullptr;
  const float* sp = states.data_ptr<float>();
  const float* svp = saved.data_ptr<float>();
  const float* wip = w_ih.data_ptr<float>();
  const float* whp = w_hh.data_ptr<float>();
  float* dxp = need_dx ? dxt.data_ptr<float>() : nullptr;
  auto run_unit = [&](int64_t u) {
    const int64_t m = u / per_member, b0 = (u % per_member) * G;
    const int64_t w = std::min(B, b0 + G) - b0;
    float* dg = scratch.data_ptr<float>() + u * per_unit;  // rows of w entries
    float* cr = dg + 4 * H * w;
    float* dir = cr + H * w;
    float* xT = dir + H * w;  // [w, Dp]
    float* hT = xT + w * Dp;  // [w, Hp]
    float* dxs = hT + w * Hp;
    float* zeros = dxs + (need_dx ? D * w : 0);
    std::fill(zeros, zeros + w, 0.0f);
    const float* zp = zeros;
    float* acc_ih = acc.data_ptr<float>() + u * 3 * H * (Dp + Hp);  // [3H, Dp]
    float* acc_hh = acc_ih + 3 * H * Dp;                            // [3H, Hp]
    std::fill(acc_ih, acc_ih + 3 * H * (Dp + Hp), 0.0f);
    std::fill(xT, xT + w * (Dp + Hp), 0.0f);
    for (int64_t c = 0; c < w; ++c) {
      xT[c * Dp + D] = 1.0f;
      hT[c * Hp + H] = 1.0f;
    }
    if (has_last) {  // dL/dh_{T-1} from the last state, as if carried from a step T
      const float* gl = glp + m * B * H;
      for (int64_t j = 0; j < H; ++j)
        for (int64_t c = 0; c < w; ++c) cr[j * w + c] = gl[(b0 + c) * H + j];
    }
    for (int64_t t = T - 1; t >= 0; --t) {
      const float* s = sp + m * H * TB + t * B + b0;
      const float* sv = svp + (m * T + t) * 4 * H * B + b0;
      const float* gs = has_states ? gsp + m * H * TB + t * B + b0 : nullptr;
      const bool carried = t < T - 1 || has_last;
      for (int64_t j = 0; j < H; ++j) {
        GruRowGradIn in;
        in.r = sv + j * B;
        in.z = sv + (H + j) * B;
        in.n = sv + (2 * H + j) * B;
        in.hn = sv + (3 * H + j) * B;
        in.h_prev = t > 0 ? s - B + j * TB : zp;
        in.grad_state = has_states ? gs + j * TB : zp;
        in.grad_carry = carried ? cr + j * w : zp;
        GruRowGradOut out;
        out.dgx_r = dg + j * w;
        out.dgx_z = dg + (H + j) * w;
        out.dgx_n = dg + (2 * H + j) * w;
        out.dq_n = dg + (3 * H + j) * w;
        out.direct = dir + j * w;
        gru_row_backward(w, in, out);
      }
      // dW_ih (and b_ih's gradient) += [dgx_r; dgx_z; dgx_n] [x_t | 1]: [3H, w] x [w, Dp]
      const float* xm = xp + m * stride[0] + t * stride[2] + b0 * stride[1];
      for (int64_t c = 0; c < w; ++c)
        for (int64_t d = 0; d < D; ++d) xT[c * Dp + d] = xm[c * stride[1] + d * stride[3]];
      rows_matmul(Dp, 3 * H, w, dg, w, 1, xT, Dp, acc_ih, acc_ih);
      // dW_hh += dq_t [h_{t-1} | 1] (zero at t = 0, where only b_hn's gradient gains)
      for (int64_t c = 0; c < w; ++c)
        for (int64_t j = 0; j < H; ++j) hT[c * Hp + j] = t > 0 ? s[j * TB + c - B] : 0.0f;
      if (t > 0) rows_matmul(Hp, 2 * H, w, dg, w, 1, hT, Hp, acc_hh, acc_hh);
      rows_matmul(Hp, H, w, dg + 3 * H * w, w, 1, hT, Hp, acc_hh + 2 * H * Hp,
                  acc_hh + 2 * H * Hp);
      if (need_dx) {  // dx_t = W_ih^T [dgx_r; dgx_z; dgx_n]: [D, 3H] x [3H, w]
        rows_matmul(w, D, 3 * H, wip + m * 3 * H * D, 1, D, dg, w, nullptr, dxs);
        for (int64_t d = 0; d < D; ++d)
          std::copy(dxs + d * w, dxs + (d + 1) * w, dxp + (m * D + d) * TB + t * B + b0);
      }
      // dL/dh_{t-1} = direct + W_hh^T [dq_r; dq_z; dq_n] (dq_r, dq_z are dgx_r, dgx_z): two
      // products, the second continuing the first's sums, so the same order as one.
      if (t > 0) {
        rows_matmul(w, H, 2 * H, whp + m * 3 * H * H, 1, H, dg, w, dir, cr);
        rows_matmul(w, H, H, whp + m * 3 * H * H + 2 * H * H, 1, H, dg + 3 * H * w, w, cr, cr);
      }
    }
  };
  at::parallel_for(0, units, 1, [&](int64_t begin, int64_t end) {
    for (int64_t u = begin; u < end; ++u) run_unit(u);
  });
  Tensor dw_ih = at::empty(L.shape({3 * H, D}), options);
  Tensor dw_hh = at::empty(L.shape({3 * H, H}), options);
  Tensor db_ih = at::empty(L.shape({3 * H}), options);
  Tensor db_hh = at::empty(L.shape({3 * H}), options);
  float* dwi = dw_ih.data_ptr<float>();
  float* dwh = dw_hh.data_ptr<float>();
  float* dbi = db_ih.data_ptr<float>();
  float* dbh = db_hh.data_ptr<float>();
  const float* ap = acc.data_ptr<float>();
  at::parallel_for(0, M, 1, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m) {
      // The units in order (fixed sums); the first unit's sums start the totals.
      for (int64_t c = 0; c < per_member; ++c) {
        const float* a_ih = ap + (m * per_member + c) * 3 * H * (Dp + Hp);
        const float* a_hh = a_ih + 3 * H * Dp;
        for (int64_t i = 0; i < 3 * H; ++i) {
          float* dwi_i = dwi + (m * 3 * H + i) * D;
          float* dwh_i = dwh + (m * 3 * H + i) * H;
          for (int64_t d = 0; d < D; ++d) dwi_i[d] = (c > 0 ? dwi_i[d] : 0.0f) + a_ih[i * Dp + d];
          for (int64_t j = 0; j < H; ++j) dwh_i[j] = (c > 0 ? dwh_i[j] : 0.0f) + a_hh[i * Hp + j];
          dbi[m * 3 * H + i] = (c > 0 ? dbi[m * 3 * H + i] : 0.0f) + a_ih[i * Dp + D];
          // b_hh: the r and z gates' gradients are b_ih's; the candidate's is the sum of dq_n.
          const float b = i < 2 * H ? a_ih[i * Dp + D] : a_hh[i * Hp + H];
          dbh[m * 3 * H + i] = (c > 0 ? dbh[m * 3 * H + i] : 0.0f) + b;
        }
      }
    }
  });
  Tensor dx = !need_dx ? Tensor() : L.single ? dxt.permute({2, 1, 0}) : dxt.permute({0, 3, 2, 1});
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

// The layer as one autograd node of plain (eager) autograd, in C++: a Python
// torch.autograd.Function costs about 20-40 us more per forward and backward call (its context,
// the outputs' wrapping, the Python backward), a few percent of a 3RL step at [64, 64].
// torch.func transforms (populations) and torch.compile reach the kernel through the Python
// Functions and custom ops of fused_gru.py instead.
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

struct GruLayer : public torch::autograd::Function<GruLayer> {
  static variable_list forward(AutogradContext* ctx, const Tensor& x, const Tensor& w_ih,
                               const Tensor& w_hh, const Tensor& b_ih, const Tensor& b_hh) {
    std::vector<Tensor> out = gru_forward(x, w_ih, w_hh, b_ih, b_hh, true, true);
    ctx->mark_non_differentiable({out[1]});
    ctx->set_materialize_grads(false);  // no zero tensors for outputs a caller does not use
    ctx->save_for_backward({w_ih, w_hh, out[0], out[1], x});
    return {out[0], out[1], out[2]};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const Tensor& grad_states = grads[0];
    const Tensor& grad_last = grads[2];
    if (!grad_states.defined() && !grad_last.defined()) {
      return {Tensor(), Tensor(), Tensor(), Tensor(), Tensor()};
    }
    const variable_list saved = ctx->get_saved_variables();
    auto optional = [](const Tensor& t) -> c10::optional<Tensor> {
      return t.defined() ? c10::optional<Tensor>(t) : c10::nullopt;
    };
    std::vector<Tensor> g = gru_backward(optional(grad_states), optional(grad_last), saved[0],
                                          saved[1], saved[2], saved[3], saved[4],
                                          ctx->needs_input_grad(0));
    return {g[0], g[1], g[2], g[3], g[4]};
  }
};

// states, saved gates and last state, as forward(..., true, true), recorded for autograd.
variable_list forward_autograd(const Tensor& x, const Tensor& w_ih, const Tensor& w_hh,
                               const Tensor& b_ih, const Tensor& b_hh) {
  return GruLayer::apply(x, w_ih, w_hh, b_ih, b_hh);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward_autograd", &forward_autograd,
        "fused GRU layer for plain autograd: one node whose backward is the kernel's");
  m.def("forward", &gru_forward, "fused GRU layer, forward ([M, B, T, D] or one [B, T, D])");
  m.def("backward", &gru_backward, "fused GRU layer, backward");
  m.def("parallel_threads", &parallel_threads, "threads the kernel's parallel_for runs on");
  m.def("replay_gather", &replay_gather, "a replay batch with its history windows (windows.cpp)");
  m.def("replay_gather_members", &replay_gather_members,
        "a population's replay batches with their history windows, in one call (windows.cpp)");
  m.def("dropout_masks", &dropout_masks, "dropout masks of a counter-based hash (dropout.cpp)");
  m.def("newest_attention_forward", &newest_attention_forward,
        "the transformer's newest-token attention, forward (attention.cpp)");
  m.def("newest_attention_backward", &newest_attention_backward,
        "the transformer's newest-token attention, backward (attention.cpp)");
  m.def("newest_attention_autograd", &newest_attention_autograd,
        "the transformer's newest-token attention as one autograd node (attention.cpp)");
  m.def("gathered_linear", &gathered_linear,
        "per-sample heads x @ weight[index] + bias[index], one autograd node (heads.cpp)");
  m.def("mlp_trunk", &mlp_trunk,
        "an MLP trunk (linear layers, ReLU after each; after the last one too if relu_last) "
        "of M x E units, one autograd node (trunk.cpp)");
  m.def("squashed_sample", &squashed_sample,
        "the tanh-Gaussian policy's action and log-probability, one autograd node (sample.cpp)");
}
