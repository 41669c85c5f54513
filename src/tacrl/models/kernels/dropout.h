// Dropout masks from a counter-based hash (dropout.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

#include <cmath>
#include <cstdint>

at::Tensor dropout_masks(const at::Tensor& seeds, int64_t numel, double p);

// The key of a seed's mask (SplitMix64's finaliser of the seed; dropout.cpp).
inline uint64_t dropout_mix(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// out[i] = element first + i of the mask of key = dropout_mix(seed), for i < count: 0 when
// dropped, else scale.
void dropout_fill(float* out, int64_t first, int64_t count, uint64_t key, uint64_t threshold,
                  float scale);

// P(drop) = threshold / 2^32 (64 bits: p within 1.2e-10 of 1 rounds to 2^32, drop all, as the
// torch ops); the scale is float32's 1 / (1 - p), as F.dropout's.
inline uint64_t dropout_threshold(double p) {
  return static_cast<uint64_t>(std::llround(p * 4294967296.0));
}
inline float dropout_scale(double p) { return 1.0f / static_cast<float>(1.0 - p); }
