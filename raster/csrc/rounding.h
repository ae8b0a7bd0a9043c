// A rounding barrier for the SIMD kernels (project.cpp, sh.cpp): GCC fuses a * b + c into one
// multiply-add wherever the expression allows (-ffp-contract=fast), so a kernel that must give the
// roundings of another build of the same sums marks the products that stay rounded.
#pragma once

#include <cstddef>

namespace econsg {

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
