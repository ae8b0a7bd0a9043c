// What the SIMD kernels (project.cpp, sh.cpp) share: one register of lanes as a GCC vector type,
// and a rounding barrier. GCC fuses a * b + c into one multiply-add wherever the expression allows
// (-ffp-contract=fast), so a kernel that must give the roundings of another build of the same sums
// marks the products that stay rounded.
#pragma once

#include <cstddef>
#include <cstdint>

namespace econsg {

#if defined(__AVX512F__)
constexpr int LANE_BYTES = 64;
#else
constexpr int LANE_BYTES = 32;  // AVX2 registers (on narrower targets GCC splits the vectors)
#endif
template <typename T>
struct Lanes;
template <>
struct Lanes<float> {
  static constexpr int N = LANE_BYTES / 4;
  typedef float V __attribute__((vector_size(LANE_BYTES)));
  typedef int32_t M __attribute__((vector_size(LANE_BYTES)));  // a comparison's lane mask
};
template <>
struct Lanes<double> {
  static constexpr int N = LANE_BYTES / 8;
  typedef double V __attribute__((vector_size(LANE_BYTES)));
  typedef int64_t M __attribute__((vector_size(LANE_BYTES)));
};

// The value as rounded, opaque to the compiler: no multiply-add is fused across it.
template <typename S>
inline S rounded(S v) {
#if defined(__x86_64__)
#if defined(__AVX512F__)
  constexpr size_t reg = 64;
#elif defined(__AVX__)
  constexpr size_t reg = 32;
#else
  constexpr size_t reg = 16;
#endif
  if constexpr (sizeof(S) <= reg) asm("" : "+v"(v));
  else asm("" : "+m"(v));  // a vector wider than a register: through memory
#else
  asm("" : "+m"(v));
#endif
  return v;
}

}  // namespace econsg
