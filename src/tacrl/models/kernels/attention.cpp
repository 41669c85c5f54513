// The transformer encoder's front, fused: from the history window to the newest token's
// attention output, forward and backward, for M weight sets at once (M = 1 for a single run,
// the population size under vmap). What it computes, per window [L, D] (tacrl.models.encoders.
// TransformerEncoder, one layer):
//
//   tokens = dropout((history W_t^T + b_t) * scale + pos)       (no W_t, b_t: zero-padded history)
//   k, v   = tokens W_k^T + b_k, tokens W_v^T + b_v              ([L, W] each)
//   q      = tokens[L - 1] W_q^T + b_q                           (the newest token's query)
//   p      = softmax over the window's valid steps of q . k / sqrt(d_head), per head
//   mixed  = sum_j dropout(p)_j v_j                              (heads side by side: [W])
//
// and returns the newest token and mixed ([M, B, W] each); the rest of the layer (the output
// projection, residual, norms, feed-forward) runs as torch ops on [B, W] rows. Why: written as
// torch ops, each of these steps reads and writes a [members, batch, L, W] tensor (2 MiB for a
// population of 32 at a batch of 128), about 40 of them forward and backward a call, and at
// that size each op waited on memory: the encoder took most of an ER-TX update. Here the work is
// done in units of 64 windows of one member whose rows stay in the cache, with the
// register-blocked matmul of gru_cells.cpp, and nothing of size [L, W] per window goes
// through memory but what the backward pass reads back.
//
// Layout inside a unit: feature-major rows, one row per feature (and per head, per window step),
// of the unit's w windows side by side, so that every step vectorises over windows. Valid steps:
// a step is padding when it and every step before it are all-zero tuples; the newest is always
// valid (as the torch ops). Dropout masks are those of tacrl.models.dropout (the same hash, the
// same element numbering as the [B, L, W] tokens and the [B, H, 1, L] attention weights), so the
// kernel drops what the torch ops drop. Units are fixed blocks of windows, each summing its own
// weight gradients, added per member in unit order: the bits do not depend on the thread count,
// and a population member's are its single run's.
#include "attention.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <limits>

#include "dropout.h"
#include "gru_cells.h"

using at::Tensor;

namespace {

constexpr int64_t kUnit = 64;  // windows per unit

struct Dims {
  int64_t M, B, L, D, W, H, dh;
  bool embed, drop;
  int64_t per_member() const { return (B + kUnit - 1) / kUnit; }
};

// One unit's buffers, carved from its scratch: rows of n = L * w entries (or w) for its w
// windows, feature-major. The backward pass runs its unit's forward pass again into them
// rather than reading saved buffers back from memory: they are 1.2 KB a window (5 MB a call in
// a population of 32), and inside a population's update the forward pass that wrote them took
// 3.4 ms a call against 1.5 ms for the same call alone.
struct Unit {
  float *xs, *valid, *mixed, *top, *flat, *kv, *tok, *mask_tok, *q, *prob, *mask_prob;
};

// The sizes of a unit's buffers, in Unit's order.
std::array<int64_t, 11> unit_sizes(const Dims& d) {
  const int64_t L = d.L, W = d.W, G = kUnit;
  return {d.D * L * G, L * G,     W * G,     G,     L * W * G,   2 * W * L * G,
          W * L * G,   W * L * G, W * G, d.H * L * G, d.H * L * G};
}

int64_t unit_floats(const Dims& d) {
  int64_t total = 0;
  for (int64_t size : unit_sizes(d)) total += size;
  return total;
}

Unit carve(const Dims& d, float* at) {
  Unit u{};
  float** rows[] = {&u.xs, &u.valid, &u.mixed, &u.top, &u.flat, &u.kv,
                    &u.tok, &u.mask_tok, &u.q, &u.prob, &u.mask_prob};
  const std::array<int64_t, 11> sizes = unit_sizes(d);
  for (size_t i = 0; i < sizes.size(); ++i) {
    *rows[i] = at;
    at += sizes[i];
  }
  return u;
}

Dims dims_of(const Tensor& history, const Tensor& token_w, const Tensor& in_w, const Tensor& seeds,
             double p, int64_t heads) {
  TORCH_CHECK(history.dim() == 4, "newest attention: history must be [M, B, L, D], got ",
              history.sizes());
  for (const Tensor* t : {&history, &token_w, &in_w}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(),
                "newest attention: float32 CPU tensors only");
  }
  Dims d{};
  d.M = history.size(0);
  d.B = history.size(1);
  d.L = history.size(2);
  d.D = history.size(3);
  TORCH_CHECK(in_w.dim() == 3 && in_w.size(0) == d.M && in_w.size(1) == 3 * in_w.size(2),
              "newest attention: in_w must be [M, 3W, W], got ", in_w.sizes());
  d.W = in_w.size(2);
  d.H = heads;
  TORCH_CHECK(heads >= 1 && d.W % heads == 0, "newest attention: ", heads,
              " heads do not divide width ", d.W);
  d.dh = d.W / heads;
  d.embed = token_w.numel() > 0;
  if (d.embed) {
    TORCH_CHECK(token_w.sizes() == at::IntArrayRef({d.M, d.W, d.D}),
                "newest attention: token_w must be [M, W, D], got ", token_w.sizes());
  } else {
    TORCH_CHECK(d.W >= d.D, "newest attention: without token embedding W >= D is needed");
  }
  d.drop = p > 0.0;
  if (d.drop) {
    TORCH_CHECK(seeds.scalar_type() == at::kLong && seeds.sizes() == at::IntArrayRef({d.M, 2}),
                "newest attention: seeds must be [M, 2] int64, got ", seeds.sizes());
  }
  return d;
}

