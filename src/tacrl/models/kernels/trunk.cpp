// The MLP trunks of the actor and of the twin critic (tacrl.models.layers.MLP, EnsembleMLP):
// L linear layers with a ReLU after each (or, with relu_last false, none after the last: the
// head's layer, forward_with_output), for M weight sets (M = 1 for a single run, the
// population size under vmap) of E ensemble members (the twin critic's 2; the actor's 1) at
// once, as one autograd node.
//
// Why: at a population's sizes (32 members, 2 critics, 128 samples, [64, 64]) the torch ops
// of a critic's trunk are a batched matmul, a bias, a ReLU and their backward nodes per layer,
// each reading and writing [32, 2, 128, 64] tensors of 2 MiB, more than this CPU's L2: about
// 5.7 ms of a 25 ms ER update went to such elementwise passes (benchmarks/README.md,
// twenty-second session). Here a unit (one weight set of one ensemble member) runs its layers
// one after another on [B, H] activations that stay in cache: the bias is the matmul's initial
// value, the ReLU runs on the product while it is hot, and the backward pass masks, sums the
// bias gradient and forms both products of a layer in one visit.
//
// Layout: activations are batch-major ([B, H]: a sample's features contiguous), and every
// product is gru_cells.cpp's register-blocked rows_matmul with a feature dimension in the
// vector registers: the forward a_l = relu(b_l + a_{l-1} W_l) ([B, in] by [in, out]), the
// weight gradient dW_l = a_{l-1}^T g ([in, B] by [B, out]) and the input gradient g W_l^T
// ([B, out] by [out, in], from W_l transposed). Each output is its own sum in a fixed order
// (the bias first, then the inputs in order; the samples in order for the weight and bias
// gradients), whatever the other units or the thread: a member computes the same bits alone
// and in a population.
//
// Saved for the backward pass: the layers' outputs after the ReLU (the mask of a ReLU is
// where its output is positive; the last output is the node's own), no recomputation.
#include "trunk.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

#include "gru_cells.h"

using at::Tensor;
using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

namespace {

// A matrix of one unit: its first entry and the stride between its rows (entries contiguous).
struct Rows {
  const float* p;
  int64_t stride;
};

struct Shapes {
  int64_t M, E, B, L;
  bool shared;     // one input row set for the whole ensemble (x's Ex = 1)
  bool relu_last;  // a ReLU after the last layer too (else it is a linear output layer)
  std::vector<int64_t> in, out;
};

// The sizes of checked operands (the backward pass reads them from its saved tensors).
Shapes shapes_of(const Tensor& x, at::TensorList weights, bool relu_last) {
  Shapes s{x.size(0), weights[0].size(1), x.size(2), static_cast<int64_t>(weights.size()),
           x.size(1) == 1, relu_last, {}, {}};
  for (const Tensor& w : weights) {
    s.in.push_back(w.size(2));
    s.out.push_back(w.size(3));
  }
  return s;
}

Shapes check(const Tensor& x, at::TensorList weights, at::TensorList biases, bool relu_last) {
  TORCH_CHECK(x.dim() == 4, "mlp trunk: x [M, Ex, B, I] expected");
  TORCH_CHECK(x.scalar_type() == at::kFloat && x.device().is_cpu(),
              "mlp trunk: float32 CPU tensors only");
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(),
              "mlp trunk: one bias per weight, at least one layer");
  const int64_t M = x.size(0), E = weights[0].size(1);
  TORCH_CHECK(x.size(1) == 1 || x.size(1) == E, "mlp trunk: x's ensemble size must be 1 or E");
  int64_t width = x.size(3);
  for (size_t l = 0; l < weights.size(); ++l) {
    const Tensor& w = weights[l];
    const Tensor& b = biases[l];
    for (const Tensor* t : {&w, &b}) {
      TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                  "mlp trunk: float32 CPU tensors only");
    }
    TORCH_CHECK(w.dim() == 4 && w.size(0) == M && w.size(1) == E && w.size(2) == width,
                "mlp trunk: weight ", l, " must be [M, E, in, out] with in = ", width);
    TORCH_CHECK(b.dim() == 3 && b.size(0) == M && b.size(1) == E && b.size(2) == w.size(3),
                "mlp trunk: bias ", l, " must be [M, E, out]");
    width = w.size(3);
  }
  return shapes_of(x, weights, relu_last);
}

// Last dimension contiguous (any other strides), as the kernel reads rows.
Tensor rows_contiguous(const Tensor& t) { return t.stride(-1) == 1 ? t : t.contiguous(); }

const float* unit_ptr(const Tensor& t, int64_t m, int64_t e) {
  return t.data_ptr<float>() + m * t.stride(0) + e * t.stride(1);
}

