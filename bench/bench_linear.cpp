// Linear benchmarks on MountainCarLoCA (one thread): training steps/s of each linear agent with
// the paper's best settings for p = 0 (evaluation only at the phase ends), then one whole 4M-step
// run of adaptive linear Dyna with its 4M-entry planning buffer, with its wall time and the
// process's peak memory (VmHWM from /proc/self/status).
// Output: one line per figure, "<figure>: <number> <unit>". `bench_linear quick` skips the 4M run.
#include <chrono>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <string>

#include "common.hpp"
#include "loca.hpp"
#include "studies.hpp"  // examples/driver/: the driver's studies

namespace {
template <class Agent>
double steps_per_second(Agent agent, std::int64_t steps) {
  loca::Schedule s = loca::mountaincar_schedule(steps / 2);
  s.eval_interval = s.total_steps();
  s.evaluate_at_start = false;
  loca::Experiment exp(loca::MountainCarLoCA(0.0), std::move(agent), s, 1, 0);
  const auto t0 = std::chrono::steady_clock::now();
  exp.run();
  return static_cast<double>(exp.steps()) / std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}
}  // namespace

int main(int argc, char** argv) {
  // Usage: bench_linear [quick]
  if (argc > 2 || (argc == 2 && std::strcmp(argv[1], "quick") != 0)) {
    std::fprintf(stderr, "bench_linear: the only argument allowed is 'quick'%s; usage: bench_linear [quick]\n",
                 argc > 2 ? ", once" : "");
    return 2;
  }
  bench::print_machine();
  const bool quick = argc == 2;
  const double g = loca::MountainCarLoCA::discount();
  const auto c10 = loca::mountaincar_tile_coder<10, 10>();
  const auto c5 = loca::mountaincar_tile_coder<5, 14>();
  loca::LinearSarsaParams sarsa;  // alpha 0.1, lambda 0.5, 10 tilings
  std::printf("linear sarsa-lambda training steps/s: %.0f steps/s\n",
              steps_per_second(loca::LinearSarsaLambda<decltype(c10)>(c10, 3, g, sarsa), 2000000));
  loca::LinearDynaParams dyna;
  dyna.alpha = 0.5;
  std::printf("linear dyna (prioritized sweeping, 5 planning steps) training steps/s: %.0f steps/s\n",
              steps_per_second(loca::PrioritizedLinearDyna<decltype(c5)>(c5, 3, g, dyna), 400000));
  std::printf("linear dyna (random one-hot, 5 planning steps) training steps/s: %.0f steps/s\n",
              steps_per_second(loca::LinearDyna<decltype(c5), loca::SearchControl::random_one_hot>(c5, 3, g, dyna), 400000));
  loca::LinearDynaParams adaptive;  // alpha 0.05, beta 0.01, epsilon 0.5, buffer 4M
  std::printf("adaptive linear dyna (5 planning steps) training steps/s: %.0f steps/s\n",
              steps_per_second(loca::AdaptiveLinearDyna<decltype(c5)>(c5, 3, g, adaptive), 1000000));
  if (quick) return 0;
  // One whole run as `loca mountaincar --method adaptive-linear-dyna --runs 1` makes it.
  driver::MountainCarStudy st;
  st.methods = {"adaptive-linear-dyna"};
  std::atomic<std::int64_t> steps{0};
  const auto t0 = std::chrono::steady_clock::now();
  const auto r = driver::run_mountaincar_method(st, "adaptive-linear-dyna", 0, steps);
  const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("adaptive linear dyna 4M-step run with evaluations, wall time: %.1f s\n", sec);
  std::printf("adaptive linear dyna 4M-step run, training steps/s: %.0f steps/s\n", 4e6 / sec);
  std::printf("peak memory of the process (4M-entry planning buffer): %.1f MiB\n", bench::peak_mib());
  return r.evaluations.empty() ? 1 : 0;
}
