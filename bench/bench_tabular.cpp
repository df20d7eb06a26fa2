// Tabular benchmarks: training steps/s of each tabular agent on GridWorldLoCA (one thread,
// evaluation only at the phase ends), and the wall time of the whole Figure-2 reproduction
// (`loca gridworld --method all --runs 10`: 4 methods x 10 runs x 200,000 steps, 100 evaluation
// episodes every 500 steps) on all hardware threads.
// Output: one line per figure, "<figure>: <number> <unit>".
#include <chrono>
#include <cstdio>
#include <string>

#include "common.hpp"
#include "loca.hpp"
#include "studies.hpp"  // examples/driver/: the driver's studies

namespace {
template <class Agent>
double steps_per_second(Agent agent) {
  loca::GridWorldLoCA env;
  loca::Schedule s;
  s.phases = loca::loca_phases(1000000, 500000, 500000);
  s.eval_interval = s.total_steps();
  s.eval_episodes = 100;
  s.evaluate_at_start = false;
  loca::Experiment exp(env, std::move(agent), s, 1, 0);
  const auto t0 = std::chrono::steady_clock::now();
  exp.run();
  const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return static_cast<double>(exp.steps()) / sec;
}
}  // namespace

int main() {
  bench::print_machine();
  const loca::GridWorldLoCA env;
  const int n = env.num_states(), m = env.num_actions();
  const double g = env.discount();
  std::printf("mb-1-r training steps/s: %.0f steps/s\n", steps_per_second(loca::MB1R(n, m, g)));
  std::printf("mb-1-c training steps/s: %.0f steps/s\n", steps_per_second(loca::MB1C(n, m, g)));
  std::printf("mb-2-r training steps/s: %.0f steps/s\n", steps_per_second(loca::MB2R(n, m, g)));
  std::printf("sarsa-lambda training steps/s: %.0f steps/s\n", steps_per_second(loca::SarsaLambda(n, m, g)));
  driver::GridworldStudy st;  // the defaults are the paper's: all methods, 10 runs
  double best = 1e300;
  for (int rep = 0; rep < 3; ++rep) {
    const auto t0 = std::chrono::steady_clock::now();
    const auto result = driver::run_gridworld_study(st);
    best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  std::printf("gridworld reproduction wall time (%d threads, best of 3): %.3f s\n", loca::default_threads(), best);
}
