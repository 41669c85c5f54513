// Dropout masks from a counter-based hash (dropout.cpp), bound in gru.cpp's module.
#pragma once
#include <torch/extension.h>

#include <cmath>
#include <cstdint>

at::Tensor dropout_masks(const at::Tensor& seeds, int64_t numel, double p);

// The hash itself, for kernels that make their masks element by element (attention.cpp):
// element i of the mask of seed s is kept iff dropout_bits(dropout_mix(s), i) >= the threshold.
constexpr uint64_t kDropoutGolden = 0x9E3779B97F4A7C15ull;

inline uint64_t dropout_mix(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// The 64 bits of word j = i / 2, whose low half decides element 2j and high half element 2j + 1.
inline uint64_t dropout_word(uint64_t key, int64_t j) {
  return dropout_mix(key + static_cast<uint64_t>(j + 1) * kDropoutGolden);
}

// P(drop) = threshold / 2^32 (64 bits: p within 1.2e-10 of 1 rounds to 2^32, drop all, as the
// torch ops); the scale is float32's 1 / (1 - p), as F.dropout's.
inline uint64_t dropout_threshold(double p) {
  return static_cast<uint64_t>(std::llround(p * 4294967296.0));
}
inline float dropout_scale(double p) { return 1.0f / static_cast<float>(1.0 - p); }
