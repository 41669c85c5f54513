// The tanh-Gaussian policy's sample (sample.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

// (tanh(u), the log-probability of tanh(u)) with u = mean + e^clamp(log_std, lo, hi) noise, for
// M weight sets: mean, log_std, noise [M, B, A] (any row strides, entries contiguous); returns
// action [M, B, A] and log_prob [M, B]. One autograd node where grad mode is on and mean or
// log_std requires a gradient (noise gets none), else a plain forward pass.
std::vector<at::Tensor> squashed_sample(const at::Tensor& mean, const at::Tensor& log_std,
                                        const at::Tensor& noise, double lo, double hi);