// Unit (m, e)'s weight [in, out] as rows of `out` entries (the forward pass reads it so), or,
// with `transposed`, as rows of `in` entries (the input gradient's W^T): in place where the
// tensor holds it so (a critic's [in, out] layer, or an actor's nn.Linear [out, in] weight
// passed transposed), else copied into `scratch`.
Rows weight_rows(const Tensor& w, int64_t m, int64_t e, bool transposed,
                 std::vector<float>& scratch) {
  const int64_t in = w.size(2), out = w.size(3);
  const int64_t along = transposed ? w.stride(2) : w.stride(3);  // within a row
  const int64_t across = transposed ? w.stride(3) : w.stride(2);
  const float* p = unit_ptr(w, m, e);
  if (along == 1) return {p, across};
  const int64_t rows = transposed ? out : in, cols = transposed ? in : out;
  scratch.resize(static_cast<size_t>(rows * cols));
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t c = 0; c < cols; ++c) scratch[r * cols + c] = p[r * across + c * along];
  return {scratch.data(), cols};
}

// The layers' outputs after their ReLU (the last one's without, unless s.relu_last), [M, E, B,
// out_l] each (the last is the node's output).
std::vector<Tensor> trunk_forward(const Tensor& x_in, at::TensorList weights,
                                  at::TensorList biases, const Shapes& s) {
  const Tensor x = rows_contiguous(x_in);
  std::vector<Tensor> bias(biases.begin(), biases.end());
  for (Tensor& b : bias) b = rows_contiguous(b);
  std::vector<Tensor> acts;
  for (int64_t l = 0; l < s.L; ++l) {
    acts.push_back(at::empty({s.M, s.E, s.B, s.out[l]}, x.options()));
  }
  at::parallel_for(0, s.M * s.E, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> scratch;
    for (int64_t u = begin; u < end; ++u) {
      const int64_t m = u / s.E, e = u % s.E;
      Rows prev{unit_ptr(x, m, s.shared ? 0 : e), x.stride(2)};
      for (int64_t l = 0; l < s.L; ++l) {
        const int64_t out = s.out[l];
        float* a = acts[l].data_ptr<float>() + u * s.B * out;
        const float* b = unit_ptr(bias[l], m, e);
        for (int64_t r = 0; r < s.B; ++r) std::copy(b, b + out, a + r * out);
        if (out == 1) {  // a Q-value: one dot product per sample, in vector lanes
          const Rows w = weight_rows(weights[l], m, e, true, scratch);  // [1, in]
          rows_dot(s.in[l], s.B, prev.p, prev.stride, 1, w.p, w.stride, a, 1);
        } else {
          const Rows w = weight_rows(weights[l], m, e, false, scratch);
          rows_matmul(out, s.B, s.in[l], prev.p, prev.stride, 1, w.p, w.stride, a, a);
        }
        if (l + 1 < s.L || s.relu_last) {
          // relu that keeps a NaN (the divergence guard reads it), as torch.relu does
          for (int64_t k = 0; k < s.B * out; ++k) a[k] = a[k] < 0.0f ? 0.0f : a[k];
        }
        prev = {a, out};
      }
    }
  });
  return acts;
}

