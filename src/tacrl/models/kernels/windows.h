// Replay batch gather with history windows (windows.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

#include <vector>

std::vector<at::Tensor> replay_gather(const at::Tensor& rows, const at::Tensor& next_src,
                                      const at::Tensor& prev_src, const at::Tensor& episode,
                                      const at::Tensor& step, const at::Tensor& terminated,
                                      const at::Tensor& task, const at::Tensor& sampled,
                                      int64_t history_length, int64_t obs_dim, bool with_task);
