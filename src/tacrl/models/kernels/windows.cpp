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

namespace {

// One replay store's columns (see replay_gather), checked.
struct Store {
  const float* table;
  const int32_t* next_src;
  const int32_t* prev_src;
  const int32_t* episode;
  const int32_t* step;
  const bool* terminated;
  const int32_t* task;
  int64_t rows, columns, capacity;
};

Store store_of(const Tensor& rows, const Tensor& next_src, const Tensor& prev_src,
               const Tensor& episode, const Tensor& step, const Tensor& terminated,
               const Tensor& task, int64_t obs_dim) {
  TORCH_CHECK(rows.device().is_cpu() && rows.scalar_type() == at::kFloat && rows.dim() == 2 &&
                  rows.is_contiguous(),
              "replay gather: rows must be a contiguous [R, C] float32 CPU tensor");
  const int64_t R = rows.size(0), C = rows.size(1), cap = episode.size(0);
  TORCH_CHECK(0 < obs_dim && obs_dim < C && 0 < cap && cap < R, "replay gather: bad sizes");
  check_column(next_src, at::kInt, cap, "next_src");
  check_column(prev_src, at::kInt, cap, "prev_src");
  check_column(episode, at::kInt, cap, "episode");
  check_column(step, at::kInt, cap, "step");
  check_column(terminated, at::kBool, cap, "terminated");
  check_column(task, at::kInt, cap, "task");
  return {rows.data_ptr<float>(), next_src.data_ptr<int32_t>(), prev_src.data_ptr<int32_t>(),
          episode.data_ptr<int32_t>(), step.data_ptr<int32_t>(), terminated.data_ptr<bool>(),
          task.data_ptr<int32_t>(), R, C, cap};
}

const int64_t* sampled_rows(const Tensor& sampled) {
  TORCH_CHECK(sampled.device().is_cpu() && sampled.scalar_type() == at::kLong &&
                  sampled.dim() == 1 && sampled.is_contiguous(),
              "replay gather: sampled rows must be a contiguous int64 CPU vector");
  return sampled.data_ptr<int64_t>();
}

// Where sample b of a batch goes: packed [C], next_obs [O], terminated, task (or null) and, with
// windows, the window and the next window [H, C] each (H >= h: the first H - h steps are left
// as they are, zeros from the caller).
struct Sample {
  float* packed;
  float* next_obs;
  float* done;
  int64_t* task;
  float* window;
  float* next_window;
};

// A gather's output tensors, N samples ([N, ...]; a population's K x B as N = K * B, returned
// as [K, B, ...]), zeros or uninitialised, and where sample n of them goes.
struct Outputs {
  Tensor packed, next_obs, done, task, window, next_window;
  float *pk, *no, *dn, *win, *nwin;
  int64_t* tk;
  int64_t C, O, H;

  Outputs(at::IntArrayRef lead, int64_t columns, int64_t obs_dim, int64_t window_length,
          bool with_task, const at::TensorOptions& floats, const at::TensorOptions& longs,
          bool zeroed)
      : C(columns), O(obs_dim), H(window_length) {
    auto make = [&](std::vector<int64_t> trailing, const at::TensorOptions& options, bool used) {
      std::vector<int64_t> shape(lead.begin(), lead.end());
      if (!used) shape[0] = 0;
      shape.insert(shape.end(), trailing.begin(), trailing.end());
      return zeroed ? at::zeros(shape, options) : at::empty(shape, options);
    };
    packed = make({C}, floats, true);
    next_obs = make({O}, floats, true);
    done = make({}, floats, true);
    task = make({}, longs, with_task);
    window = make({H, C}, floats, H > 0);
    next_window = make({H, C}, floats, H > 0);
    pk = packed.data_ptr<float>();
    no = next_obs.data_ptr<float>();
    dn = done.data_ptr<float>();
    tk = with_task ? task.data_ptr<int64_t>() : nullptr;
    win = H > 0 ? window.data_ptr<float>() : nullptr;
    nwin = H > 0 ? next_window.data_ptr<float>() : nullptr;
  }

  Sample at(int64_t n) const {
    return {pk + n * C,
            no + n * O,
            dn + n,
            tk ? tk + n : nullptr,
            win ? win + n * H * C : nullptr,
            nwin ? nwin + n * H * C : nullptr};
  }

