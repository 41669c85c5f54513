// The transformer encoder's newest-token attention (attention.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

#include <vector>

std::vector<at::Tensor> newest_attention_forward(const at::Tensor& history,
                                                 const at::Tensor& token_w,
                                                 const at::Tensor& token_b, const at::Tensor& pos,
                                                 const at::Tensor& in_w, const at::Tensor& in_b,
                                                 const at::Tensor& seeds, double p, double scale,
                                                 int64_t heads);

std::vector<at::Tensor> newest_attention_backward(
    const at::Tensor& grad_token, const at::Tensor& grad_mixed, const at::Tensor& history,
    const at::Tensor& token_w, const at::Tensor& token_b, const at::Tensor& pos,
    const at::Tensor& in_w, const at::Tensor& in_b, const at::Tensor& seeds, double p,
    double scale, int64_t heads);

torch::autograd::variable_list newest_attention_autograd(
    const at::Tensor& history, const at::Tensor& token_w, const at::Tensor& token_b,
    const at::Tensor& pos, const at::Tensor& in_w, const at::Tensor& in_b, const at::Tensor& seeds,
    double p, double scale, int64_t heads);
