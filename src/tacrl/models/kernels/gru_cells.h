// Row kernels of the fused GRU (see gru_cells.cpp). Plain C++: no torch types.
#pragma once
#include <stdint.h>

struct GruRowIn {
  const float *gx_r, *gx_z, *gx_n;  // input projections x W_ih^T (no bias)
  const float *q_r, *q_z, *q_n;     // hidden projections h_prev W_hh^T (no bias); zeros at t = 0
  const float* h_prev;              // zeros at t = 0
  float bias_r, bias_z;             // b_ih + b_hh of the r and z gates
  float bias_in, bias_hn;           // b_ih and b_hh of the candidate
};

struct GruRowOut {
  float *r, *z, *n, *hn;  // saved for the backward pass (hn = W_hn h_prev + b_hn)
  float* h;               // the new hidden state, in the layer's states
  float* h_next;          // and again, in the contiguous input of the next step's matmul
};

struct GruRowGradIn {
  const float *r, *z, *n, *hn, *h_prev;
  const float* grad_state;  // dL/dh_t from the layer's output
  const float* grad_carry;  // dL/dh_t through h_{t+1} (zeros at the last step)
};

struct GruRowGradOut {
  float *dgx_r, *dgx_z, *dgx_n;  // dL/d(input-side pre-activations)
  float* dq_n;  // dL/d(W_hn h_{t-1} + b_hn); the r and z gates' hidden side is dgx_r, dgx_z
  float* direct;  // dL/dh_{t-1} through h_t = n + z (h_{t-1} - n)
};

// out[i, :] = (init ? init[i, :] : 0) + sum_k w[i * w_i + k * w_k] * in[k, :] for i < rows, over
// rows of B contiguous entries (in: row stride in_stride; out, init: contiguous rows). The hidden
// projection of one time step, a [rows x inner] by [inner x B] product. Each entry is its own
// chain of multiply-adds over k in order, the same bits wherever it sits in its row (with AVX
// and AVX-512 a row's last B % lanes entries run in one masked register).
void rows_matmul(int64_t B, int64_t rows, int64_t inner, const float* w, int64_t w_i, int64_t w_k,
                 const float* in, int64_t in_stride, const float* init, float* out);
// The batch entries rows_matmul's widest register block covers (16 with AVX2, 64 with AVX-512),
// and those of one vector register (8, 16).
int64_t rows_matmul_block();
int64_t rows_matmul_lanes();

// out[r * out_stride + c] += sum_{i < n} a[r * a_stride + i] * b[c * b_stride + i] for r < ra and
// c < rb: the products of rows of contiguous entries (a weight gradient from feature-major rows,
// with no transposed copy). Each sum runs in vector lanes, then across them, in the same order
// for every pair; with AVX and AVX-512 the last n % lanes products go to the lanes they would
// take in a longer row, so zeros appended to both rows leave the sum as it was.
void rows_dot(int64_t n, int64_t ra, const float* a, int64_t a_stride, int64_t rb, const float* b,
              int64_t b_stride, float* out, int64_t out_stride);

// out[i] = e^in[i] for i < n (in == out allowed): the kernel's exp (gru_cells.cpp), saturated
// beyond float's range, NaN-propagating; the same bits for an entry whatever its place in a row.
void exp_row(int64_t n, const float* in, float* out);

// The tanh-Gaussian policy's sample (kernels/sample.cpp) over n contiguous entries: l =
// clamp(log_std, lo, hi), u = mean + e^l noise; action = tanh u, log_prob (per entry, summed
// over a sample's action by the caller) = -noise^2 / 2 - l - ln(2 pi) / 2 - ln(1 - tanh(u)^2).
void squash_forward(int64_t n, const float* mean, const float* log_std, const float* noise,
                    float lo, float hi, float* action, float* log_prob);
// Its backward pass: the gradients of mean and log_std from those of action and log_prob (each
// entry's log_prob gradient is its sample's).
void squash_backward(int64_t n, const float* log_std, const float* noise, const float* action,
                     const float* g_action, const float* g_log_prob, float lo, float hi,
                     float* g_mean, float* g_log_std);

void gru_row_forward(int64_t B, const GruRowIn& in, const GruRowOut& out);
void gru_row_backward(int64_t B, const GruRowGradIn& in, const GruRowGradOut& out);
