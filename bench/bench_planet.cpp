// PlaNet benchmarks, one thread. Output: one line per figure, "<figure>: <number> <unit>".
//   - RSSM transitions/s inside CEM planning (Rssm::imagine, the candidates as columns) and the
//     GFLOP/s they reach, beside Eigen's own rate for the same matrix products at the same shapes;
//     the line "CEM planning, <config>: <P> % of Eigen's product rate";
//   - world-model updates/s (forward, backward, clipping, Adam on the tape);
//   - whole-agent decisions/s (belief update and a full CEM plan) and heap allocations per
//     decision after warm-up (glibc only);
//   - peak memory;
//   - with `memory`: the peak memory of a whole paper-configuration run, measured: a kept buffer
//     of every episode of the paper's schedule (and the bytes its frames take), then world-model
//     updates from it.
//   - from pixels: the image coders' GFLOP/s on the tape beside Eigen's for exactly their matrix
//     products ("pixel coders, <config>: <P> % of Eigen's product rate"), and their share of an
//     update.
// Configurations: cpu (state observations, PlaNetCpuConfig, planet_cpu_params), pixels (64x64
// pixels, PlaNetPixelConfig, planet_cpu_params) and paper (64x64 pixels, PlaNet's sizes,
// planet_paper_params). The paper's decision (J 4000 x H 50 x I 25 = 5 million transitions) is
// timed with one CEM iteration and scaled by 25: the cost is linear in I.
// Usage: bench_planet [cpu|pixels|paper|all|memory] (default all).
#include <chrono>
#include <cstdio>
#include <string>

#include "common.hpp"
#include "loca.hpp"
#include "rssm_agents.hpp"

#include "count_malloc.hpp"

