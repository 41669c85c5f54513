// Per-sample heads (heads.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

at::Tensor gathered_linear(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                           const at::Tensor& index);
