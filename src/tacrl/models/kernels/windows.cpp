// Replay batches with history windows in one pass: what tacrl.buffers.ReplayStore.gather
// computes with about thirty small torch ops (index_select, comparisons, cat, a multiply by the
// validity mask), here as plain copies, so the numbers are the same bits.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cstring>
#include <vector>

#include "windows.h"

using at::Tensor;

namespace {

void check_column(const Tensor& t, at::ScalarType type, int64_t size, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == type && t.dim() == 1 &&
                  t.size(0) == size && t.is_contiguous(),
              "replay gather: ", name, " must be a contiguous CPU column of ", size, " ",
              c10::toString(type), " values, got ", t.sizes(), " ", t.scalar_type());
}

}  // namespace

// rows: the store's [R, C] float32 table ([obs | action | reward] per ring row, then the zero
// row and the slots); next_src, prev_src, episode, step: its int32 ring columns [capacity];
// terminated: bool [capacity]; task: int32 [capacity]; sampled: int64 ring rows [B].
// Returns packed rows [B, C], next_obs [B, O], terminated [B] (float), task [B] (int64; empty
// unless with_task) and, for history_length h > 0, the windows [B, h, C] and the next windows
// [B, h, C] (else empty tensors), exactly as ReplayStore.gather defines them: window position
// p of row j holds row j - k (k = h - 1 - p, modulo the capacity) as (obs, previous action,
// previous reward) times 1 if that row holds the same episode at step step_j - k, else times 0;
// the next window is the window shifted by one with (next_obs_j, action_j, reward_j) appended.
std::vector<Tensor> replay_gather(const Tensor& rows, const Tensor& next_src,
                                  const Tensor& prev_src, const Tensor& episode,
                                  const Tensor& step, const Tensor& terminated, const Tensor& task,
                                  const Tensor& sampled, int64_t history_length, int64_t obs_dim,
                                  bool with_task) {
  TORCH_CHECK(rows.device().is_cpu() && rows.scalar_type() == at::kFloat && rows.dim() == 2 &&
                  rows.is_contiguous(),
              "replay gather: rows must be a contiguous [R, C] float32 CPU tensor");
  const int64_t R = rows.size(0), C = rows.size(1), cap = episode.size(0);
  const int64_t O = obs_dim, h = history_length;
  TORCH_CHECK(0 < O && O < C && 0 < cap && cap < R, "replay gather: bad sizes");
  TORCH_CHECK(h >= 0, "replay gather: negative history length");
  check_column(next_src, at::kInt, cap, "next_src");
  check_column(prev_src, at::kInt, cap, "prev_src");
  check_column(episode, at::kInt, cap, "episode");
  check_column(step, at::kInt, cap, "step");
  check_column(terminated, at::kBool, cap, "terminated");
  check_column(task, at::kInt, cap, "task");
  TORCH_CHECK(sampled.device().is_cpu() && sampled.scalar_type() == at::kLong &&
                  sampled.dim() == 1 && sampled.is_contiguous(),
              "replay gather: sampled rows must be a contiguous int64 CPU vector");
  const int64_t B = sampled.size(0);
  const auto floats = rows.options();
  Tensor packed = at::empty({B, C}, floats);
  Tensor next_obs = at::empty({B, O}, floats);
  Tensor done = at::empty({B}, floats);
  Tensor task_out = at::empty({with_task ? B : 0}, sampled.options());
  Tensor window = at::empty({h > 0 ? B : 0, h, C}, floats);
  Tensor next_window = at::empty({h > 0 ? B : 0, h, C}, floats);

  const float* table = rows.data_ptr<float>();
  const int32_t* nsrc = next_src.data_ptr<int32_t>();
  const int32_t* psrc = prev_src.data_ptr<int32_t>();
  const int32_t* ep = episode.data_ptr<int32_t>();
  const int32_t* st = step.data_ptr<int32_t>();
  const bool* term = terminated.data_ptr<bool>();
  const int32_t* tk = task.data_ptr<int32_t>();
  const int64_t* js = sampled.data_ptr<int64_t>();
  float* pk = packed.data_ptr<float>();
  float* no = next_obs.data_ptr<float>();
  float* dn = done.data_ptr<float>();
  int64_t* to = with_task ? task_out.data_ptr<int64_t>() : nullptr;
  float* win = h > 0 ? window.data_ptr<float>() : nullptr;
  float* nwin = h > 0 ? next_window.data_ptr<float>() : nullptr;
  // An index out of range (a corrupted store) stops the call after the loop, as torch's
  // index_select would, instead of reading outside the table.
  std::atomic<bool> bad{false};
  auto in_table = [&](int64_t r) {
    if (r < 0 || r >= R) {
      bad.store(true, std::memory_order_relaxed);
      return false;
    }
    return true;
  };
  const size_t obs_bytes = O * sizeof(float), rest_bytes = (C - O) * sizeof(float);

  auto one = [&](int64_t b) {
    const int64_t j = js[b];
    if (j < 0 || j >= cap) {
      bad.store(true, std::memory_order_relaxed);
      return;
    }
    const int64_t next = nsrc[j];
    if (!in_table(next)) return;
    std::memcpy(pk + b * C, table + j * C, C * sizeof(float));
    std::memcpy(no + b * O, table + next * C, obs_bytes);
    dn[b] = term[j] ? 1.0f : 0.0f;
    if (to) to[b] = tk[j];
    if (h == 0) return;
    const int32_t episode_j = ep[j];
    const int64_t step_j = st[j];
    float* out = win + b * h * C;
    for (int64_t p = 0; p < h; ++p) {
      const int64_t k = h - 1 - p;
      const int64_t r = ((j - k) % cap + cap) % cap;
      const int64_t prev = psrc[r];
      if (!in_table(prev)) return;
      // The mask multiplies, as in torch (x * 0 keeps a NaN and gives -0 for negative x).
      const float valid = (ep[r] == episode_j && st[r] == step_j - k) ? 1.0f : 0.0f;
      const float* o = table + r * C;
      const float* a = table + prev * C;
      float* dst = out + p * C;
      for (int64_t c = 0; c < O; ++c) dst[c] = o[c] * valid;
      for (int64_t c = O; c < C; ++c) dst[c] = a[c] * valid;
    }
    float* nout = nwin + b * h * C;
    std::memcpy(nout, out + C, (h - 1) * C * sizeof(float));
    float* newest = nout + (h - 1) * C;
    std::memcpy(newest, table + next * C, obs_bytes);
    std::memcpy(newest + O, table + j * C + O, rest_bytes);
  };
  // Plain copies: any split over threads gives the same bits. Small batches run inline.
  const int64_t per_sample = (2 * h + 2) * C;
  const int64_t grain = std::max<int64_t>(1, 32768 / std::max<int64_t>(1, per_sample));
  at::parallel_for(0, B, grain, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) one(b);
  });
  TORCH_CHECK(!bad.load(), "replay gather: a row index is outside the store (corrupted store?)");
  return {packed, next_obs, done, task_out, window, next_window};
}