// Blocks of 16 windows: the rows a block reads stay in the L1 cache while it writes runs of 16
// contiguous entries of each feature-major row.
constexpr int64_t kBlock = 16;

// tile[c * L * w + l * w + b] = src[(b * L + l) * C + c] for the unit's w windows: a [w, L, C]
// block, window-major, to feature-major rows.
void to_feature_major(const float* src, int64_t w, int64_t L, int64_t C, float* tile) {
  const int64_t n = L * w;
  for (int64_t bb = 0; bb < w; bb += kBlock) {
    const int64_t be = std::min(w, bb + kBlock);
    for (int64_t c = 0; c < C; ++c)
      for (int64_t l = 0; l < L; ++l) {
        float* row = tile + c * n + l * w;
        for (int64_t b = bb; b < be; ++b) row[b] = src[(b * L + l) * C + c];
      }
  }
}

// tile = the dropout mask of tacrl.models.dropout for elements [b0 * L * C, (b0 + w) * L * C)
// of a [B, L, C] tensor (the unit's windows), feature-major: dropout.cpp's hash over the
// contiguous range, then the block transposed.
void mask_tile(uint64_t key, uint64_t threshold, float scale, int64_t b0, int64_t w, int64_t L,
               int64_t C, float* flat, float* tile) {
  dropout_fill(flat, b0 * L * C, w * L * C, key, threshold, scale);
  to_feature_major(flat, w, L, C, tile);
}

// out[r * out_stride] += the sum of the n entries of row r (rows a_stride apart) for r < rows:
// a bias gradient, by rows_dot with a row of ones (its sums in vector lanes).
void row_sums(int64_t n, int64_t rows, const float* a, int64_t a_stride, const float* ones,
              float* out, int64_t out_stride) {
  rows_dot(n, rows, a, a_stride, 1, ones, 0, out, out_stride);
}

struct Inputs {
  const float* history;
  int64_t stride[4];
  const float *token_w, *token_b, *pos, *in_w, *in_b;
  const int64_t* seeds;
  uint64_t threshold;
  float drop_scale;
  float scale, root;  // the token scale, sqrt(d_head)
};