namespace {
using bench::per_second, bench::Pixels, bench::run_episodes;

/// Multiply-adds of one prior transition and its reward (the products imagine() makes).
template <class C>
double flops_per_transition() {
  constexpr double H = C::deterministic, Z = C::stochastic, U = C::hidden, A = C::actions;
  return 2.0 * (U * (Z + A) + 3 * H * U + 3 * H * H + U * H + 2 * Z * U + U * (H + Z) + U * U + U);
}

/// Eigen's rate for exactly imagine()'s products on J columns (no element-wise work), in FLOP/s.
template <class C>
double eigen_product_rate(int J) {
  using M = Eigen::MatrixXf;
  const int H = C::deterministic, Z = C::stochastic, U = C::hidden, A = C::actions;
  M win = M::Random(U, Z + A), wih = M::Random(3 * H, U), whh = M::Random(3 * H, H), p1 = M::Random(U, H),
    p2 = M::Random(2 * Z, U), r1 = M::Random(U, H + Z), r2 = M::Random(U, U), r3 = M::Random(1, U);
  M za = M::Random(Z + A, J), u(U, J), gi(3 * H, J), gh(3 * H, J), hz = M::Random(H + Z, J), p(U, J), st(2 * Z, J),
    q1(U, J), q2(U, J), r(1, J);
  const double rate = per_second([&] {
    u.noalias() = win * za;
    gi.noalias() = wih * u;
    gh.noalias() = whh * hz.topRows(H);
    p.noalias() = p1 * hz.topRows(H);
    st.noalias() = p2 * p;
    q1.noalias() = r1 * hz;
    q2.noalias() = r2 * q1;
    r.noalias() = r3 * q2;
  });
  return rate * J * flops_per_transition<C>();
}

template <class C, class Env>
void run(const char* name, const loca::PlaNetParams& params, bool scale_iterations) {
  using Agent = loca::PlaNet<C, Env>;
  loca::Rng init(1);
  typename Agent::Model model(init);
  const int J = params.cem.candidates, Hz = params.cem.horizon;
  // 1. Planning: one imagine() call of J candidates over the horizon.
  Eigen::MatrixXf actions(2 * Hz, J);
  loca::Rng rng(2);
  for (Eigen::Index i = 0; i < actions.size(); ++i) actions.data()[i] = static_cast<float>(rng.uniform(-1, 1));
  Eigen::VectorXf returns(J), h0 = Eigen::VectorXf::Zero(C::deterministic), z0 = Eigen::VectorXf::Zero(C::stochastic);
  typename Agent::Model::Workspace w;
  const double calls = per_second([&] {
    returns.setZero();
    model.imagine(h0, z0, actions, Hz, returns, w, rng);
  });
  const double tps = calls * J * Hz, gflops = tps * flops_per_transition<C>() / 1e9;
  const double eigen = eigen_product_rate<C>(J) / 1e9;
  std::printf("RSSM transitions/s in CEM planning, %s (J %d, H %d): %.0f transitions/s\n", name, J, Hz, tps);
  std::printf("planning arithmetic, %s: %.1f GFLOP/s (%.0f FLOP per transition)\n", name, gflops, flops_per_transition<C>());
  std::printf("Eigen's product rate at the same shapes, %s: %.1f GFLOP/s\n", name, eigen);
  std::printf("CEM planning, %s: %.0f %% of Eigen's product rate\n", name, 100.0 * gflops / eigen);
  // 2. World-model updates: an agent with a buffer of random episodes.
  loca::PlaNetParams p = params;
  p.seed_episodes = 100000;  // stays random: the benchmark drives the updates itself
  Agent agent(loca::Rng(3), p);
  Env env;
  loca::Rng er(4), ar(5);
  const int episodes = std::max(2, (p.length + Env::decisions_per_episode) / Env::decisions_per_episode + 1);
  run_episodes(agent, env, episodes, er, ar);
  const double ups = per_second([&] { agent.train(1, ar); }, scale_iterations || Agent::Model::image ? 5.0 : 1.0);
  std::printf("world-model updates/s, %s (B %d x L %d): %.2f updates/s\n", name, p.batch, p.length, ups);
  // 3. Whole-agent decisions: the evaluation policy (belief update and a full plan, no noise).
  loca::PlaNetParams q = params;
  const int iterations = q.cem.iterations;
  if (scale_iterations) q.cem.iterations = 1;
  Agent planner(loca::Rng(3), q);
  auto policy = planner.evaluation_policy();
  auto o = env.reset(loca::Start::evaluation, er);
  policy.begin_episode(o, ar);
  for (int k = 0; k < 3; ++k) o = env.step(policy(o, ar), er).observation;  // warm up
  const int n = scale_iterations ? 3 : 200;
#ifdef LOCA_BENCH_COUNTS_MALLOC
  const unsigned long long m0 = bench::malloc_calls;
#endif
  const auto t0 = std::chrono::steady_clock::now();
  for (int k = 0; k < n; ++k) o = env.step(policy(o, ar), er).observation;
  double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / n;
#ifdef LOCA_BENCH_COUNTS_MALLOC
  const double allocs = static_cast<double>(bench::malloc_calls - m0) / n;
#endif
  if (scale_iterations) s *= iterations;
  std::printf("whole-agent decisions/s, %s (I %d, a plan every %d decision%s%s): %.4g decisions/s (%.4g s per decision)\n",
              name, iterations, q.action_repeat, q.action_repeat == 1 ? "" : "s",
              scale_iterations ? ", timed at I 1 and scaled" : "", 1.0 / s, s);
#ifdef LOCA_BENCH_COUNTS_MALLOC
  std::printf("heap allocations per decision after warm-up, %s: %.2f allocations\n", name, allocs);
#endif
  // 4. From pixels, the coders alone (on a tape of their own: the peak memory before it is the agent's).
  if constexpr (Agent::Model::image) {
    std::printf("peak memory so far (the agents' updates and decisions), %s: %.0f MiB\n", name, bench::peak_mib());
    const double coders = bench::print_coder_share(name, agent.model(), p.batch * p.length, 3.0);
    std::printf("pixel coders' share of a world-model update, %s: %.0f %%\n", name, 100.0 * coders * ups);
  }
}
/// The peak of a whole paper-configuration run that keeps its buffer: every episode of the
/// paper's schedule (random ones: a frame's FrameDiff is the arm's pixels, of about the same
/// number in any pose), then two world-model updates, whose tape holds 50 x 50 frames' activations.
void paper_run_memory() {
  using Env = loca::ReacherLoCA<Pixels>;
  loca::PlaNetParams p = loca::planet_paper_params(loca::ReplayMode::reset);
  p.seed_episodes = 100000;  // random episodes, no updates: the benchmark drives them
  loca::PlaNet<loca::PlaNetPaperConfig, Env> agent(loca::Rng(1), p);
  const auto schedule = loca::planet_schedule();
  const int episodes = static_cast<int>(schedule.total_steps() / Env::decisions_per_episode);
  Env env;
  loca::Rng er(4), ar(5);
  const auto t0 = std::chrono::steady_clock::now();
  run_episodes(agent, env, episodes, er, ar);
  const double fill = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("paper-configuration buffer filled with a whole run's %d episodes in %.1f s; peak memory so far: %.0f MiB\n",
              episodes, fill, bench::peak_mib());
  std::size_t frames = 0, bytes = 0;
  for (const auto& e : agent.replay().episodes)
    for (const auto& o : e.observations) {
      ++frames;
      bytes += o.data.size();
    }
  std::printf("its %zu frames as FrameDiffs: %.0f MiB (%.0f bytes a frame; whole, %.2f GiB)\n", frames,
              static_cast<double>(bytes) / (1024.0 * 1024), static_cast<double>(bytes) / static_cast<double>(frames),
              static_cast<double>(frames) * 64 * 64 * 3 / (1024.0 * 1024 * 1024));
  agent.train(2, ar);
  std::printf("peak memory of a whole paper-configuration run (kept buffer and world-model updates): %.2f GiB\n",
              bench::peak_mib() / 1024.0);
}
}  // namespace

int main(int argc, char** argv) {
  const std::string which = argc > 1 ? argv[1] : "all";
  if (which != "cpu" && which != "pixels" && which != "paper" && which != "all" && which != "memory") {
    std::fprintf(stderr, "usage: bench_planet [cpu|pixels|paper|all|memory]\n");
    return 2;
  }
  bench::print_machine();
  if (which == "memory") {
    paper_run_memory();
    return 0;
  }
  if (which == "cpu" || which == "all")
    run<loca::PlaNetCpuConfig, loca::ReacherLoCA<>>("cpu", loca::planet_cpu_params(loca::ReplayMode::reset), false);
  if (which == "pixels" || which == "all")
    run<loca::PlaNetPixelConfig, loca::ReacherLoCA<Pixels>>("pixels", loca::planet_cpu_params(loca::ReplayMode::reset), false);
  if (which == "paper" || which == "all") {
    run<loca::PlaNetPaperConfig, loca::ReacherLoCA<Pixels>>("paper", loca::planet_paper_params(loca::ReplayMode::reset), true);
  }
  std::printf("peak memory: %.0f MiB\n", bench::peak_mib());
}