  std::vector<Tensor> list() const { return {packed, next_obs, done, task, window, next_window}; }
};

// Sample j of store s into out; false if a row index is outside the store (a corrupted store).
bool gather_sample(const Store& s, int64_t j, int64_t O, int64_t h, int64_t H, const Sample& out) {
  const int64_t C = s.columns, cap = s.capacity;
  if (j < 0 || j >= cap) return false;
  const int64_t next = s.next_src[j];
  if (next < 0 || next >= s.rows) return false;
  std::memcpy(out.packed, s.table + j * C, C * sizeof(float));
  std::memcpy(out.next_obs, s.table + next * C, O * sizeof(float));
  *out.done = s.terminated[j] ? 1.0f : 0.0f;
  if (out.task) *out.task = s.task[j];
  if (h == 0) return true;
  const int32_t episode_j = s.episode[j];
  const int64_t step_j = s.step[j];
  float* win = out.window + (H - h) * C;
  for (int64_t p = 0; p < h; ++p) {
    const int64_t k = h - 1 - p;
    const int64_t r = ((j - k) % cap + cap) % cap;
    const int64_t prev = s.prev_src[r];
    if (prev < 0 || prev >= s.rows) return false;
    // The mask multiplies, as in torch (x * 0 keeps a NaN and gives -0 for negative x).
    const float valid = (s.episode[r] == episode_j && s.step[r] == step_j - k) ? 1.0f : 0.0f;
    const float* o = s.table + r * C;
    const float* a = s.table + prev * C;
    float* dst = win + p * C;
    for (int64_t c = 0; c < O; ++c) dst[c] = o[c] * valid;
    for (int64_t c = O; c < C; ++c) dst[c] = a[c] * valid;
  }
  float* nwin = out.next_window + (H - h) * C;
  std::memcpy(nwin, win + C, (h - 1) * C * sizeof(float));
  float* newest = nwin + (h - 1) * C;
  std::memcpy(newest, s.table + next * C, O * sizeof(float));
  std::memcpy(newest + O, s.table + j * C + O, (C - O) * sizeof(float));
  return true;
}

// Samples [0, B) of a part, each by gather_sample(b) (plain copies: any split over threads
// gives the same bits; small batches run inline); false if any failed.
template <typename F>
bool gather_all(int64_t B, int64_t per_sample, const F& one) {
  std::atomic<bool> bad{false};
  const int64_t grain = std::max<int64_t>(1, 32768 / std::max<int64_t>(1, per_sample));
  at::parallel_for(0, B, grain, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) {
      if (!one(b)) bad.store(true, std::memory_order_relaxed);
    }
  });
  return !bad.load();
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
  TORCH_CHECK(history_length >= 0, "replay gather: negative history length");
  const Store s =
      store_of(rows, next_src, prev_src, episode, step, terminated, task, obs_dim);
  const int64_t* js = sampled_rows(sampled);
  const int64_t B = sampled.size(0), C = s.columns, O = obs_dim, h = history_length;
  const Outputs out({B}, C, O, h, with_task, rows.options(), sampled.options(), false);
  // An index out of range (a corrupted store) stops the call after the loop, as torch's
  // index_select would, instead of reading outside the table.
  const bool ok = gather_all(B, (2 * h + 2) * C,
                             [&](int64_t b) { return gather_sample(s, js[b], O, h, h, out.at(b)); });
  TORCH_CHECK(ok, "replay gather: a row index is outside the store (corrupted store?)");
  return out.list();
}

// A population's replay batches in one call: part p (the columns of a store, as replay_gather
// takes them, and its sampled rows) is written to member[p]'s batch from sample offset[p] on,
// with windows of history[p] steps placed at the end of the population's window_length (the
// steps in front left zero, as the transformer's shorter windows are padded). Returns packed
// [K, B, C], next_obs [K, B, O], terminated [K, B], task [K, B] (empty unless with_task) and the
// windows and next windows [K, B, H, C] (empty for H = 0); samples no part writes are zeros.
std::vector<Tensor> replay_gather_members(
    const std::vector<Tensor>& rows, const std::vector<Tensor>& next_src,
    const std::vector<Tensor>& prev_src, const std::vector<Tensor>& episode,
    const std::vector<Tensor>& step, const std::vector<Tensor>& terminated,
    const std::vector<Tensor>& task, const std::vector<Tensor>& sampled,
    const std::vector<int64_t>& member, const std::vector<int64_t>& offset,
    const std::vector<int64_t>& history, int64_t members, int64_t batch, int64_t window_length,
    int64_t obs_dim, bool with_task) {
  const size_t parts = rows.size();
  TORCH_CHECK(parts > 0 && next_src.size() == parts && prev_src.size() == parts &&
                  episode.size() == parts && step.size() == parts &&
                  terminated.size() == parts && task.size() == parts &&
                  sampled.size() == parts && member.size() == parts &&
                  offset.size() == parts && history.size() == parts,
              "replay gather: every part needs its store's columns, rows, member, offset and "
              "history length");
  const int64_t K = members, B = batch, H = window_length, O = obs_dim;
  const int64_t C = rows[0].size(1);
  TORCH_CHECK(K > 0 && B > 0 && H >= 0, "replay gather: bad population sizes");
  const Outputs out({K, B}, C, O, H, with_task, rows[0].options(), sampled[0].options(), true);
  bool ok = true;
  for (size_t p = 0; p < parts; ++p) {
    const Store s = store_of(rows[p], next_src[p], prev_src[p], episode[p], step[p],
                             terminated[p], task[p], O);
    TORCH_CHECK(s.columns == C, "replay gather: stores of different widths");
    const int64_t* js = sampled_rows(sampled[p]);
    const int64_t n = sampled[p].size(0), k = member[p], first = offset[p], h = history[p];
    TORCH_CHECK(0 <= k && k < K && 0 <= first && first + n <= B && 0 <= h && h <= H &&
                    (h > 0) == (H > 0),
                "replay gather: part ", p, " does not fit the population's batch");
    ok = ok && gather_all(n, (2 * h + 2) * C, [&](int64_t i) {
           return gather_sample(s, js[i], O, h, H, out.at(k * B + first + i));
         });
  }
  TORCH_CHECK(ok, "replay gather: a row index is outside the store (corrupted store?)");
  return out.list();
}