// One unit's forward pass: member m, windows [b0, b0 + w), into its buffers U; the newest
// token and the attention output into out_tok, out_mixed ([M, B, W]; null: not wanted).
void forward_unit(const Dims& d, const Inputs& in, int64_t m, int64_t b0, int64_t w,
                  const Unit& U, float* out_tok, float* out_mixed) {
  const int64_t L = d.L, D = d.D, W = d.W, H = d.H, dh = d.dh, n = L * w;
  float *xs = U.xs, *valid = U.valid, *mixed = U.mixed, *top = U.top, *flat = U.flat;
  float *kv = U.kv, *tok = U.tok, *mask_tok = U.mask_tok, *q = U.q, *prob = U.prob;
  float* mask_prob = U.mask_prob;

  const float* xm = in.history + m * in.stride[0] + b0 * in.stride[1];
  // In the window's memory order, so that the reads stream (the unit's rows it writes stay in
  // the cache), noting which steps hold a nonzero (or NaN) element on the way.
  for (int64_t b = 0; b < w; ++b)
    for (int64_t l = 0; l < L; ++l) {
      const float* src = xm + b * in.stride[1] + l * in.stride[2];
      float* dst = xs + l * w + b;
      // Nonzero or NaN: any bit but the sign's (an OR of the bits: a sum of the magnitudes is a
      // chain of float additions, 4 cycles an element).
      uint32_t bits = 0;
      for (int64_t c = 0; c < D; ++c) {
        const float x = src[c * in.stride[3]];
        dst[c * n] = x;
        uint32_t word;
        std::memcpy(&word, &x, sizeof word);
        bits |= word;
      }
      valid[l * w + b] = (bits & 0x7FFFFFFFu) != 0 ? 1.0f : 0.0f;
    }
  // Valid from the first nonzero step on; the newest always.
  for (int64_t l = 1; l < L; ++l)
    for (int64_t b = 0; b < w; ++b)
      valid[l * w + b] = (valid[l * w + b] != 0.0f || valid[(l - 1) * w + b] != 0.0f) ? 1.0f : 0.0f;
  for (int64_t b = 0; b < w; ++b) valid[(L - 1) * w + b] = 1.0f;

  const float* pos = in.pos + m * L * W;
  if (d.embed) {
    rows_matmul(n, W, D, in.token_w + m * W * D, D, 1, xs, n, nullptr, tok);
    const float* bias = in.token_b + m * W;
    for (int64_t c = 0; c < W; ++c)
      for (int64_t l = 0; l < L; ++l) {
        float* t = tok + c * n + l * w;
        const float add = pos[l * W + c];
        for (int64_t b = 0; b < w; ++b) t[b] = (t[b] + bias[c]) * in.scale + add;
      }
  } else {
    for (int64_t c = 0; c < W; ++c)
      for (int64_t l = 0; l < L; ++l) {
        float* t = tok + c * n + l * w;
        const float add = pos[l * W + c];
        for (int64_t b = 0; b < w; ++b) t[b] = (c < D ? xs[c * n + l * w + b] : 0.0f) + add;
      }
  }
  if (d.drop) {
    const uint64_t key = dropout_mix(static_cast<uint64_t>(in.seeds[2 * m]));
    mask_tile(key, in.threshold, in.drop_scale, b0, w, L, W, flat, mask_tok);
    for (int64_t i = 0; i < W * n; ++i) tok[i] *= mask_tok[i];
  }

  const float* iw = in.in_w + m * 3 * W * W;
  const float* ib = in.in_b + m * 3 * W;
  rows_matmul(n, 2 * W, W, iw + W * W, W, 1, tok, n, nullptr, kv);
  for (int64_t r = 0; r < 2 * W; ++r)
    for (int64_t i = 0; i < n; ++i) kv[r * n + i] += ib[W + r];
  rows_matmul(w, W, W, iw, W, 1, tok + (L - 1) * w, n, nullptr, q);
  for (int64_t c = 0; c < W; ++c)
    for (int64_t b = 0; b < w; ++b) q[c * w + b] += ib[c];

  if (d.drop) {
    const uint64_t key = dropout_mix(static_cast<uint64_t>(in.seeds[2 * m + 1]));
    mask_tile(key, in.threshold, in.drop_scale, b0, w, H, L, flat, mask_prob);  // [L, H, w]
  }
  const float lowest = -std::numeric_limits<float>::infinity();
  for (int64_t h = 0; h < H; ++h) {
    for (int64_t j = 0; j < L; ++j) {
      float* s = prob + (j * H + h) * w;
      std::fill(s, s + w, 0.0f);
      for (int64_t e = 0; e < dh; ++e) {
        const float* qe = q + (h * dh + e) * w;
        const float* ke = kv + (h * dh + e) * n + j * w;
        for (int64_t b = 0; b < w; ++b) s[b] += qe[b] * ke[b];
      }
      for (int64_t b = 0; b < w; ++b) s[b] /= in.root;
    }
    // Softmax over the valid steps (a NaN score passes through, as in the torch ops).
    std::fill(top, top + w, lowest);
    for (int64_t j = 0; j < L; ++j) {
      const float* s = prob + (j * H + h) * w;
      const float* v = valid + j * w;
      for (int64_t b = 0; b < w; ++b) top[b] = (v[b] != 0.0f && s[b] > top[b]) ? s[b] : top[b];
    }
    for (int64_t j = 0; j < L; ++j) {
      float* s = prob + (j * H + h) * w;
      for (int64_t b = 0; b < w; ++b) s[b] -= top[b];
      exp_row(w, s, s);
      const float* v = valid + j * w;
      for (int64_t b = 0; b < w; ++b) s[b] = v[b] != 0.0f ? s[b] : 0.0f;
    }
    std::fill(top, top + w, 0.0f);
    for (int64_t j = 0; j < L; ++j) {
      const float* s = prob + (j * H + h) * w;
      for (int64_t b = 0; b < w; ++b) top[b] += s[b];
    }
    for (int64_t j = 0; j < L; ++j) {
      float* s = prob + (j * H + h) * w;
      for (int64_t b = 0; b < w; ++b) s[b] /= top[b];
    }
    for (int64_t e = 0; e < dh; ++e) {
      float* out = mixed + (h * dh + e) * w;
      std::fill(out, out + w, 0.0f);
      for (int64_t j = 0; j < L; ++j) {
        const float* pj = prob + (j * H + h) * w;
        const float* mj = mask_prob + (j * H + h) * w;
        const float* v = kv + (W + h * dh + e) * n + j * w;
        if (d.drop) {
          for (int64_t b = 0; b < w; ++b) out[b] += (pj[b] * mj[b]) * v[b];
        } else {
          for (int64_t b = 0; b < w; ++b) out[b] += pj[b] * v[b];
        }
      }
    }
  }

  if (!out_tok) return;
  const float* newest = tok + (L - 1) * w;
  for (int64_t b = 0; b < w; ++b) {
    float* ot = out_tok + (m * d.B + b0 + b) * W;
    float* om = out_mixed + (m * d.B + b0 + b) * W;
    for (int64_t c = 0; c < W; ++c) {
      ot[c] = newest[c * n + b];
      om[c] = mixed[c * w + b];
    }
  }
}