// grad [M, E, B, out_{L-1}]; acts: trunk_forward's. The gradients of x (if need[0]), of each
// weight (need[1 + l]) and of each bias (need[1 + L + l]); undefined where not needed.
variable_list trunk_backward(const Tensor& grad_in, const Tensor& x_in, at::TensorList weights,
                             const std::vector<Tensor>& acts, const Shapes& s,
                             const std::vector<bool>& need) {
  const Tensor grad = grad_in.contiguous(), x = rows_contiguous(x_in);
  const bool need_dx = need[0];
  variable_list grads(1 + 2 * s.L);
  for (int64_t l = 0; l < s.L; ++l) {
    if (need[1 + l]) grads[1 + l] = at::empty({s.M, s.E, s.in[l], s.out[l]}, x.options());
    if (need[1 + s.L + l]) grads[1 + s.L + l] = at::empty({s.M, s.E, s.out[l]}, x.options());
  }
  // A unit's own input gradient; summed over the ensemble below where the input is shared.
  Tensor dx_units = need_dx ? at::empty({s.M, s.E, s.B, s.in[0]}, x.options()) : Tensor();
  // How far back the chain runs: a layer below the lowest that needs a gradient needs none.
  int64_t lowest = need_dx ? 0 : s.L;
  for (int64_t l = 0; l < s.L; ++l)
    if (need[1 + l] || need[1 + s.L + l]) lowest = std::min(lowest, l);
  const int64_t widest = *std::max_element(s.in.begin(), s.in.end());
  const int64_t widest_out = *std::max_element(s.out.begin(), s.out.end());
  at::parallel_for(0, s.M * s.E, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> scratch, g(static_cast<size_t>(s.B * std::max(widest, widest_out)));
    std::vector<float> g_in(static_cast<size_t>(s.B * widest));
    for (int64_t u = begin; u < end; ++u) {
      const int64_t m = u / s.E, e = u % s.E;
      // g: dL/d(pre-activation) of layer l, [B, out_l]; the last layer's from the output's.
      {
        const int64_t out = s.out[s.L - 1];
        const float* a = acts[s.L - 1].data_ptr<float>() + u * s.B * out;
        const float* go = grad.data_ptr<float>() + u * s.B * out;
        if (s.relu_last) {
          for (int64_t k = 0; k < s.B * out; ++k) g[k] = a[k] <= 0.0f ? 0.0f : go[k];
        } else {
          std::copy(go, go + s.B * out, g.begin());
        }
      }
      for (int64_t l = s.L - 1; l >= lowest; --l) {
        const int64_t in = s.in[l], out = s.out[l];
        const Rows prev = l > 0 ? Rows{acts[l - 1].data_ptr<float>() + u * s.B * in, in}
                                : Rows{unit_ptr(x, m, s.shared ? 0 : e), x.stride(2)};
        if (grads[1 + s.L + l].defined()) {
          float* db = grads[1 + s.L + l].data_ptr<float>() + u * out;
          std::fill(db, db + out, 0.0f);
          for (int64_t r = 0; r < s.B; ++r)
            for (int64_t j = 0; j < out; ++j) db[j] += g[r * out + j];
        }
        if (grads[1 + l].defined()) {  // dW[i, :] = sum_b prev[b, i] g[b, :]
          float* dw = grads[1 + l].data_ptr<float>() + u * in * out;
          if (out == 1) {  // dW^T [1, in] = g^T prev: vectors along the inputs
            rows_matmul(in, 1, s.B, g.data(), 0, 1, prev.p, prev.stride, nullptr, dw);
          } else {
            rows_matmul(out, in, s.B, prev.p, 1, prev.stride, g.data(), out, nullptr, dw);
          }
        }
        if (l == 0 && !need_dx) break;
        const Rows wt = weight_rows(weights[l], m, e, true, scratch);  // [out, in]
        float* target = l > 0 ? g_in.data() : dx_units.data_ptr<float>() + u * s.B * in;
        rows_matmul(in, s.B, out, g.data(), out, 1, wt.p, wt.stride, nullptr, target);
        if (l > 0) {  // through the ReLU below: the next g
          for (int64_t k = 0; k < s.B * in; ++k) g[k] = prev.p[k] <= 0.0f ? 0.0f : g_in[k];
        }
      }
    }
  });
  if (need_dx) {
    if (!s.shared || s.E == 1) {
      grads[0] = dx_units.view({s.M, s.E, s.B, s.in[0]});
    } else {  // the ensemble's input gradients added in member order
      Tensor dx = at::empty({s.M, 1, s.B, s.in[0]}, x.options());
      const int64_t n = s.B * s.in[0];
      at::parallel_for(0, s.M, 1, [&](int64_t begin, int64_t end) {
        for (int64_t m = begin; m < end; ++m) {
          const float* src = dx_units.data_ptr<float>() + m * s.E * n;
          float* dst = dx.data_ptr<float>() + m * n;
          std::copy(src, src + n, dst);
          for (int64_t e = 1; e < s.E; ++e)
            for (int64_t k = 0; k < n; ++k) dst[k] += src[e * n + k];
        }
      });
      grads[0] = dx;
    }
  }
  return grads;
}

struct MlpTrunk : public torch::autograd::Function<MlpTrunk> {
  static Tensor forward(AutogradContext* ctx, const Tensor& x, at::TensorList weights,
                        at::TensorList biases, bool relu_last) {
    const Shapes s = check(x, weights, biases, relu_last);
    std::vector<Tensor> acts = trunk_forward(x, weights, biases, s);
    variable_list saved{x};
    saved.insert(saved.end(), weights.begin(), weights.end());
    saved.insert(saved.end(), acts.begin(), acts.end());
    ctx->save_for_backward(saved);
    ctx->saved_data["layers"] = s.L;
    ctx->saved_data["relu_last"] = relu_last;
    return acts.back();
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    const int64_t L = ctx->saved_data["layers"].toInt();
    const Tensor& x = saved[0];
    const std::vector<Tensor> weights(saved.begin() + 1, saved.begin() + 1 + L);
    const std::vector<Tensor> acts(saved.begin() + 1 + L, saved.end());
    const bool relu_last = ctx->saved_data["relu_last"].toBool();
    std::vector<bool> need(1 + 2 * L);
    for (int64_t i = 0; i < 1 + 2 * L; ++i) need[i] = ctx->needs_input_grad(i);
    variable_list out =
        trunk_backward(grads[0], x, weights, acts, shapes_of(x, weights, relu_last), need);
    out.emplace_back();  // relu_last
    return out;
  }
};

}  // namespace

Tensor mlp_trunk(const Tensor& x, const std::vector<Tensor>& weights,
                 const std::vector<Tensor>& biases, bool relu_last) {
  bool wants_grad = x.requires_grad();
  for (const Tensor& t : weights) wants_grad = wants_grad || t.requires_grad();
  for (const Tensor& t : biases) wants_grad = wants_grad || t.requires_grad();
  if (at::GradMode::is_enabled() && wants_grad) {
    return MlpTrunk::apply(x, at::TensorList(weights), at::TensorList(biases), relu_last);
  }
  return trunk_forward(x, weights, biases, check(x, weights, biases, relu_last)).back();
}
