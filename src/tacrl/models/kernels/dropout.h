// Dropout masks from a counter-based hash (dropout.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

at::Tensor dropout_masks(const at::Tensor& seeds, int64_t numel, double p);
