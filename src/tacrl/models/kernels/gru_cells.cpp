// The elementwise part of one GRU time step, one row of B batch entries at a time, and the
// register-blocked matmul of the hidden projection.
//
// No torch headers and no -ffast-math: the exponential is written out below (Cephes' expf
// polynomial) so that gcc vectorises the row loops with IEEE semantics: NaN propagates (the
// divergence guard relies on it) and arguments beyond float's range saturate instead of
// overflowing. Arrays are feature-major rows: the B entries of one feature are contiguous,
// which keeps the inner loop long and free of remainders.
#include <immintrin.h>
#include <stdint.h>
#include <string.h>

#include "gru_cells.h"

// e^r for r = x - n ln 2 (|r| <= ln 2 / 2, n = fn): Cephes' expf polynomial, for a float or a
// register of floats (the same operations in the same order either way).
template <typename F>
static inline F exp_of_remainder(F x, F fn) {
  const F r = (x - fn * 0.693359375f) + fn * 2.12194440e-4f;  // x - n ln 2, in two parts
  F p = F{} + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  return p * r * r + r + 1.0f;
}

// e^x to about 2 ulp for x in [-87, 88], saturated outside (0 < e^-87, e^88 < FLT_MAX), NaN
// for NaN. Branch-free, so it vectorises.
static inline float exp_saturated(float x) {
  x = x < -87.0f ? -87.0f : x;  // a NaN fails both comparisons and passes through
  x = x > 88.0f ? 88.0f : x;
  const float fx = x * 1.44269504088896341f + 0.5f;  // round(x / ln 2) as floor(fx)
  int32_t n = static_cast<int32_t>(fx);
  n -= fx < static_cast<float>(n) ? 1 : 0;
  const float p = exp_of_remainder(x, static_cast<float>(n));
  const int32_t bits = (n + 127) << 23;  // 2^n, n in [-126, 127]: a normal float
  float scale;
  memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

static inline float sigmoid(float a) { return 1.0f / (1.0f + exp_saturated(-a)); }

// tanh from one exp: 1 - 2 / (1 + e^{2a}); exactly +-1 once e^{2a} saturates.
static inline float tanh_from_exp(float a) { return 1.0f - 2.0f / (1.0f + exp_saturated(2.0f * a)); }

// One register of floats, as a gcc vector type: 16 lanes with AVX-512, 8 with AVX2, 4 otherwise
// (SSE, or whatever the target has). Blocks of R = 6 output rows (then 4, then 1 for the rest)
// by V registers of batch entries keep R * V accumulators in registers: 24 of AVX-512's 32, 12
// of AVX2's / SSE's 16 (6 rows: 1.03-1.06x faster than 4 on an AVX2 EPYC, same bits: each
// output keeps its own sum in the same order).
#if defined(__AVX512F__)
constexpr int kLanes = 16, kVectors = 4;
#elif defined(__AVX__)
constexpr int kLanes = 8, kVectors = 2;
#else
constexpr int kLanes = 4, kVectors = 2;
#endif
typedef float vfloat __attribute__((vector_size(4 * kLanes)));
typedef float vfloat_u __attribute__((vector_size(4 * kLanes), aligned(4)));  // unaligned

static inline vfloat load(const float* p) { return *reinterpret_cast<const vfloat_u*>(p); }
static inline void store(float* p, vfloat v) { *reinterpret_cast<vfloat_u*>(p) = v; }

typedef int32_t vint __attribute__((vector_size(4 * kLanes)));

// The first n < kLanes entries of a register's width, loaded (the others zero) and stored (the
// others untouched) through a lane mask: a row's remainder in one register, with no read or
// write past its end. Its lanes compute as the full registers' do, so an entry gets the same
// bits wherever it sits in a row (the scalar loop, compiled otherwise, could round differently).
#if defined(__AVX512F__)
typedef __mmask16 lane_mask;
static inline lane_mask first_lanes(int64_t n) {
  return static_cast<__mmask16>((1u << n) - 1u);
}
static inline vfloat load_first(const float* p, lane_mask m) {
  return (vfloat)_mm512_maskz_loadu_ps(m, p);
}
static inline void store_first(float* p, vfloat v, lane_mask m) {
  _mm512_mask_storeu_ps(p, m, (__m512)v);
}
#define TACRL_MASKED_LANES 1
#elif defined(__AVX__)
typedef __m256i lane_mask;
static inline lane_mask first_lanes(int64_t n) {
  static const int32_t kOnes[2 * kLanes] = {-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0};
  return _mm256_loadu_si256(reinterpret_cast<const __m256i*>(kOnes + kLanes - n));
}
static inline vfloat load_first(const float* p, lane_mask m) {
  return (vfloat)_mm256_maskload_ps(p, m);
}
static inline void store_first(float* p, vfloat v, lane_mask m) {
  _mm256_maskstore_ps(p, m, (__m256)v);
}
#define TACRL_MASKED_LANES 1
#endif

// exp_saturated on a register of lanes: the same operations in the same order (so the same
// bits, tested), written for the vector unit. gcc's if-conversion of the scalar version's
// clamps and floor made the sigmoid loop 45 instructions a register; this one takes 35, and
// a forward pass ran 4-8% faster on one thread.
static inline vfloat vexp_saturated(vfloat x) {
  x = x < -87.0f ? vfloat{} - 87.0f : x;  // a NaN fails both comparisons and passes through
  x = x > 88.0f ? vfloat{} + 88.0f : x;
  const vfloat fx = x * 1.44269504088896341f + 0.5f;
  vint n = __builtin_convertvector(fx, vint);
  n += (fx < __builtin_convertvector(n, vfloat));  // a true comparison is -1: n = floor(fx)
  const vfloat p = exp_of_remainder(x, __builtin_convertvector(n, vfloat));
  const vint bits = (n + 127) << 23;
  vfloat scale;
  memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

static inline vfloat vsigmoid(vfloat a) { return 1.0f / (1.0f + vexp_saturated(-a)); }

static inline vfloat vtanh_from_exp(vfloat a) {
  return 1.0f - 2.0f / (1.0f + vexp_saturated(2.0f * a));
}

// R output rows x V registers of batch entries, accumulated in registers over the inner sum.
template <int R, int V>
static inline void matmul_block(int64_t B, int64_t inner, const float* w, int64_t w_i,
                                int64_t w_k, const float* in, int64_t in_stride,
                                const float* init, float* out, int64_t i, int64_t b0) {
  vfloat acc[R][V];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < V; ++v)
      acc[r][v] = init ? load(init + (i + r) * B + b0 + kLanes * v) : vfloat{};
  for (int64_t k = 0; k < inner; ++k) {
    vfloat x[V];
    for (int v = 0; v < V; ++v) x[v] = load(in + k * in_stride + b0 + kLanes * v);
    for (int r = 0; r < R; ++r) {
      const float wk = w[(i + r) * w_i + k * w_k];
      for (int v = 0; v < V; ++v) acc[r][v] += wk * x[v];
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < V; ++v) store(out + (i + r) * B + b0 + kLanes * v, acc[r][v]);
}

template <int R>
static inline void matmul_rows(int64_t B, int64_t inner, const float* w, int64_t w_i,
                               int64_t w_k, const float* in, int64_t in_stride,
                               const float* init, float* out, int64_t i) {
  int64_t b0 = 0;
  for (; b0 + kLanes * kVectors <= B; b0 += kLanes * kVectors)
    matmul_block<R, kVectors>(B, inner, w, w_i, w_k, in, in_stride, init, out, i, b0);
  // A remainder of several registers in one block, not one register at a time: the GRU's
  // weight gradients are products 32 columns wide (its features padded), and a block of one
  // register does 6 multiply-adds per 7 loads, one of two registers 12 per 8 (the backward
  // pass at a population's sizes 7-13% faster). Each entry's sum is the same whichever
  // block holds it (tested).
  if constexpr (kVectors > 3) {
    if (b0 + kLanes * 3 <= B) {
      matmul_block<R, 3>(B, inner, w, w_i, w_k, in, in_stride, init, out, i, b0);
      b0 += kLanes * 3;
    }
  }
  if constexpr (kVectors > 2) {
    if (b0 + kLanes * 2 <= B) {
      matmul_block<R, 2>(B, inner, w, w_i, w_k, in, in_stride, init, out, i, b0);
      b0 += kLanes * 2;
    }
  }
  for (; b0 + kLanes <= B; b0 += kLanes)
    matmul_block<R, 1>(B, inner, w, w_i, w_k, in, in_stride, init, out, i, b0);
  // The last B % kLanes entries (all of them when acting, B = 1): the R rows' sums side by side,
  // as R independent chains of multiply-adds (one row after another, each waited on the last
  // one's latency: an acting step's hidden projection took 4x as long); each sum keeps its order.
#ifdef TACRL_MASKED_LANES
  // In one masked register a row: a trunk's input gradient of 46 features (obs, action and a
  // 30-wide context) spent most of its time on its last 14 entries one at a time.
  if (b0 < B) {
    const lane_mask m = first_lanes(B - b0);
    vfloat acc[R];
    for (int r = 0; r < R; ++r) acc[r] = init ? load_first(init + (i + r) * B + b0, m) : vfloat{};
    for (int64_t k = 0; k < inner; ++k) {
      const vfloat x = load_first(in + k * in_stride + b0, m);
      for (int r = 0; r < R; ++r) acc[r] += w[(i + r) * w_i + k * w_k] * x;
    }
    for (int r = 0; r < R; ++r) store_first(out + (i + r) * B + b0, acc[r], m);
  }
#else
  for (int64_t b = b0; b < B; ++b) {
    float acc[R];
    for (int r = 0; r < R; ++r) acc[r] = init ? init[(i + r) * B + b] : 0.0f;
    for (int64_t k = 0; k < inner; ++k) {
      const float x = in[k * in_stride + b];
      for (int r = 0; r < R; ++r) acc[r] += w[(i + r) * w_i + k * w_k] * x;
    }
    for (int r = 0; r < R; ++r) out[(i + r) * B + b] = acc[r];
  }
#endif
}

void rows_matmul(int64_t B, int64_t rows, int64_t inner, const float* w, int64_t w_i, int64_t w_k,
                 const float* in, int64_t in_stride, const float* init, float* out) {
  int64_t i = 0;
  for (; i + 6 <= rows; i += 6) matmul_rows<6>(B, inner, w, w_i, w_k, in, in_stride, init, out, i);
  for (; i + 4 <= rows; i += 4) matmul_rows<4>(B, inner, w, w_i, w_k, in, in_stride, init, out, i);
  for (; i < rows; ++i) matmul_rows<1>(B, inner, w, w_i, w_k, in, in_stride, init, out, i);
}

// RA rows of a by RB rows of b: RA * RB sums in registers, each of kLanes partial sums.
template <int RA, int RB>
static inline void dot_block(int64_t n, const float* a, int64_t a_stride, const float* b,
                             int64_t b_stride, float* out, int64_t out_stride, int64_t r0,
                             int64_t c0) {
  vfloat acc[RA][RB];
  for (int i = 0; i < RA; ++i)
    for (int j = 0; j < RB; ++j) acc[i][j] = vfloat{};
  int64_t k = 0;
  for (; k + kLanes <= n; k += kLanes) {
    vfloat x[RA];
    for (int i = 0; i < RA; ++i) x[i] = load(a + (r0 + i) * a_stride + k);
    for (int j = 0; j < RB; ++j) {
      const vfloat y = load(b + (c0 + j) * b_stride + k);
      for (int i = 0; i < RA; ++i) acc[i][j] += x[i] * y;
    }
  }
#ifdef TACRL_MASKED_LANES
  // The last n % kLanes entries in one masked register (zeros in the other lanes): entry t
  // lands in lane t % kLanes as in a longer row, so a row's sum is the one it gets with zeros
  // appended (a narrower member's in a population's padded layer).
  if (k < n) {
    const lane_mask m = first_lanes(n - k);
    vfloat x[RA];
    for (int i = 0; i < RA; ++i) x[i] = load_first(a + (r0 + i) * a_stride + k, m);
    for (int j = 0; j < RB; ++j) {
      const vfloat y = load_first(b + (c0 + j) * b_stride + k, m);
      for (int i = 0; i < RA; ++i) acc[i][j] += x[i] * y;
    }
    k = n;
  }
#endif
  for (int i = 0; i < RA; ++i)
    for (int j = 0; j < RB; ++j) {
      float total = 0.0f;
      for (int lane = 0; lane < kLanes; ++lane) total += acc[i][j][lane];
      for (int64_t t = k; t < n; ++t) total += a[(r0 + i) * a_stride + t] * b[(c0 + j) * b_stride + t];
      out[(r0 + i) * out_stride + c0 + j] += total;
    }
}

template <int RA>
static inline void dot_rows(int64_t n, const float* a, int64_t a_stride, int64_t rb,
                            const float* b, int64_t b_stride, float* out, int64_t out_stride,
                            int64_t r0) {
  int64_t c0 = 0;
  for (; c0 + 4 <= rb; c0 += 4)
    dot_block<RA, 4>(n, a, a_stride, b, b_stride, out, out_stride, r0, c0);
  for (; c0 < rb; ++c0) dot_block<RA, 1>(n, a, a_stride, b, b_stride, out, out_stride, r0, c0);
}

void rows_dot(int64_t n, int64_t ra, const float* a, int64_t a_stride, int64_t rb, const float* b,
              int64_t b_stride, float* out, int64_t out_stride) {
  int64_t r0 = 0;
  for (; r0 + 4 <= ra; r0 += 4) dot_rows<4>(n, a, a_stride, rb, b, b_stride, out, out_stride, r0);
  for (; r0 < ra; ++r0) dot_rows<1>(n, a, a_stride, rb, b, b_stride, out, out_stride, r0);
}

void exp_row(int64_t n, const float* in, float* out) {
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes) store(out + i, vexp_saturated(load(in + i)));
  for (; i < n; ++i) out[i] = exp_saturated(in[i]);
}

// ln x for a positive normal float x (and garbage, never a trap, otherwise: the callers' NaN
// comes through another term): Cephes' logf, x = m 2^e with m in [sqrt(1/2), sqrt(2)), a
// polynomial in m - 1; about 1 ulp.
static inline vfloat vlog_normal(vfloat x) {
  vint bits;
  memcpy(&bits, &x, sizeof bits);
  vint e = ((bits >> 23) & 0xff) - 126;  // x = m 2^e, m in [1/2, 1)
  bits = (bits & 0x807fffff) | 0x3f000000;
  vfloat m;
  memcpy(&m, &bits, sizeof m);
  const vint small = m < 0.707106781186547524f;  // -1 where true
  e += small;
  m = small ? m + m - 1.0f : m - 1.0f;
  const vfloat z = m * m;
  vfloat y = vfloat{} + 7.0376836292e-2f;
  y = y * m - 1.1514610310e-1f;
  y = y * m + 1.1676998740e-1f;
  y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f;
  y = y * m - 1.6668057665e-1f;
  y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f;
  y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  const vfloat fe = __builtin_convertvector(e, vfloat);
  y += fe * -2.12194440e-4f;
  y += z * -0.5f;
  return (m + y) + fe * 0.693359375f;
}

// ln(1 + y) for y in [0, 1]: Kahan's ln(w) y / (w - 1) with w = 1 + y rounded (the rounding of w
// cancels), y itself where w rounds to 1.
static inline vfloat vlog1p_unit(vfloat y) {
  const vfloat w = 1.0f + y;
  const vfloat d = w - 1.0f;
  return d == 0.0f ? y : vlog_normal(w) * (y / d);
}

static inline vfloat vclamp(vfloat x, float lo, float hi) {
  x = x < lo ? vfloat{} + lo : x;  // a NaN fails both comparisons and passes through
  return x > hi ? vfloat{} + hi : x;
}

constexpr float kLn2 = 0.693147180559945309f;
constexpr float kHalfLog2Pi = 0.918938533204672742f;

// One register of squash_forward's entries.
static inline void squash_block(vfloat mean, vfloat log_std, vfloat noise, float lo, float hi,
                                vfloat& action, vfloat& log_prob) {
  const vfloat l = vclamp(log_std, lo, hi);
  const vfloat u = mean + vexp_saturated(l) * noise;
  const vfloat a = u < 0.0f ? -u : u;
  const vfloat y = vexp_saturated(-2.0f * a);  // e^{-2|u|}, in (0, 1]
  const vfloat t = (1.0f - y) / (1.0f + y);    // tanh |u|
  action = u < 0.0f ? -t : t;
  const vfloat minus_2u = -2.0f * u;
  // softplus(-2u) = max(-2u, 0) + ln(1 + e^{-2|u|})
  const vfloat softplus = (minus_2u > 0.0f ? minus_2u : vfloat{}) + vlog1p_unit(y);
  const vfloat squash = 2.0f * ((kLn2 - u) - softplus);  // ln(1 - tanh(u)^2)
  log_prob = ((-0.5f * noise * noise - l) - kHalfLog2Pi) - squash;
}

void squash_forward(int64_t n, const float* mean, const float* log_std, const float* noise,
                    float lo, float hi, float* action, float* log_prob) {
  int64_t i = 0;
  vfloat act, lp;
  for (; i + kLanes <= n; i += kLanes) {
    squash_block(load(mean + i), load(log_std + i), load(noise + i), lo, hi, act, lp);
    store(action + i, act);
    store(log_prob + i, lp);
  }
  if (i < n) {  // the last n % kLanes entries: a padded register, the same operations
    float m[kLanes] = {}, ls[kLanes] = {}, nz[kLanes] = {};
    for (int64_t k = i; k < n; ++k) m[k - i] = mean[k], ls[k - i] = log_std[k], nz[k - i] = noise[k];
    squash_block(load(m), load(ls), load(nz), lo, hi, act, lp);
    for (int64_t k = i; k < n; ++k) action[k] = act[k - i], log_prob[k] = lp[k - i];
  }
}

// One register of squash_backward's entries.
static inline void squash_grad_block(vfloat log_std, vfloat noise, vfloat action, vfloat g_action,
                                     vfloat g_log_prob, float lo, float hi, vfloat& g_mean,
                                     vfloat& g_log_std) {
  // d tanh(u) / du = 1 - tanh(u)^2; d ln-prob / du = -d squash / du = 2 tanh(u)
  const vfloat g_u = g_action * (1.0f - action * action) + 2.0f * g_log_prob * action;
  g_mean = g_u;
  const vfloat g = g_u * vexp_saturated(vclamp(log_std, lo, hi)) * noise - g_log_prob;
  g_log_std = (log_std >= lo) & (log_std <= hi) ? g : vfloat{};  // clamp's: where inside
}

void squash_backward(int64_t n, const float* log_std, const float* noise, const float* action,
                     const float* g_action, const float* g_log_prob, float lo, float hi,
                     float* g_mean, float* g_log_std) {
  int64_t i = 0;
  vfloat gm, gl;
  for (; i + kLanes <= n; i += kLanes) {
    squash_grad_block(load(log_std + i), load(noise + i), load(action + i), load(g_action + i),
                      load(g_log_prob + i), lo, hi, gm, gl);
    store(g_mean + i, gm);
    store(g_log_std + i, gl);
  }
  if (i < n) {
    float ls[kLanes] = {}, nz[kLanes] = {}, a[kLanes] = {}, ga[kLanes] = {}, gp[kLanes] = {};
    for (int64_t k = i; k < n; ++k) {
      ls[k - i] = log_std[k], nz[k - i] = noise[k], a[k - i] = action[k];
      ga[k - i] = g_action[k], gp[k - i] = g_log_prob[k];
    }
    squash_grad_block(load(ls), load(nz), load(a), load(ga), load(gp), lo, hi, gm, gl);
    for (int64_t k = i; k < n; ++k) g_mean[k] = gm[k - i], g_log_std[k] = gl[k - i];
  }
}

int64_t rows_matmul_block() { return kLanes * kVectors; }
int64_t rows_matmul_lanes() { return kLanes; }

void gru_row_forward(int64_t B, const GruRowIn& in, const GruRowOut& out) {
  const float* __restrict gr = in.gx_r;
  const float* __restrict gz = in.gx_z;
  const float* __restrict gn = in.gx_n;
  const float* __restrict qr = in.q_r;
  const float* __restrict qz = in.q_z;
  const float* __restrict qn = in.q_n;
  const float* __restrict hp = in.h_prev;
  float* __restrict sr = out.r;
  float* __restrict sz = out.z;
  float* __restrict sn = out.n;
  float* __restrict shn = out.hn;
  float* __restrict h = out.h;
  float* __restrict h_next = out.h_next;
  const float br = in.bias_r, bz = in.bias_z, bin = in.bias_in, bhn = in.bias_hn;
  // The rows never overlap (distinct rows of distinct tensors); gcc does not take __restrict
  // from local copies, so say it here, or it gives up on the alias checks.
  // Three loops rather than one: each exponential is a chain of about 20 dependent vector ops,
  // and with one gate per loop the core overlaps more iterations' chains (a forward pass
  // 1.06-1.14x faster on one thread of the AVX2 EPYC; the same operations, so the same bits).
  // Whole registers through the vector functions above, the last B % kLanes entries through
  // the scalar ones (the same operations again).
  int64_t b0 = 0;
  for (; b0 + kLanes <= B; b0 += kLanes) {
    store(sr + b0, vsigmoid(load(gr + b0) + br + load(qr + b0)));
  }
  for (int64_t b = b0; b < B; ++b) sr[b] = sigmoid(gr[b] + br + qr[b]);
  for (b0 = 0; b0 + kLanes <= B; b0 += kLanes) {
    store(sz + b0, vsigmoid(load(gz + b0) + bz + load(qz + b0)));
  }
  for (int64_t b = b0; b < B; ++b) sz[b] = sigmoid(gz[b] + bz + qz[b]);
  for (b0 = 0; b0 + kLanes <= B; b0 += kLanes) {
    const vfloat r = load(sr + b0), z = load(sz + b0);
    const vfloat hn = load(qn + b0) + bhn;
    const vfloat n = vtanh_from_exp(load(gn + b0) + bin + r * hn);
    store(sn + b0, n);
    store(shn + b0, hn);
    const vfloat h_new = n + z * (load(hp + b0) - n);
    store(h + b0, h_new);
    store(h_next + b0, h_new);
  }
#pragma GCC ivdep
  for (int64_t b = b0; b < B; ++b) {
    const float r = sr[b], z = sz[b];
    const float hn = qn[b] + bhn;
    const float n = tanh_from_exp(gn[b] + bin + r * hn);
    sn[b] = n;
    shn[b] = hn;
    const float h_new = n + z * (hp[b] - n);
    h[b] = h_new;
    h_next[b] = h_new;
  }
}

void gru_row_backward(int64_t B, const GruRowGradIn& in, const GruRowGradOut& out) {
  const float* __restrict sr = in.r;
  const float* __restrict sz = in.z;
  const float* __restrict sn = in.n;
  const float* __restrict shn = in.hn;
  const float* __restrict hp = in.h_prev;
  const float* __restrict gs = in.grad_state;
  const float* __restrict dh = in.grad_carry;
  float* __restrict dgr = out.dgx_r;
  float* __restrict dgz = out.dgx_z;
  float* __restrict dgn = out.dgx_n;
  float* __restrict dqn = out.dq_n;
  float* __restrict direct = out.direct;
  // The rows never overlap (distinct rows of distinct tensors); gcc does not take __restrict
  // from local copies, so say it here, or it gives up on the alias checks.
#pragma GCC ivdep
  for (int64_t b = 0; b < B; ++b) {
    const float r = sr[b], z = sz[b], n = sn[b], hn = shn[b];
    const float g = dh[b] + gs[b];                     // dL/dh_t
    const float dan = g * (1.0f - z) * (1.0f - n * n);  // through n = tanh(a_n)
    const float dar = dan * hn * r * (1.0f - r);        // a_n = gx_n + r * hn
    const float daz = g * (hp[b] - n) * z * (1.0f - z);  // h = n + z (h_prev - n)
    dgr[b] = dar;
    dgz[b] = daz;
    dgn[b] = dan;
    dqn[b] = dan * r;
    direct[b] = g * z;
  }
}