Inputs inputs_of(const Dims& d, const Tensor& history, const Tensor& token_w, const Tensor& token_b,
                 const Tensor& pos, const Tensor& in_w, const Tensor& in_b, const Tensor& seeds,
                 double p, double scale) {
  Inputs in{};
  in.history = history.data_ptr<float>();
  for (int i = 0; i < 4; ++i) in.stride[i] = history.stride(i);
  in.token_w = d.embed ? token_w.data_ptr<float>() : nullptr;
  in.token_b = d.embed ? token_b.data_ptr<float>() : nullptr;
  in.pos = pos.data_ptr<float>();
  in.in_w = in_w.data_ptr<float>();
  in.in_b = in_b.data_ptr<float>();
  in.seeds = d.drop ? seeds.data_ptr<int64_t>() : nullptr;
  in.threshold = d.drop ? dropout_threshold(p) : 0;
  in.drop_scale = d.drop ? dropout_scale(p) : 1.0f;
  in.scale = static_cast<float>(scale);
  in.root = std::sqrt(static_cast<float>(d.dh));
  return in;
}

// The operands checked and made contiguous (kept alive here), and their raw pointers.
struct Operands {
  Dims d;
  Tensor token_w, token_b, pos, in_w, in_b, seeds;
  Inputs in;
};

