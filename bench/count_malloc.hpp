// Counts every heap allocation of the process (glibc only, and not under AddressSanitizer;
// Eigen's aligned_malloc and operator new both end in malloc). Include in exactly one translation
// unit of a benchmark; where it works it defines LOCA_BENCH_COUNTS_MALLOC and bench::malloc_calls.
#pragma once

#include <cstddef>
#include <cstdlib>  // declares malloc first, so the definition below matches it

// Not under AddressSanitizer: its own malloc must see every allocation that its free sees.
#if defined(__SANITIZE_ADDRESS__)
#define LOCA_BENCH_UNDER_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define LOCA_BENCH_UNDER_ASAN 1
#endif
#endif

#if defined(__GLIBC__) && !defined(LOCA_BENCH_UNDER_ASAN)
extern "C" void* __libc_malloc(std::size_t);
namespace bench {
inline unsigned long long malloc_calls = 0;
}
extern "C" void* malloc(std::size_t n) noexcept {
  ++bench::malloc_calls;
  return __libc_malloc(n);
}
#define LOCA_BENCH_COUNTS_MALLOC 1
#endif
