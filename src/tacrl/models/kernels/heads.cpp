// Per-sample heads: y[m, b] = x[m, b] @ weight[m, h] + bias[m, h], h = index[m, b], for M
// weight sets at once (M = 1 for a single run, the population size under vmap), as one autograd
// node. The torch ops (tacrl.models.layers.MultiLinear.forward_gathered's fallback) gather each
// sample's weights into a [M, B, in, out] tensor, multiply it by the inputs into another, and
// in the backward pass make two more of that size before adding them into the heads' gradient:
// at a population's sizes (M 16, B 128, a [64, 16] head) that is about 8 MiB a tensor, memory
// traffic that grows with the batch, not with the heads. Here each sample reads its head's
// weights in place, and the backward pass adds each sample's outer product straight into the
// heads' gradient. The arithmetic is each sample's own, in a fixed order (the dot products in
// input order, the gradients summed in sample order), so a member's numbers do not depend on
// the other members.
#include "heads.h"

#include <algorithm>
#include <vector>

using at::Tensor;
using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

namespace {

struct Sizes {
  int64_t M, B, H, in, out;
};

Sizes check(const Tensor& x, const Tensor& weight, const Tensor& bias, const Tensor& index) {
  TORCH_CHECK(x.dim() == 3 && weight.dim() == 4 && bias.dim() == 3 && index.dim() == 2,
              "gathered heads: x [M, B, in], weight [M, H, in, out], bias [M, H, out], "
              "index [M, B] expected");
  for (const Tensor* t : {&x, &weight, &bias}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                "gathered heads: float32 CPU tensors only");
  }
  TORCH_CHECK(index.scalar_type() == at::kLong, "gathered heads: index must be int64");
  const Sizes s{x.size(0), x.size(1), weight.size(1), weight.size(2), weight.size(3)};
  TORCH_CHECK(x.size(2) == s.in && weight.size(0) == s.M && bias.size(0) == s.M &&
                  bias.size(1) == s.H && bias.size(2) == s.out && index.size(0) == s.M &&
                  index.size(1) == s.B,
              "gathered heads: mismatched shapes");
  return s;
}

// A member's [H, in, out] block contiguous (a population's table rows are, members apart).
Tensor members_contiguous(const Tensor& t) {
  bool inner = true;
  int64_t expected = 1;
  for (int64_t d = t.dim() - 1; d >= 1; --d) {
    inner = inner && (t.size(d) == 1 || t.stride(d) == expected);
    expected *= t.size(d);
  }
  return inner ? t : t.contiguous();
}

Tensor heads_forward(const Tensor& x_in, const Tensor& weight_in, const Tensor& bias_in,
                     const Tensor& index_in) {
  const Sizes s = check(x_in, weight_in, bias_in, index_in);
  const Tensor x = x_in.contiguous(), index = index_in.contiguous();
  const Tensor weight = members_contiguous(weight_in), bias = members_contiguous(bias_in);
  Tensor y = at::empty({s.M, s.B, s.out}, x.options());
  const float* xp = x.data_ptr<float>();
  const int64_t* ip = index.data_ptr<int64_t>();
  float* yp = y.data_ptr<float>();
  std::vector<float> acc(s.out);
  for (int64_t m = 0; m < s.M; ++m) {
    const float* wm = weight.data_ptr<float>() + m * weight.stride(0);
    const float* bm = bias.data_ptr<float>() + m * bias.stride(0);
    for (int64_t b = 0; b < s.B; ++b) {
      const int64_t h = ip[m * s.B + b];
      TORCH_CHECK(h >= 0 && h < s.H, "gathered heads: index ", h, " out of range [0, ", s.H,
                  ")");
      const float* w = wm + h * s.in * s.out;
      const float* xb = xp + (m * s.B + b) * s.in;
      std::fill(acc.begin(), acc.end(), 0.0f);
      for (int64_t i = 0; i < s.in; ++i) {
        const float xi = xb[i];
        const float* wi = w + i * s.out;
        for (int64_t o = 0; o < s.out; ++o) acc[o] += xi * wi[o];
      }
      float* yb = yp + (m * s.B + b) * s.out;
      const float* bh = bm + h * s.out;
      for (int64_t o = 0; o < s.out; ++o) yb[o] = acc[o] + bh[o];
    }
  }
  return y;
}

// Gradients of x (if need_dx), weight and bias; the heads no sample picks get exact zeros.
std::vector<Tensor> heads_backward(const Tensor& grad_in, const Tensor& x_in,
                                   const Tensor& weight_in, const Tensor& index_in, int64_t H,
                                   bool need_dx) {
  const Tensor g = grad_in.contiguous(), x = x_in.contiguous(), index = index_in.contiguous();
  const Tensor weight = members_contiguous(weight_in);
  const int64_t M = x.size(0), B = x.size(1), in = x.size(2), out = g.size(2);
  Tensor dw = at::zeros({M, H, in, out}, x.options());
  Tensor db = at::zeros({M, H, out}, x.options());
  Tensor dx = need_dx ? at::empty({M, B, in}, x.options()) : Tensor();
  const float* gp = g.data_ptr<float>();
  const float* xp = x.data_ptr<float>();
  const int64_t* ip = index.data_ptr<int64_t>();
  for (int64_t m = 0; m < M; ++m) {
    const float* wm = weight.data_ptr<float>() + m * weight.stride(0);
    float* dwm = dw.data_ptr<float>() + m * H * in * out;
    float* dbm = db.data_ptr<float>() + m * H * out;
    for (int64_t b = 0; b < B; ++b) {
      const int64_t h = ip[m * B + b];
      const float* gb = gp + (m * B + b) * out;
      const float* xb = xp + (m * B + b) * in;
      float* dwh = dwm + h * in * out;
      for (int64_t i = 0; i < in; ++i) {
        const float xi = xb[i];
        float* row = dwh + i * out;
        for (int64_t o = 0; o < out; ++o) row[o] += xi * gb[o];
      }
      float* dbh = dbm + h * out;
      for (int64_t o = 0; o < out; ++o) dbh[o] += gb[o];
      if (need_dx) {
        const float* w = wm + h * in * out;
        float* dxb = dx.data_ptr<float>() + (m * B + b) * in;
        for (int64_t i = 0; i < in; ++i) {
          const float* wi = w + i * out;
          float sum = 0.0f;
          for (int64_t o = 0; o < out; ++o) sum += wi[o] * gb[o];
          dxb[i] = sum;
        }
      }
    }
  }
  return {dx, dw, db};
}

struct GatheredLinear : public torch::autograd::Function<GatheredLinear> {
  static Tensor forward(AutogradContext* ctx, const Tensor& x, const Tensor& weight,
                        const Tensor& bias, const Tensor& index) {
    ctx->save_for_backward({x, weight, index});
    ctx->saved_data["heads"] = weight.size(1);
    return heads_forward(x, weight, bias, index);
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    std::vector<Tensor> g =
        heads_backward(grads[0], saved[0], saved[1], saved[2], ctx->saved_data["heads"].toInt(),
                       ctx->needs_input_grad(0));
    return {g[0], g[1], g[2], Tensor()};
  }
};

}  // namespace

at::Tensor gathered_linear(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                           const at::Tensor& index) {
  return GatheredLinear::apply(x, weight, bias, index);
}
