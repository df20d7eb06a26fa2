// DreamerV2 benchmarks, one thread. Output: one line per figure, "<figure>: <number> <unit>".
//   - world-model updates/s (the categorical RSSM's loss, backward pass, clipping, Adam);
//   - actor-critic updates/s (imagination from every posterior state of a batch, the lambda-
//     returns, the actor's and the critic's backward passes and Adam steps);
//   - imagined transitions/s in the forward pass of that imagination and the GFLOP/s of its
//     matrix products, beside Eigen's own rate for the same products at the same shapes; the
//     line "imagination, <config>: <P> % of Eigen's product rate";
//   - whole-agent decisions/s: acting (belief update and actor) and training as the schedule
//     interleaves them (one update every train_every decisions);
//   - from pixels: the image coders' GFLOP/s on the tape beside Eigen's for exactly their matrix
//     products ("pixel coders, <config>: <P> % of Eigen's product rate"), and their share of a
//     world-model update;
//   - peak memory.
// Configurations: cpu (state observations, DreamerV2CpuConfig, dreamerv2_cpu_params), pixels
// (64x64 pixels, DreamerV2PixelConfig, dreamerv2_cpu_params) and paper (64x64 pixels,
// DreamerV2PaperConfig, dreamerv2_paper_params).
// Usage: bench_dreamer [cpu|pixels|paper|all] (default all).
#include <chrono>
#include <cstdio>
#include <string>
#include <vector>

#include "common.hpp"
#include "loca.hpp"
#include "rssm_agents.hpp"

