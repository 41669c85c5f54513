// The tanh-Gaussian policy's sample: a reparameterised action and its log-probability
// (tacrl.models.networks.Actor.sample), forward and backward, as one kernel call and one C++
// autograd node.
//
// Why: written as torch ops, the sample is about twenty elementwise ops over [B, A] (clamp, exp,
// the product with the noise, tanh, the Gaussian's and the squash's terms, two sums) and as many
// backward nodes, each a pass of its own: at a population's sizes (32 members, 128 samples, 8
// actions) about 0.6 ms of an update, forward and backward, for two samples an update (the
// next action's without gradients). Here one pass over a sample's entries computes everything,
// and the backward pass one more (gru_cells.cpp's squash_forward and squash_backward: the
// exponential is the GRU kernel's, the logarithm Cephes'; tanh as (1 - e^{-2|u|}) / (1 +
// e^{-2|u|}), whose e^{-2|u|} the squash's softplus reuses).
//
// Each member's (weight set's) rows are its own, summed over the action in order: a member gets
// the same bits alone and among others, on any thread count.
#include "sample.h"

#include <ATen/Parallel.h>

#include <vector>

#include "gru_cells.h"

using at::Tensor;
using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

namespace {

void check(const Tensor& mean, const Tensor& log_std, const Tensor& noise) {
  for (const Tensor* t : {&mean, &log_std, &noise}) {
    TORCH_CHECK(t->dim() == 3 && t->sizes() == mean.sizes(),
                "squashed sample: mean, log_std and noise must be [M, B, A] alike");
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                "squashed sample: float32 CPU tensors only");
  }
}

// Member m's [B, A] entries of t as one contiguous run: in place where t holds them so, else
// copied into scratch.
const float* member_entries(const Tensor& t, int64_t m, std::vector<float>& scratch) {
  const int64_t B = t.size(1), A = t.size(2);
  const float* p = t.data_ptr<float>() + m * t.stride(0);
  if (t.stride(2) == 1 && (t.stride(1) == A || B == 1)) return p;
  scratch.resize(static_cast<size_t>(B * A));
  for (int64_t b = 0; b < B; ++b)
    for (int64_t a = 0; a < A; ++a) scratch[b * A + a] = p[b * t.stride(1) + a * t.stride(2)];
  return scratch.data();
}

std::vector<Tensor> sample_forward(const Tensor& mean, const Tensor& log_std, const Tensor& noise,
                                   float lo, float hi) {
  const int64_t M = mean.size(0), B = mean.size(1), A = mean.size(2);
  Tensor action = at::empty({M, B, A}, mean.options());
  Tensor log_prob = at::empty({M, B}, mean.options());
  at::parallel_for(0, M, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> s_mean, s_log_std, s_noise, entries(static_cast<size_t>(B * A));
    for (int64_t m = begin; m < end; ++m) {
      float* act = action.data_ptr<float>() + m * B * A;
      squash_forward(B * A, member_entries(mean, m, s_mean), member_entries(log_std, m, s_log_std),
                     member_entries(noise, m, s_noise), lo, hi, act, entries.data());
      float* lp = log_prob.data_ptr<float>() + m * B;
      for (int64_t b = 0; b < B; ++b) {
        float total = 0.0f;
        for (int64_t a = 0; a < A; ++a) total += entries[b * A + a];
        lp[b] = total;
      }
    }
  });
  return {action, log_prob};
}

struct SquashedSample : public torch::autograd::Function<SquashedSample> {
  static variable_list forward(AutogradContext* ctx, const Tensor& mean, const Tensor& log_std,
                               const Tensor& noise, double lo, double hi) {
    check(mean, log_std, noise);
    std::vector<Tensor> out = sample_forward(mean, log_std, noise, lo, hi);
    ctx->save_for_backward({log_std, noise, out[0]});
    ctx->saved_data["lo"] = lo;
    ctx->saved_data["hi"] = hi;
    return {out[0], out[1]};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    const Tensor &log_std = saved[0], &noise = saved[1], &action = saved[2];
    const float lo = static_cast<float>(ctx->saved_data["lo"].toDouble());
    const float hi = static_cast<float>(ctx->saved_data["hi"].toDouble());
    const int64_t M = action.size(0), B = action.size(1), A = action.size(2);
    // an output the loss does not reach has no gradient: zeros
    const Tensor g_action = grads[0].defined() ? grads[0].contiguous() : at::zeros_like(action);
    const Tensor g_log_prob =
        grads[1].defined() ? grads[1].contiguous() : at::zeros({M, B}, action.options());
    Tensor g_mean = at::empty({M, B, A}, action.options());
    Tensor g_log_std = at::empty({M, B, A}, action.options());
    at::parallel_for(0, M, 1, [&](int64_t begin, int64_t end) {
      std::vector<float> s_log_std, s_noise, g_lp(static_cast<size_t>(B * A));
      for (int64_t m = begin; m < end; ++m) {
        const float* gp = g_log_prob.data_ptr<float>() + m * B;
        for (int64_t b = 0; b < B; ++b)
          for (int64_t a = 0; a < A; ++a) g_lp[b * A + a] = gp[b];
        squash_backward(B * A, member_entries(log_std, m, s_log_std),
                        member_entries(noise, m, s_noise), action.data_ptr<float>() + m * B * A,
                        g_action.data_ptr<float>() + m * B * A, g_lp.data(), lo, hi,
                        g_mean.data_ptr<float>() + m * B * A,
                        g_log_std.data_ptr<float>() + m * B * A);
      }
    });
    return {g_mean, g_log_std, Tensor(), Tensor(), Tensor()};
  }
};

}  // namespace

std::vector<Tensor> squashed_sample(const Tensor& mean, const Tensor& log_std, const Tensor& noise,
                                    double lo, double hi) {
  if (at::GradMode::is_enabled() && (mean.requires_grad() || log_std.requires_grad())) {
    variable_list out = SquashedSample::apply(mean, log_std, noise, lo, hi);
    return {out[0], out[1]};
  }
  check(mean, log_std, noise);
  return sample_forward(mean, log_std, noise, static_cast<float>(lo), static_cast<float>(hi));
}
