// Replay batch gathers with history windows (windows.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

#include <vector>

std::vector<at::Tensor> replay_gather(const at::Tensor& rows, const at::Tensor& next_src,
                                      const at::Tensor& prev_src, const at::Tensor& episode,
                                      const at::Tensor& step, const at::Tensor& terminated,
                                      const at::Tensor& task, const at::Tensor& sampled,
                                      int64_t history_length, int64_t obs_dim, bool with_task);

std::vector<at::Tensor> replay_gather_members(
    const std::vector<at::Tensor>& rows, const std::vector<at::Tensor>& next_src,
    const std::vector<at::Tensor>& prev_src, const std::vector<at::Tensor>& episode,
    const std::vector<at::Tensor>& step, const std::vector<at::Tensor>& terminated,
    const std::vector<at::Tensor>& task, const std::vector<at::Tensor>& sampled,
    const std::vector<int64_t>& member, const std::vector<int64_t>& offset,
    const std::vector<int64_t>& history, int64_t members, int64_t batch, int64_t window_length,
    int64_t obs_dim, bool with_task);
