// Eigen's float matrix product on this machine, to show what -march=native buys (LOCA_NATIVE).
// Built twice: bench_matmul (with the project's flags) and bench_matmul_portable (without
// -march=native). Output: "<figure>: <number> <unit>".
#include <Eigen/Core>

#include <chrono>
#include <cstdio>

#include "common.hpp"

int main() {
  bench::print_machine();
  const int n = 1024;
  Eigen::MatrixXf a = Eigen::MatrixXf::Random(n, n), b = Eigen::MatrixXf::Random(n, n), c(n, n);
  c.noalias() = a * b;  // warm up
  double best = 1e300;
  for (int rep = 0; rep < 5; ++rep) {
    const auto t0 = std::chrono::steady_clock::now();
    c.noalias() = a * b;
    best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
#ifdef LOCA_BENCH_PORTABLE
  const char* build = "portable";
#else
  const char* build = "project flags";
#endif
  std::printf("float %dx%d matrix product, one thread, %s (%s): %.1f GFLOP/s\n", n, n, build,
              Eigen::SimdInstructionSetsInUse(), 2.0 * n * n * n / best / 1e9);
  return c(0, 0) == 12345.f ? 1 : 0;  // keep the product alive
}
