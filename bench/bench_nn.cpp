// loca::nn benchmarks, one thread. Output: one line per figure, "<figure>: <number> <unit>".
//   - forward + backward + Adam updates/s of the 4x64 tanh MLP (2 inputs, 3 outputs) at batch 32,
//     float and double, through the static Mlp and, for comparison, through the tape;
//   - heap allocations per tape update after warm-up (glibc only: malloc is counted);
//   - images/s through a DreamerV2-sized convolution and transposed convolution on the tape.
// The environment steps/s of nonlinear Dyna Q itself are measured by bench_nonlinear.
// Built by CMake as build/bench/bench_nn (optimised, -march=native with LOCA_NATIVE).
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <utility>
#include <vector>

#include "common.hpp"
#include "loca.hpp"

#include "count_malloc.hpp"

namespace {
namespace nn = loca::nn;

/// Best rate over `reps` timings of `iters` calls of f (calls per second).
template <class F>
double rate(F&& f, int iters, int reps = 3) {
  for (int i = 0; i < iters / 10 + 1; ++i) f();  // warm up
  double best = 0.0;
  for (int r = 0; r < reps; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    for (int i = 0; i < iters; ++i) f();
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = std::max(best, iters / s);
  }
  return best;
}

template <class S>
double mlp_updates_per_second() {
  using Net = nn::Mlp4x64Tanh<2, 3, S>;
  loca::Rng rng(1);
  Net net(rng);
  typename Net::Workspace ws;
  nn::Adam<S> adam(net, nn::AdamParams{.lr = 1e-4});
  Eigen::Matrix<S, 2, Eigen::Dynamic> x(2, 32);
  Eigen::Matrix<S, 3, Eigen::Dynamic> t(3, 32), g;
  for (Eigen::Index i = 0; i < x.size(); ++i) x.data()[i] = static_cast<S>(rng.uniform(-1, 1));
  for (Eigen::Index i = 0; i < t.size(); ++i) t.data()[i] = static_cast<S>(rng.uniform(-1, 1));
  return rate([&] {
    nn::squared_error(net.forward(x, ws), t, g);
    net.backward(ws, g);
    adam.step(net);
  }, 20000);
}

double mlp_forwards_per_second() {
  using Net = nn::Mlp4x64Tanh<2, 3, float>;
  loca::Rng rng(1);
  Net net(rng);
  Net::Workspace ws;
  Eigen::Matrix<float, 2, Eigen::Dynamic> x = Eigen::MatrixXf::Random(2, 32);
  float sink = 0;
  const double r = rate([&] { sink += net.forward(x, ws)(0, 0); }, 50000);
  return sink == 12345.f ? 0.0 : r;
}

/// Updates/s through the tape, and heap allocations per update after warm-up (-1 if unknown).
std::pair<double, double> tape_updates_per_second() {
  loca::Rng rng(1);
  nn::Parameters<float> store;
  const nn::DenseStack<float> mlp(store, "q", {2, 64, 64, 64, 64, 3}, nn::ActivationKind::tanh, rng);
  nn::Adam<float> adam(store, nn::AdamParams{.lr = 1e-4});
  nn::Tape<float> tape;
  const Eigen::MatrixXf x = Eigen::MatrixXf::Random(2, 32), t = Eigen::MatrixXf::Random(3, 32);
  auto update = [&] {
    tape.clear();
    const auto y = mlp(tape, store, tape.constant(x));
    const auto loss = tape.sum(tape.squared_error(y, tape.constant(t)));
    store.zero_grad();
    tape.backward(loss);
    adam.step(store);
  };
  const double r = rate(update, 10000);
  double allocations = -1;
#ifdef LOCA_BENCH_COUNTS_MALLOC
  const unsigned long long before = bench::malloc_calls;
  for (int i = 0; i < 1000; ++i) update();
  allocations = static_cast<double>(bench::malloc_calls - before) / 1000.0;
#endif
  return {r, allocations};
}

/// Images/s through one convolution layer on the tape, forward + backward (float, batch 50).
double conv_images_per_second(bool transposed) {
  loca::Rng rng(1);
  nn::Parameters<float> store;
  const nn::Conv2dShape enc{.in_channels = 3, .out_channels = 32, .height = 64, .width = 64, .kernel = 4, .stride = 2};
  const nn::Conv2dShape dec{.in_channels = 64, .out_channels = 32, .height = 14, .width = 14, .kernel = 6, .stride = 2};
  const nn::Conv2d<float> conv(store, "enc", enc, rng);
  const nn::ConvTranspose2d<float> deconv(store, "dec", dec, rng);
  const int batch = 50;
  const Eigen::MatrixXf x = Eigen::MatrixXf::Random(transposed ? 64 * 14 * 14 : 3 * 64 * 64, batch);
  nn::Tape<float> tape;
  const double updates = rate([&] {
    tape.clear();
    const auto y = transposed ? deconv(tape, store, tape.constant(x)) : conv(tape, store, tape.constant(x));
    store.zero_grad();
    tape.backward(tape.sum(tape.square(y)));
  }, 20, 2);
  return updates * batch;
}

}  // namespace

int main() {
  bench::print_machine();
  std::printf("mlp 4x64 tanh forward+backward+adam updates/s (batch 32): %.0f updates/s\n", mlp_updates_per_second<float>());
  std::printf("mlp 4x64 tanh forward+backward+adam updates/s (batch 32, double): %.0f updates/s\n",
              mlp_updates_per_second<double>());
  std::printf("mlp 4x64 tanh forward passes/s (batch 32): %.0f passes/s\n", mlp_forwards_per_second());
  const auto [tape_rate, tape_allocations] = tape_updates_per_second();
  std::printf("tape mlp 4x64 tanh forward+backward+adam updates/s (batch 32): %.0f updates/s\n", tape_rate);
  if (tape_allocations >= 0)
    std::printf("heap allocations per tape mlp update after warm-up: %.3f allocations\n", tape_allocations);
  std::printf("tape conv2d 3->32 k4 s2 64x64 forward+backward (batch 50): %.0f images/s\n", conv_images_per_second(false));
  std::printf("tape conv_transpose2d 64->32 k6 s2 14x14->32x32 forward+backward (batch 50): %.0f images/s\n",
              conv_images_per_second(true));
}
