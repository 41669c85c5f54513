// The fused MLP trunk (trunk.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

// relu(... relu(x W_0 + b_0) ... W_{L-1} + b_{L-1}) for M weight sets of E ensemble members
// (without the last ReLU unless relu_last: a linear output layer, e.g. a critic's Q-value):
// x [M, Ex, B, I] (Ex = 1: one input for the whole ensemble, or Ex = E), weights[l]
// [M, E, in_l, out_l], biases[l] [M, E, out_l]; returns [M, E, B, out_{L-1}]. One autograd node
// where grad mode is on and an operand requires a gradient, else a plain forward pass.
at::Tensor mlp_trunk(const at::Tensor& x, const std::vector<at::Tensor>& weights,
                     const std::vector<at::Tensor>& biases, bool relu_last);