Operands operands_of(const Tensor& history, const Tensor& token_w, const Tensor& token_b,
                     const Tensor& pos, const Tensor& in_w, const Tensor& in_b,
                     const Tensor& seeds, double p, double scale, int64_t heads) {
  Operands o;
  o.d = dims_of(history, token_w, in_w, seeds, p, heads);
  o.token_w = token_w.contiguous();
  o.token_b = token_b.contiguous();
  o.pos = pos.contiguous();
  o.in_w = in_w.contiguous();
  o.in_b = in_b.contiguous();
  o.seeds = seeds.contiguous();
  TORCH_CHECK(o.pos.sizes() == at::IntArrayRef({o.d.M, o.d.L, o.d.W}),
              "newest attention: pos must be [M, L, W], got ", o.pos.sizes());
  o.in = inputs_of(o.d, history, o.token_w, o.token_b, o.pos, o.in_w, o.in_b, o.seeds, p, scale);
  return o;
}

}  // namespace

// history [M, B, L, D] (any strides), token_w [M, W, D] and token_b [M, W] (empty: no token
// embedding), pos [M, L, W] (the positional rows of the window's slots), in_w [M, 3W, W] and
// in_b [M, 3W] (the attention's packed q, k, v projections), seeds [M, 2] (the tokens' and the
// attention weights' dropout seeds; read only when p > 0), scale: the tokens' scale. Returns the
// newest token [M, B, W] and the attention output [M, B, W].
std::vector<Tensor> newest_attention_forward(const Tensor& history, const Tensor& token_w,
                                             const Tensor& token_b, const Tensor& pos,
                                             const Tensor& in_w, const Tensor& in_b,
                                             const Tensor& seeds, double p, double scale,
                                             int64_t heads) {
  const Operands o =
      operands_of(history, token_w, token_b, pos, in_w, in_b, seeds, p, scale, heads);
  const Dims& d = o.d;
  const int64_t per_member = d.per_member(), units = d.M * per_member;
  const auto options = history.options();
  Tensor out_tok = at::empty({d.M, d.B, d.W}, options);
  Tensor out_mixed = at::empty({d.M, d.B, d.W}, options);
  const int64_t per_scratch = unit_floats(d);
  Tensor scratch = at::empty({units, per_scratch}, options);
  at::parallel_for(0, units, 1, [&](int64_t begin, int64_t end) {
    for (int64_t u = begin; u < end; ++u) {
      const int64_t m = u / per_member, b0 = (u % per_member) * kUnit;
      const int64_t w = std::min(d.B, b0 + kUnit) - b0;
      const Unit U = carve(d, scratch.data_ptr<float>() + u * per_scratch);
      forward_unit(d, o.in, m, b0, w, U, out_tok.data_ptr<float>(), out_mixed.data_ptr<float>());
    }
  });
  return {out_tok, out_mixed};
}