namespace {
using bench::per_second, bench::Pixels, bench::run_episodes;

/// The matrix products (rows x inner) of one imagined step: the actor, the transition (input
/// layer and GRU), the prior, the reward head, the target critic and the critic.
template <class C>
std::vector<std::pair<int, int>> imagination_products() {
  constexpr int H = C::deterministic, Z = C::stochastic * C::classes, U = C::hidden, A = C::actions, F = H + Z,
                hu = C::head_units > 0 ? C::head_units : C::hidden, bu = C::behaviour_units;
  std::vector<std::pair<int, int>> p;
  const auto mlp = [&](int in, int units, int layers, int out) {
    p.emplace_back(units, in);
    for (int l = 1; l < layers; ++l) p.emplace_back(units, units);
    p.emplace_back(out, units);
  };
  mlp(F, bu, C::behaviour_layers, 2 * A);                     // actor
  p.emplace_back(U, Z + A);                                    // transition input
  p.emplace_back(3 * H, U);                                    // GRU, input
  p.emplace_back(3 * H, H);                                    // GRU, state
  mlp(H, U, 1, Z);                                             // prior
  mlp(F, hu, C::head_layers, 1);                               // reward head
  for (int critic = 0; critic < 2; ++critic) mlp(F, bu, C::behaviour_layers, 1);  // target critic, critic
  return p;
}
template <class C>
double flops_per_transition() {
  double f = 0;
  for (auto [rows, inner] : imagination_products<C>()) f += 2.0 * rows * inner;
  return f;
}
/// Eigen's rate for exactly those products on N columns, in FLOP/s.
template <class C>
double eigen_product_rate(int N) {
  std::vector<Eigen::MatrixXf> w, x, y;
  for (auto [rows, inner] : imagination_products<C>()) {
    w.push_back(Eigen::MatrixXf::Random(rows, inner));
    x.push_back(Eigen::MatrixXf::Random(inner, N));
    y.emplace_back(rows, N);
  }
  const double rate = per_second([&] {
    for (std::size_t i = 0; i < w.size(); ++i) y[i].noalias() = w[i] * x[i];
  });
  return rate * N * flops_per_transition<C>();
}

template <class C, class Env>
void run(const char* name, const loca::DreamerV2Params& params, double min_seconds) {
  using Agent = loca::DreamerV2<C, Env>;
  loca::DreamerV2Params p = params;
  p.seed_episodes = 100000;  // stays random: the benchmark drives the updates itself
  Agent agent(loca::Rng(3), p);
  Env env;
  loca::Rng er(4), ar(5);
  run_episodes(agent, env, 2, er, ar);
  // 1. Whole updates (world model, then behaviour).
  const double ups = per_second([&] { agent.train(1, ar); }, min_seconds);
  std::printf("DreamerV2 updates/s, %s (B %d x L %d, imagination horizon %d): %.2f updates/s\n", name, p.batch, p.length,
              p.horizon, ups);
  // 2. The behaviour alone, from B x L posterior-like starts.
  const int N = p.batch * p.length;
  Eigen::MatrixXf h0 = Eigen::MatrixXf::Random(C::deterministic, N) * 0.5f;
  Eigen::MatrixXf z0 = Eigen::MatrixXf::Zero(C::stochastic * C::classes, N);
  for (int j = 0; j < N; ++j)
    for (int v = 0; v < C::stochastic; ++v) z0(v * C::classes + (j + v) % C::classes, j) = 1;
  loca::nn::Tape<float> tape;
  const double forward = per_second([&] {
    tape.clear();
    agent.behaviour_loss(tape, h0, z0, ar);
  }, min_seconds);
  const double behaviour = per_second([&] {
    tape.clear();
    const auto b = agent.behaviour_loss(tape, h0, z0, ar);
    tape.backward(b.actor);
    tape.backward(b.critic);
  }, min_seconds);
  // 3. The world model alone: loss, backward pass, clipping and Adam on a batch of B x L steps.
  loca::SequenceBatch<float> batch;
  batch.batch = p.batch;
  batch.length = p.length;
  batch.observations = Eigen::MatrixXf::Random(Agent::inputs, N) * 0.5f;
  batch.actions = Eigen::MatrixXf::Random(C::actions, N);
  batch.rewards = Eigen::MatrixXf::Random(1, N).cwiseAbs();
  auto& model = agent.model();
  loca::nn::AdamParams ap;
  ap.lr = p.model_learning_rate;
  ap.eps = p.adam_epsilon;
  loca::nn::Adam<float> adam(model.parameters().parameters().size(), ap);
  const double world = per_second([&] {
    tape.clear();
    const auto terms = model.loss(tape, batch, {p.kl_scale, p.free_nats, p.kl_balance}, ar);
    model.parameters().zero_grad();
    tape.backward(terms.total);
    loca::nn::clip_grad_norm(p.grad_clip, model.parameters());
    adam.step(model.parameters());
  }, min_seconds);
  std::printf("world-model updates/s, %s (B %d x L %d): %.2f updates/s\n", name, p.batch, p.length, world);
  std::printf("actor-critic updates/s, %s (%d starts x horizon %d; forward and backward passes): %.2f updates/s\n", name, N,
              p.horizon, behaviour);
  const double tps = forward * N * p.horizon, gflops = tps * flops_per_transition<C>() / 1e9;
  const double eigen = eigen_product_rate<C>(N) / 1e9;
  std::printf("imagined transitions/s, %s (forward pass, %d columns): %.0f transitions/s\n", name, N, tps);
  std::printf("imagination arithmetic, %s: %.2f GFLOP/s (%.0f FLOP per transition)\n", name, gflops, flops_per_transition<C>());
  std::printf("Eigen's product rate at the same shapes, %s: %.2f GFLOP/s\n", name, eigen);
  std::printf("imagination, %s: %.0f %% of Eigen's product rate\n", name, 100.0 * gflops / eigen);
  // 4. Acting: the evaluation policy (belief update and the actor's mean).
  auto policy = agent.evaluation_policy();
  auto o = env.reset(loca::Start::evaluation, er);
  policy.begin_episode(o, ar);
  const double acts = per_second([&] {
    const auto r = env.step(policy(o, ar), er);
    o = r.observation;
    if (r.truncated) {
      o = env.reset(loca::Start::evaluation, er);
      policy.begin_episode(o, ar);
    }
  }, min_seconds);
  std::printf("acting decisions/s, %s (belief update and actor): %.4g decisions/s\n", name, acts);
  std::printf("whole-agent decisions/s, %s (acting, and an update every %d decisions): %.4g decisions/s\n", name,
              p.train_every, 1.0 / (1.0 / acts + 1.0 / (ups * p.train_every)));
  // 5. From pixels, the coders alone (on a tape of their own: the peak memory before it is the agent's).
  if constexpr (Agent::Model::image) {
    std::printf("peak memory so far (the agent's updates and acting), %s: %.0f MiB\n", name, bench::peak_mib());
    const double coders = bench::print_coder_share(name, model, N, min_seconds);
    std::printf("pixel coders' share of a world-model update, %s: %.0f %%\n", name, 100.0 * coders * world);
  }
}
}  // namespace

int main(int argc, char** argv) {
  const std::string which = argc > 1 ? argv[1] : "all";
  if (which != "cpu" && which != "pixels" && which != "paper" && which != "all") {
    std::fprintf(stderr, "usage: bench_dreamer [cpu|pixels|paper|all]\n");
    return 2;
  }
  bench::print_machine();
  if (which == "cpu" || which == "all")
    run<loca::DreamerV2CpuConfig, loca::ReacherLoCA<>>("cpu", loca::dreamerv2_cpu_params(loca::ReplayMode::reset), 2.0);
  if (which == "pixels" || which == "all")
    run<loca::DreamerV2PixelConfig, loca::ReacherLoCA<Pixels>>("pixels", loca::dreamerv2_cpu_params(loca::ReplayMode::reset), 3.0);
  if (which == "paper" || which == "all") run<loca::DreamerV2PaperConfig, loca::ReacherLoCA<Pixels>>("paper", loca::dreamerv2_paper_params(loca::ReplayMode::reset), 5.0);
  std::printf("peak memory: %.0f MiB\n", bench::peak_mib());
}
