// Nonlinear Dyna Q on MountainCarLoCA (one thread): environment steps/s of the agent with 5
// model-learning and 5 planning steps per step (the paper's best settings and the default
// per-action value networks, buffers warmed up first), the same with the paper code's shared value
// network (--q-network shared), heap allocations
// per step after warm-up (glibc only), and the process's peak memory once both 3M-entry buffers
// are full.
// Output: one line per figure, "<figure>: <number> <unit>".
#include <chrono>
#include <cstdio>
#include <fstream>
#include <string>

#include "cli.hpp"  // examples/driver/: the driver's flag parsing
#include "common.hpp"
#include "count_malloc.hpp"
#include "loca.hpp"

int main(int argc, char** argv) {
  // Usage: bench_nonlinear [STEPS]: the steps of each run (default 20,000), of which the first
  // 2,000 warm up untimed, so at least 2,001.
  std::int64_t steps = 20000;
  try {
    if (argc > 2) driver::cli::fail("takes one argument at most");
    if (argc == 2) steps = driver::cli::parse_integer("STEPS", argv[1], 2001, 1000000000);
  } catch (const driver::cli::UsageError& e) {
    std::fprintf(stderr, "bench_nonlinear: %s; usage: bench_nonlinear [STEPS]\n", e.message.c_str());
    return 2;
  }
  bench::print_machine();
  const double g = loca::MountainCarLoCA::discount();
  // Environment steps/s of an experiment after a warm-up in which the buffers fill with a few
  // thousand transitions and the workspaces are sized.
  const auto steps_per_second = [](auto& exp) {
    exp.run(2000);
    const auto t0 = std::chrono::steady_clock::now();
    const std::int64_t n = exp.run();
    return static_cast<double>(n) / std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  };
  {
    loca::NonlinearDynaQ<> agent(loca::Rng::stream(1, 0, loca::Stream::initialisation), g);
    loca::Schedule s = loca::mountaincar_schedule(steps);
    s.eval_interval = s.total_steps();
    s.evaluate_at_start = false;
    loca::Experiment exp(loca::MountainCarLoCA(0.0), agent, s, 1, 0);
    const double rate = steps_per_second(exp);
    std::printf("nonlinear dyna q environment steps/s (5 model-learning + 5 planning steps, batch 32, per-action value "
                "networks): %.0f steps/s\n",
                rate);
    std::printf("nonlinear dyna q, time for the paper's 3M-step run at that rate: %.1f min\n", 3e6 / rate / 60);
    {  // the same with the paper code's one shared action-value network (--q-network shared)
      loca::NonlinearDynaParams shared;
      shared.q_network = loca::QNetwork::shared;
      loca::Experiment other(loca::MountainCarLoCA(0.0),
                             loca::NonlinearDynaQ<>(loca::Rng::stream(1, 0, loca::Stream::initialisation), g, shared), s, 1, 0);
      std::printf("nonlinear dyna q with one shared value network, environment steps/s: %.0f steps/s\n",
                  steps_per_second(other));
    }
#ifdef LOCA_BENCH_COUNTS_MALLOC
    // Every per-action batch size has been seen by now (a workspace allocates once per size).
    loca::Schedule more = loca::mountaincar_schedule(2000);  // no evaluation within the count
    more.eval_interval = more.total_steps();
    more.evaluate_at_start = false;
    loca::Experiment again(loca::MountainCarLoCA(0.0), exp.agent(), more, 1, 1);
    again.run(1);
    const unsigned long long before = bench::malloc_calls;
    const std::int64_t k = again.run(1000);
    std::printf("heap allocations per nonlinear dyna q environment step after warm-up: %.3f allocations\n",
                static_cast<double>(bench::malloc_calls - before) / static_cast<double>(k));
#endif
  }
  // Memory: fill both 3M-entry buffers (learning without updates, so it takes seconds).
  loca::NonlinearDynaParams p;
  p.model_steps = 0;
  p.planning_steps = 0;
  loca::NonlinearDynaQ<> agent(loca::Rng::stream(1, 0, loca::Stream::initialisation), g, p);
  loca::MountainCarLoCA env;
  loca::Rng rng(2);
  auto s = env.reset(loca::Start::phase1, rng);
  for (std::size_t i = 0; i < p.learning_buffer; ++i) {
    const int a = agent.act(s, rng);
    const auto r = env.step(a, rng);
    agent.observe(loca::Transition<loca::CarState, int>{s, a, r.reward, r.observation, r.terminated, r.truncated}, rng);
    s = (r.terminated || r.truncated) ? env.reset(loca::Start::phase1, rng) : r.observation;
  }
  std::printf("nonlinear dyna q buffers: %zu learning, %zu rewarding, %zu planning entries\n", agent.learning_size(),
              agent.rewarding_size(), agent.planning_size());
  std::printf("peak memory of the process with both 3M-entry buffers full: %.1f MiB\n", bench::peak_mib());
}
