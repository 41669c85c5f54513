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

constexpr uint64_t kGolden = 0x9E3779B97F4A7C15ull;

// The 64 bits of word j, whose low half decides element 2j and high half element 2j + 1.
inline uint64_t dropout_word(uint64_t key, int64_t j) {
  return dropout_mix(key + static_cast<uint64_t>(j + 1) * kGolden);
}

}  // namespace

void dropout_fill(float* out, int64_t first, int64_t count, uint64_t key, uint64_t threshold,
                  float scale) {
  auto low = [&](uint64_t z) { return uint64_t{static_cast<uint32_t>(z)} >= threshold ? scale : 0.0f; };
  auto high = [&](uint64_t z) { return (z >> 32) >= threshold ? scale : 0.0f; };
  int64_t i = 0;
  if (count > 0 && (first & 1)) {  // an odd start: the high half of the word before
    out[0] = high(dropout_word(key, first >> 1));
    i = 1;
  }
  for (; i + 1 < count; i += 2) {
    const uint64_t z = dropout_word(key, (first + i) >> 1);
    out[i] = low(z);
    out[i + 1] = high(z);
  }
  if (i < count) out[i] = low(dropout_word(key, (first + i) >> 1));
}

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
    dropout_fill(data + m * numel, 0, numel, dropout_mix(static_cast<uint64_t>(seed[m])),
                 threshold, scale);
  }
  return out;
}
