// Shared by bench_planet and bench_dreamer: the rate of a repeated call, the pixel reacher, and
// phase-1 episodes that fill an agent's buffer.
#pragma once

#include <chrono>

#include "loca.hpp"

namespace bench {
/// Calls of f per second over at least min_seconds, after one warm-up call.
template <class F>
double per_second(F&& f, double min_seconds = 1.0) {
  f();
  const auto t0 = std::chrono::steady_clock::now();
  int n = 0;
  double s = 0;
  do {
    f();
    ++n;
    s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  } while (s < min_seconds);
  return n / s;
}

/// ReacherLoCA with 64 x 64 x 3 pixel observations (the paper configurations').
struct Pixels : loca::ReacherDefaults {
  static constexpr loca::ReacherObservation observation = loca::ReacherObservation::pixels;
};

/// Drives `agent` through `episodes` whole phase-1 episodes of `env`.
template <class Agent, class Env>
void run_episodes(Agent& agent, Env& env, int episodes, loca::Rng& er, loca::Rng& ar) {
  for (int e = 0; e < episodes; ++e) {
    auto o = env.reset(loca::Start::phase1, er);
    agent.begin_episode(o, ar);
    for (int k = 0; k < Env::decisions_per_episode; ++k) {
      const auto a = agent.act(o, ar);
      auto r = env.step(a, er);
      agent.observe({o, a, r.reward, r.observation, false, r.truncated}, ar);
      o = r.observation;
    }
  }
}
}  // namespace bench