// grad_token, grad_mixed: [M, B, W] (either undefined: zero); the rest as the forward pass's.
// Returns the gradients of token_w, token_b (undefined without token embedding), pos, in_w and
// in_b.
std::vector<Tensor> newest_attention_backward(const Tensor& grad_token_in,
                                              const Tensor& grad_mixed_in, const Tensor& history,
                                              const Tensor& token_w, const Tensor& token_b,
                                              const Tensor& pos, const Tensor& in_w,
                                              const Tensor& in_b, const Tensor& seeds, double p,
                                              double scale, int64_t heads) {
  const Operands o =
      operands_of(history, token_w, token_b, pos, in_w, in_b, seeds, p, scale, heads);
  const Dims& d = o.d;
  const Tensor grad_token = grad_token_in.defined() ? grad_token_in.contiguous() : Tensor();
  const Tensor grad_mixed = grad_mixed_in.defined() ? grad_mixed_in.contiguous() : Tensor();
  const int64_t M = d.M, B = d.B, L = d.L, D = d.D, W = d.W, H = d.H, dh = d.dh;
  // The accumulators' rows: a weight row's gradient, then its bias's.
  const int64_t Wp = W + 1, Dp = D + 1;
  const int64_t per_member = d.per_member(), units = M * per_member, G = kUnit;
  const auto options = history.options();
  // Per unit: its forward pass's buffers, the incoming gradients (transposed), dL/d(k, v),
  // dL/dq, the attention's per-step gradient rows, a row of sums, dL/dtokens and a [W, w]
  // temporary.
  const int64_t per_forward = unit_floats(d);
  const int64_t per_scratch =
      per_forward + (2 * W + 2 * W * L + W + L + 1 + W * L + W + L) * G;
  const int64_t per_acc = 2 * W * Wp + W * Wp + L * W + W * Dp;
  Tensor scratch = at::empty({units, per_scratch}, options);
  Tensor acc = at::empty({units, per_acc}, options);
  const float* gtp = grad_token.defined() ? grad_token.data_ptr<float>() : nullptr;
  const float* gmp = grad_mixed.defined() ? grad_mixed.data_ptr<float>() : nullptr;
  const float* iwp = o.in_w.data_ptr<float>();
  const float root = std::sqrt(static_cast<float>(dh));
  const float token_scale = static_cast<float>(scale);
  auto run_unit = [&](int64_t u) {
    const int64_t m = u / per_member, b0 = (u % per_member) * G;
    const int64_t w = std::min(B, b0 + G) - b0, n = L * w;
    float* unit_scratch = scratch.data_ptr<float>() + u * per_scratch;
    const Unit U = carve(d, unit_scratch);
    forward_unit(d, o.in, m, b0, w, U, nullptr, nullptr);
    const float *tok = U.tok, *mask_tok = U.mask_tok, *q = U.q, *kv = U.kv;
    const float *prob = U.prob, *mask_prob = U.mask_prob;
    float* gm = unit_scratch + per_forward;                    // [W, w]
    float* gx = gm + W * G;                                    // [W, w]
    float* gkv = gx + W * G;                                   // [2W, n]
    float* gq = gkv + 2 * W * L * G;                           // [W, w]
    float* gp = gq + W * G;                                    // [L, w]
    float* sums = gp + L * G;                                  // [w]
    float* gtok = sums + G;                                    // [W, n]
    float* tmp = gtok + W * L * G;                             // [W, w]
    float* ones = tmp + W * G;                                 // [n]
    std::fill(ones, ones + n, 1.0f);
    float* acc_kv = acc.data_ptr<float>() + u * per_acc;       // [2W, Wp]
    float* acc_q = acc_kv + 2 * W * Wp;                        // [W, Wp]
    float* acc_pos = acc_q + W * Wp;                           // [L, W]
    float* acc_t = acc_pos + L * W;                            // [W, Dp]
    std::fill(acc_kv, acc_kv + per_acc, 0.0f);
    const float* iw = iwp + m * 3 * W * W;
    for (int64_t b = 0; b < w; ++b)
      for (int64_t c = 0; c < W; ++c) {
        const int64_t at = (m * B + b0 + b) * W + c;
        gm[c * w + b] = gmp ? gmp[at] : 0.0f;
        gx[c * w + b] = gtp ? gtp[at] : 0.0f;
      }
    for (int64_t h = 0; h < H; ++h) {
      // dL/d(dropped weights), then dL/dv = dropped weights x dL/dmixed
      for (int64_t j = 0; j < L; ++j) {
        float* g = gp + j * w;
        const float* pj = prob + (j * H + h) * w;
        const float* mj = mask_prob + (j * H + h) * w;
        std::fill(g, g + w, 0.0f);
        for (int64_t e = 0; e < dh; ++e) {
          const float* ge = gm + (h * dh + e) * w;
          const float* v = kv + (W + h * dh + e) * n + j * w;
          float* gv = gkv + (W + h * dh + e) * n + j * w;
          for (int64_t b = 0; b < w; ++b) g[b] += ge[b] * v[b];
          if (d.drop) {
            for (int64_t b = 0; b < w; ++b) gv[b] = (pj[b] * mj[b]) * ge[b];
          } else {
            for (int64_t b = 0; b < w; ++b) gv[b] = pj[b] * ge[b];
          }
        }
        if (d.drop)
          for (int64_t b = 0; b < w; ++b) g[b] *= mj[b];
      }
      // The softmax's backward pass: p (g - sum_j p_j g_j), then the score's 1 / sqrt(d_head).
      std::fill(sums, sums + w, 0.0f);
      for (int64_t j = 0; j < L; ++j) {
        const float* pj = prob + (j * H + h) * w;
        const float* g = gp + j * w;
        for (int64_t b = 0; b < w; ++b) sums[b] += pj[b] * g[b];
      }
      for (int64_t j = 0; j < L; ++j) {
        const float* pj = prob + (j * H + h) * w;
        float* g = gp + j * w;
        for (int64_t b = 0; b < w; ++b) g[b] = pj[b] * (g[b] - sums[b]) / root;
      }
      for (int64_t e = 0; e < dh; ++e) {
        float* gqe = gq + (h * dh + e) * w;
        const float* qe = q + (h * dh + e) * w;
        std::fill(gqe, gqe + w, 0.0f);
        for (int64_t j = 0; j < L; ++j) {
          const float* g = gp + j * w;
          const float* k = kv + (h * dh + e) * n + j * w;
          float* gk = gkv + (h * dh + e) * n + j * w;
          for (int64_t b = 0; b < w; ++b) {
            gqe[b] += g[b] * k[b];
            gk[b] = g[b] * qe[b];
          }
        }
      }
    }
    // Weight gradients, as products of feature-major rows: dW_kv += dL/d(k, v) tokens^T,
    // dW_q += dL/dq newest^T, the biases' the rows' sums.
    rows_dot(n, 2 * W, gkv, n, W, tok, n, acc_kv, Wp);
    rows_dot(w, W, gq, w, W, tok + (L - 1) * w, n, acc_q, Wp);
    row_sums(n, 2 * W, gkv, n, ones, acc_kv + W, Wp);
    row_sums(w, W, gq, w, ones, acc_q + W, Wp);
    // dL/dtokens = W_kv^T dL/d(k, v), and at the newest step also W_q^T dL/dq + dL/dnewest.
    rows_matmul(n, W, 2 * W, iw + W * W, 1, W, gkv, n, nullptr, gtok);
    rows_matmul(w, W, W, iw, 1, W, gq, w, gx, tmp);
    for (int64_t c = 0; c < W; ++c) {
      float* g = gtok + c * n + (L - 1) * w;
      for (int64_t b = 0; b < w; ++b) g[b] += tmp[c * w + b];
    }
    if (d.drop)
      for (int64_t i = 0; i < W * n; ++i) gtok[i] *= mask_tok[i];
    for (int64_t l = 0; l < L; ++l) row_sums(w, W, gtok + l * w, n, ones, acc_pos + l * W, 1);
    if (d.embed) {
      for (int64_t i = 0; i < W * n; ++i) gtok[i] *= token_scale;
      rows_dot(n, W, gtok, n, D, U.xs, n, acc_t, Dp);
      row_sums(n, W, gtok, n, ones, acc_t + D, Dp);
    }
  };
  at::parallel_for(0, units, 1, [&](int64_t begin, int64_t end) {
    for (int64_t u = begin; u < end; ++u) run_unit(u);
  });
  Tensor d_token_w = d.embed ? at::empty({M, W, D}, options) : Tensor();
  Tensor d_token_b = d.embed ? at::empty({M, W}, options) : Tensor();
  Tensor d_pos = at::empty({M, L, W}, options);
  Tensor d_in_w = at::empty({M, 3 * W, W}, options);
  Tensor d_in_b = at::empty({M, 3 * W}, options);
  const float* ap = acc.data_ptr<float>();
  at::parallel_for(0, M, 1, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m) {
      float* dtw = d.embed ? d_token_w.data_ptr<float>() + m * W * D : nullptr;
      float* dtb = d.embed ? d_token_b.data_ptr<float>() + m * W : nullptr;
      float* dpos = d_pos.data_ptr<float>() + m * L * W;
      float* diw = d_in_w.data_ptr<float>() + m * 3 * W * W;
      float* dib = d_in_b.data_ptr<float>() + m * 3 * W;
      // The units in order (fixed sums); the first unit's sums start the totals.
      for (int64_t c = 0; c < per_member; ++c) {
        const float* a_kv = ap + (m * per_member + c) * per_acc;
        const float* a_q = a_kv + 2 * W * Wp;
        const float* a_pos = a_q + W * Wp;
        const float* a_t = a_pos + L * W;
        auto add = [c](float& total, float value) { total = (c > 0 ? total : 0.0f) + value; };
        for (int64_t i = 0; i < L * W; ++i) add(dpos[i], a_pos[i]);
        for (int64_t r = 0; r < W; ++r) {
          for (int64_t k = 0; k < W; ++k) add(diw[r * W + k], a_q[r * Wp + k]);
          add(dib[r], a_q[r * Wp + W]);
        }
        for (int64_t r = 0; r < 2 * W; ++r) {
          for (int64_t k = 0; k < W; ++k) add(diw[(W + r) * W + k], a_kv[r * Wp + k]);
          add(dib[W + r], a_kv[r * Wp + W]);
        }
        if (d.embed) {
          for (int64_t r = 0; r < W; ++r) {
            for (int64_t k = 0; k < D; ++k) add(dtw[r * D + k], a_t[r * Dp + k]);
            add(dtb[r], a_t[r * Dp + D]);
          }
        }
      }
    }
  });
  return {d_token_w, d_token_b, d_pos, d_in_w, d_in_b};
}

