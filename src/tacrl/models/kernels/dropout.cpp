// Dropout masks: element i of a mask is 0 with probability p, else 1 / (1 - p) (the scale
// F.dropout applies), decided by 32 bits of SplitMix64 (Steele, Lea and Flood, 2014) of a
// counter: word j = mix(key + (j + 1) * golden) gives elements 2j (low half) and 2j + 1 (high
// half), key = mix(seed). A counter-based hash has no state to carry (each word is a function of
// its index), and its loop is a few integer operations an element; torch's
// CPU bernoulli_ draws each element from its Mersenne Twister, about 7 ns an element, most of
// a transformer loss's dropout time. tacrl.models.dropout computes the same numbers with torch
// ops where this module cannot be built.
#include "dropout.h"

#include <cmath>
#include <cstdint>

namespace {

void fill_mask(float* out, int64_t numel, uint64_t seed, uint64_t threshold, float scale) {
  const uint64_t key = dropout_mix(seed);
  const int64_t words = numel / 2;
  for (int64_t j = 0; j < words; ++j) {
    const uint64_t z = dropout_word(key, j);
    out[2 * j] = uint64_t{static_cast<uint32_t>(z)} >= threshold ? scale : 0.0f;
    out[2 * j + 1] = (z >> 32) >= threshold ? scale : 0.0f;
  }
  if (numel % 2) {
    const uint64_t z = dropout_word(key, words);
    out[numel - 1] = uint64_t{static_cast<uint32_t>(z)} >= threshold ? scale : 0.0f;
  }
}

}  // namespace

// seeds: [M] int64 (one mask per seed) -> [M, numel] float32 masks.
at::Tensor dropout_masks(const at::Tensor& seeds, int64_t numel, double p) {
  TORCH_CHECK(seeds.dim() == 1 && seeds.scalar_type() == at::kLong, "seeds must be [M] int64");
  TORCH_CHECK(p >= 0.0 && p < 1.0, "dropout probability must be in [0, 1)");
  const auto contiguous = seeds.contiguous();
  const int64_t members = contiguous.size(0);
  auto out = at::empty({members, numel}, seeds.options().dtype(at::kFloat));
  const uint64_t threshold = dropout_threshold(p);
  const float scale = dropout_scale(p);
  const int64_t* seed = contiguous.data_ptr<int64_t>();
  float* data = out.data_ptr<float>();
  for (int64_t m = 0; m < members; ++m) {
    fill_mask(data + m * numel, numel, static_cast<uint64_t>(seed[m]), threshold, scale);
  }
  return out;
}