// The front as one autograd node of plain (eager) autograd, in C++ (as gru.cpp's GruLayer):
// a population's loss reaches it through tacrl.models.layers.over_members, a single run with
// M = 1. The history window is data: no gradient for it.
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

struct NewestAttention : public torch::autograd::Function<NewestAttention> {
  static variable_list forward(AutogradContext* ctx, const Tensor& history, const Tensor& token_w,
                               const Tensor& token_b, const Tensor& pos, const Tensor& in_w,
                               const Tensor& in_b, const Tensor& seeds, double p, double scale,
                               int64_t heads) {
    std::vector<Tensor> out =
        newest_attention_forward(history, token_w, token_b, pos, in_w, in_b, seeds, p, scale,
                                 heads);
    ctx->set_materialize_grads(false);
    ctx->save_for_backward({history, token_w, token_b, pos, in_w, in_b, seeds});
    ctx->saved_data["p"] = p;
    ctx->saved_data["scale"] = scale;
    ctx->saved_data["heads"] = heads;
    return {out[0], out[1]};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const Tensor& grad_token = grads[0];
    const Tensor& grad_mixed = grads[1];
    variable_list none(10);
    if (!grad_token.defined() && !grad_mixed.defined()) return none;
    const variable_list saved = ctx->get_saved_variables();
    std::vector<Tensor> g = newest_attention_backward(
        grad_token, grad_mixed, saved[0], saved[1], saved[2], saved[3], saved[4], saved[5],
        saved[6],
        ctx->saved_data["p"].toDouble(), ctx->saved_data["scale"].toDouble(),
        ctx->saved_data["heads"].toInt());
    none[1] = g[0];
    none[2] = g[1];
    none[3] = g[2];
    none[4] = g[3];
    none[5] = g[4];
    return none;
  }
};

}  // namespace

variable_list newest_attention_autograd(const Tensor& history, const Tensor& token_w,
                                        const Tensor& token_b, const Tensor& pos,
                                        const Tensor& in_w, const Tensor& in_b,
                                        const Tensor& seeds, double p, double scale,
                                        int64_t heads) {
  return NewestAttention::apply(history, token_w, token_b, pos, in_w, in_b, seeds, p, scale,
                                heads);
}
