// PlaNet (Section 4 and Appendix B of the paper): the RSSM's world-model loss against central
// finite differences, the planner's fused forward pass against the tape, the CEM on a model whose
// best plan is known in closed form, the replay variants, the pixel replay's FrameDiffs, a
// trained model against a constant predictor, save and resume, a kept run's phase 1 going on as
// the reset run or lengthened from its end, a diverging run, and planning and acting at the
// paper's sizes without heap allocations.
#include <doctest/doctest.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <numeric>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "../bench/count_malloc.hpp"  // counts heap allocations where it can (not under ASan)
#include "../bench/rssm_agents.hpp"
#include "loca.hpp"
#include "rssm_fixtures.hpp"
#include "reacher_study.hpp"

namespace nn = loca::nn;

namespace {
struct TinyDouble : loca::RssmDefaults {
  using Scalar = double;
  static constexpr int deterministic = 5, stochastic = 3, hidden = 4, embedding = 6;
};
struct TinyFloat : loca::RssmDefaults {
  static constexpr int deterministic = 16, stochastic = 4, hidden = 16, embedding = 16;
};

using rssm_fixtures::random_batch, rssm_fixtures::ShortEnv;
using TinyPlaNet = loca::PlaNet<TinyFloat, ShortEnv>;

loca::PlaNetParams tiny_params() {
  loca::PlaNetParams p;
  p.batch = 4;
  p.length = 6;
  p.updates_per_episode = 1;
  p.seed_episodes = 50;
  p.action_repeat = 1;
  p.cem = {4, 2, 16, 4, true};
  return p;
}
}  // namespace

TEST_CASE("rssm: the world-model loss's gradient matches central finite differences (double)") {
  for (const double free_nats : {0.0, 0.02}) {
    CAPTURE(free_nats);
    loca::Rng init(3), data(4);
    loca::Rssm<TinyDouble, 7> model(init);
    const auto batch = random_batch(7, 3, 4, data);
    const loca::RssmLossOptions opt{0.7, free_nats};
    const loca::Rng noise(11);  // the same latent samples in every evaluation
    nn::Tape<double> tape;
    const auto loss = [&] {
      tape.clear();
      loca::Rng r = noise;
      return tape.value(model.loss(tape, batch, opt, r).total)(0, 0);
    };
    tape.clear();
    loca::Rng r = noise;
    const auto terms = model.loss(tape, batch, opt, r);
    auto& store = model.parameters();
    store.zero_grad();
    tape.backward(terms.total);
    const Eigen::VectorXd analytic = store.gradients();
    CHECK(analytic.norm() > 0.1);
    Eigen::VectorXd& values = store.parameters();
    int bad = 0;
    for (Eigen::Index i = 0; i < values.size(); ++i) {
      const double keep = values[i];
      values[i] = keep + 1e-6;
      const double up = loss();
      values[i] = keep - 1e-6;
      const double down = loss();
      values[i] = keep;
      const double numeric = (up - down) / 2e-6;
      if (std::abs(numeric - analytic[i]) > 1e-7 * std::max(1.0, std::abs(analytic[i]))) {
        if (bad++ < 5) MESSAGE(store.layout() << " coordinate " << i << ": analytic " << analytic[i] << " numeric " << numeric);
      }
    }
    CHECK(bad == 0);
  }
}

TEST_CASE("rssm: the loss is the mean of its terms, with free nats per step") {
  loca::Rng init(3), data(4);
  loca::Rssm<TinyDouble, 7> model(init);
  const auto batch = random_batch(7, 3, 4, data);
  nn::Tape<double> tape;
  loca::Rng r1(5), r2(5);
  const auto a = model.loss(tape, batch, {2.0, 0.0}, r1);
  const double total = tape.value(a.total)(0, 0), obs = tape.value(a.observation)(0, 0),
               rew = tape.value(a.reward)(0, 0), kl = tape.value(a.kl)(0, 0);
  CHECK(total == doctest::Approx(obs + rew + 2.0 * kl).epsilon(1e-12));
  CHECK(kl > 0.0);
  // Free nats above every step's KL: the term is exactly the floor and passes no gradient.
  nn::Tape<double> t2;
  const auto b = model.loss(t2, batch, {2.0, 1e6}, r2);
  CHECK(t2.value(b.kl)(0, 0) == doctest::Approx(1e6));
  CHECK(t2.value(b.observation)(0, 0) == doctest::Approx(obs).epsilon(1e-12));
}

TEST_CASE("rssm, Gaussian: every term of the loss by hand, with PlaNet's free nats per step and column") {
  loca::Rng init(3), data(4);
  loca::Rssm<TinyDouble, 7> model(init);
  const auto batch = random_batch(7, 3, 4, data);
  const auto hand = rssm_fixtures::hand_loss_terms(model, batch, 0.0, 5);
  REQUIRE(hand.per_column.size() == 12);
  std::vector<double> sorted = hand.per_column;
  std::sort(sorted.begin(), sorted.end());
  // Free nats between the columns' KLs: floored per column, the mean differs from the floored mean.
  const double free = (sorted[5] + sorted[6]) / 2;
  const auto floored = rssm_fixtures::hand_loss_terms(model, batch, free, 5);
  REQUIRE(std::abs(floored.kl - std::max(hand.kl, free)) > 1e-3);
  for (const double f : {0.0, free}) {
    CAPTURE(f);
    const auto& want = f == 0.0 ? hand : floored;
    nn::Tape<double> t;
    loca::Rng rng(5);
    const auto terms = model.loss(t, batch, {0.7, f}, rng);
    CHECK(t.value(terms.observation)(0, 0) == doctest::Approx(want.observation).epsilon(1e-12));
    CHECK(t.value(terms.reward)(0, 0) == doctest::Approx(want.reward).epsilon(1e-12));
    CHECK(t.value(terms.kl)(0, 0) == doctest::Approx(want.kl).epsilon(1e-12));
    CHECK(t.value(terms.total)(0, 0) == doctest::Approx(want.observation + want.reward + 0.7 * want.kl).epsilon(1e-12));
  }
}

TEST_CASE("rssm: the planner's fused forward pass equals the prior rolled out on the tape") {
  loca::Rng init(8);
  loca::Rssm<TinyDouble, 7> model(init);
  constexpr int horizon = 4, J = 5;
  loca::Rng data(9);
  Eigen::MatrixXd actions(2 * horizon, J);
  for (Eigen::Index i = 0; i < actions.size(); ++i) actions.data()[i] = data.uniform(-1, 1);
  Eigen::VectorXd h0(5), z0(3);
  for (int i = 0; i < 5; ++i) h0(i) = data.uniform(-1, 1);
  for (int i = 0; i < 3; ++i) z0(i) = data.uniform(-1, 1);
  Eigen::VectorXd fused = Eigen::VectorXd::Zero(J);
  decltype(model)::Workspace w;
  loca::Rng r1(10);
  model.imagine(h0, z0, actions, horizon, fused, w, r1);
  // The same on the tape: the columns are the candidates, z sampled from the prior.
  nn::Tape<double> t;
  loca::Rng r2(10);
  nn::Var h = t.constant(h0.replicate(1, J)), z = t.constant(z0.replicate(1, J));
  Eigen::VectorXd taped = Eigen::VectorXd::Zero(J);
  for (int k = 0; k < horizon; ++k) {
    h = model.transition(t, h, z, t.constant(actions.middleRows(2 * k, 2)));
    const auto [m, s] = model.prior(t, h);
    z = t.sample_gaussian(m, s, r2);
    taped += t.value(model.predict_reward(t, t.concat_rows(h, z))).row(0).transpose();
  }
  for (int j = 0; j < J; ++j) CHECK(fused(j) == doctest::Approx(taped(j)).epsilon(1e-12));
  CHECK(r1.uniform() == r2.uniform());  // the same draws, in the same order
  // Planning again reuses the buffers.
  const double* before = w.gi.data();
  fused.setZero();
  model.imagine(h0, z0, actions, horizon, fused, w, r1);
  CHECK(w.gi.data() == before);
}

TEST_CASE("stack_product: the tiled product is Eigen's, entry for entry, and packs on the stack") {
  struct Shape {
    Eigen::Index m, k, n;
    bool exact;  // whole register panels fit on every x86 build: rounded as Eigen's own product
  };
  // The planner's GRU, prior and reward layers at J = 400, and the paper encoder's four
  // convolutions for one 64 x 64 frame.
  const Shape shapes[] = {{600, 200, 400, true}, {200, 230, 400, true}, {60, 200, 400, true}, {200, 32, 400, true},
                          {32, 48, 961, false},  {64, 512, 196, false}, {128, 1024, 36, false}, {256, 2048, 4, false}};
  loca::Rng rng(3);
  for (const auto& sh : shapes) {
    CAPTURE(sh.m);
    CAPTURE(sh.k);
    CAPTURE(sh.n);
    Eigen::MatrixXf a(sh.m, sh.k), b(sh.k, sh.n), out(sh.m, sh.n);
    for (Eigen::Index i = 0; i < a.size(); ++i) a.data()[i] = static_cast<float>(rng.uniform(-1, 1));
    for (Eigen::Index i = 0; i < b.size(); ++i) b.data()[i] = static_cast<float>(rng.uniform(-1, 1));
    const Eigen::MatrixXf eigen = a * b;
#ifdef LOCA_BENCH_COUNTS_MALLOC
    const auto before = bench::malloc_calls;
#endif
    nn::detail::stack_product(a, b, out);
#ifdef LOCA_BENCH_COUNTS_MALLOC
    CHECK(bench::malloc_calls == before);
#endif
    if (sh.exact) {
      CHECK((out.array() == eigen.array()).all());
    } else {
      CHECK((out - eigen).cwiseAbs().maxCoeff() <= 1e-5f * eigen.cwiseAbs().maxCoeff());
    }
  }
}

TEST_CASE("rssm: at the paper's sizes, planning and the belief update from pixels allocate nothing after warm-up") {
  loca::Rng init(1);
  using Model = loca::Rssm<loca::PlaNetPaperConfig, 3 * 64 * 64, 64>;
  Model model(init);
  constexpr int horizon = 2, J = 400;  // the paper plans 4,000 candidates 50 steps ahead; the shapes tile alike
  loca::Rng rng(2);
  Eigen::MatrixXf actions(2 * horizon, J);
  for (Eigen::Index i = 0; i < actions.size(); ++i) actions.data()[i] = static_cast<float>(rng.uniform(-1, 1));
  Eigen::VectorXf returns = Eigen::VectorXf::Zero(J), h = Eigen::VectorXf::Zero(200), z = Eigen::VectorXf::Zero(30);
  Eigen::VectorXf pixels(3 * 64 * 64), action = Eigen::VectorXf::Zero(2);
  for (Eigen::Index i = 0; i < pixels.size(); ++i) pixels(i) = static_cast<float>(rng.uniform(-0.5, 0.5));
  Model::Workspace w;
  nn::Tape<float> tape;
  const auto act = [&] {
    model.update_belief(tape, h, z, action, pixels, rng);
    model.imagine(h, z, actions, horizon, returns, w, rng);
  };
  act();
  act();
#ifdef LOCA_BENCH_COUNTS_MALLOC
  const auto before = bench::malloc_calls;
  act();
  CHECK(bench::malloc_calls == before);
#endif
  CHECK(returns.allFinite());
  CHECK(h.allFinite());
}

TEST_CASE("cem: finds the best plan of a model whose optimum is known in closed form") {
  // Score: -|a - target|^2 summed over the horizon; the optimum is the target sequence, whose
  // first action is (0.5, -0.3). A target outside [-1, 1] is best approached by the bound.
  constexpr int horizon = 3;
  Eigen::VectorXf target(2 * horizon);
  target << 0.5f, -0.3f, -0.8f, 0.1f, 1.6f, 0.0f;
  const auto score = [&](const auto& actions, int, auto& returns, loca::Rng&) {
    for (Eigen::Index j = 0; j < actions.cols(); ++j) returns(j) -= (actions.col(j) - target).squaredNorm();
  };
  loca::CemPlanner<float, 2> cem(loca::CemParams{horizon, 10, 500, 50, false});
  loca::Rng rng(1);
  const Eigen::Vector2f a = cem.plan(score, rng);
  CHECK(a(0) == doctest::Approx(0.5).epsilon(0.03));
  CHECK(a(1) == doctest::Approx(-0.3).epsilon(0.03));
  CHECK(cem.mean()(2) == doctest::Approx(-0.8).epsilon(0.03));
  CHECK(cem.mean()(4) > 0.95f);  // clipped candidates: the best is the bound
  // Too few iterations cannot get there: the test would notice a planner that did not refit.
  loca::CemPlanner<float, 2> once(loca::CemParams{horizon, 1, 500, 50, false});
  loca::Rng rng2(1);
  const Eigen::Vector2f b = once.plan(score, rng2);
  CHECK((b - Eigen::Vector2f(0.5f, -0.3f)).norm() > (a - Eigen::Vector2f(0.5f, -0.3f)).norm());
  // Same generator, same plan.
  loca::CemPlanner<float, 2> again(loca::CemParams{horizon, 10, 500, 50, false});
  loca::Rng rng3(1);
  CHECK(again.plan(score, rng3) == a);
}

TEST_CASE("cem: each refit is the mean and deviation of exactly the top best candidates; the plan is the mean's first action") {
  constexpr int H = 3, J = 20, K = 5, n = 2 * H;
  loca::CemPlanner<double, 2> cem({H, 2, J, K, false});
  std::vector<Eigen::MatrixXd> populations;
  std::vector<Eigen::VectorXd> scores;
  loca::Rng scorer(99);
  const auto score = [&](const auto& actions, int horizon, auto& returns, loca::Rng&) {
    CHECK(horizon == H);
    populations.push_back(actions);
    Eigen::VectorXd r(J);
    for (int j = 0; j < J; ++j) r(j) = scorer.uniform();  // distinct scores: no ties
    returns += r;
    scores.push_back(r);
  };
  loca::Rng rng(1), replay(1);
  const Eigen::Vector2d plan = cem.plan(score, rng);
  REQUIRE(populations.size() == 2);
  // The refit of a population: its K best columns by score, their mean and population deviation.
  const auto refit = [&](std::size_t it) {
    std::vector<int> order(J);
    std::iota(order.begin(), order.end(), 0);
    std::sort(order.begin(), order.end(), [&](int a, int b) { return scores[it](a) > scores[it](b); });
    Eigen::VectorXd mean = Eigen::VectorXd::Zero(n), var = Eigen::VectorXd::Zero(n);
    for (int k = 0; k < K; ++k) mean += populations[it].col(order[static_cast<std::size_t>(k)]) / K;
    for (int k = 0; k < K; ++k) var += (populations[it].col(order[static_cast<std::size_t>(k)]) - mean).array().square().matrix() / K;
    return std::pair{mean, Eigen::VectorXd(var.cwiseSqrt())};
  };
  // The first population is N(0, 1) clipped, the second N(refit of the first) clipped.
  const auto [m1, s1] = refit(0);
  for (int j = 0; j < J; ++j)
    for (int i = 0; i < n; ++i) CHECK(populations[0](i, j) == std::clamp(replay.normal(), -1.0, 1.0));
  for (int j = 0; j < J; ++j)
    for (int i = 0; i < n; ++i)
      CHECK(populations[1](i, j) == doctest::Approx(std::clamp(m1(i) + s1(i) * replay.normal(), -1.0, 1.0)).epsilon(1e-12));
  const auto [m2, s2] = refit(1);
  for (int i = 0; i < n; ++i) {
    CAPTURE(i);
    CHECK(cem.mean()(i) == doctest::Approx(m2(i)).epsilon(1e-12));
    CHECK(cem.deviation()(i) == doctest::Approx(s2(i)).epsilon(1e-12));
  }
  CHECK(plan(0) == cem.mean()(0));
  CHECK(plan(1) == cem.mean()(1));
}

TEST_CASE("cem: bad parameters are refused with their name") {
  using Cem = loca::CemPlanner<float, 2>;
  CHECK_THROWS_WITH(Cem(loca::CemParams{0, 1, 10, 1, false}),
                    doctest::Contains("CemParams: horizon must lie in [1, 1000], got 0"));
  CHECK_THROWS_WITH(Cem(loca::CemParams{5, 1, 10, 11, false}),
                    doctest::Contains("CemParams: top must lie in [1, 10], got 11"));
  loca::PlaNetParams p;
  p.kl_scale = -1;
  CHECK_THROWS_WITH(TinyPlaNet(loca::Rng(1), p), doctest::Contains("PlaNetParams: kl_scale must lie in [0, 1000], got -1"));
}

namespace {
/// Runs a tiny PlaNet through 3 phases of 60 decisions (6 episodes) each, calling f(exp) after
/// every step.
template <class F>
void run_phases(loca::ReplayMode mode, int seed_episodes, F&& f) {
  auto p = tiny_params();
  p.replay = mode;
  p.seed_episodes = seed_episodes;
  loca::Schedule s;
  s.phases = loca::loca_phases(600, 600, 600);
  s.eval_interval = 600;
  s.eval_episodes = 1;
  loca::Experiment exp(ShortEnv(), TinyPlaNet(loca::Rng(2), p), s, 1, 0);
  while (!exp.done()) {
    exp.step();
    f(exp);
  }
}
bool in_zone(const std::array<float, 10>& features) {  // 15 x (T1 - finger) at 6 and 7
  return std::hypot(features[6] / 15.0, features[7] / 15.0) <= ShortEnv::zone_radius + 1e-6;
}
}  // namespace

TEST_CASE("planet replay: reset refills with exactly 50 random episodes from the new phase; keep keeps") {
  int boundaries = 0;
  run_phases(loca::ReplayMode::reset, 50, [&](auto& exp) {
    const auto& agent = exp.agent();
    if (exp.steps() == 600 || exp.steps() == 1200) {  // the step that closed a phase: buffer cleared
      ++boundaries;
      CHECK(agent.replay().episodes.empty());
      CHECK(agent.random_episodes_left() == 50);
    }
    if (exp.steps() == 600 + 500) {  // 50 episodes of 10 decisions into phase 2
      CHECK(agent.random_episodes_left() == 0);
      REQUIRE(agent.replay().episodes.size() == 50);
      int inside = 0;
      for (const auto& e : agent.replay().episodes) inside += in_zone(e.observations.front()) ? 1 : 0;
      CHECK(inside == 50);  // all from phase 2's starts, in the T1-zone
    }
    if (exp.steps() == 600 + 490) CHECK(agent.random_episodes_left() == 1);
  });
  CHECK(boundaries == 2);
  run_phases(loca::ReplayMode::keep, 50, [&](auto& exp) {
    if (exp.steps() == 600) {
      CHECK(exp.agent().replay().episodes.size() == 60);
      CHECK(exp.agent().random_episodes_left() == 0);
    }
    if (exp.steps() == 1800) CHECK(exp.agent().replay().episodes.size() == 180);
  });
}

namespace {
using PixelDreamer = loca::DreamerV2<loca::DreamerV2PixelConfig, loca::ReacherLoCA<bench::Pixels>>;
using Diff = PixelDreamer::Stored;
constexpr std::size_t frame_bytes = sizeof(loca::ReacherLoCA<bench::Pixels>::Frame);
struct ForgedReplay {  // one episode as EpisodeReplay stores it, with counts of our choosing
  std::uint64_t episodes = 1;
  std::uint32_t tag = Diff::archive_tag;
  std::uint64_t frames = 0, diff_bytes = 0, actions = 0, rewards = 0;
  template <class Ar>
  void io(Ar& ar) {
    ar(episodes, tag, frames, diff_bytes, actions, rewards);
  }
};
std::vector<std::uint8_t> decoded(const Diff& d, const std::vector<std::uint8_t>& reference) {
  std::vector<std::uint8_t> f(reference.size());
  d.decode(reference.data(), f.data());
  return f;
}
}  // namespace

TEST_CASE("pixel replay: a frame is stored as its exact differences from the scene without the arm, 20 times smaller or more") {
  using Env = loca::ReacherLoCA<bench::Pixels>;
  static_assert(std::is_same_v<Diff, loca::FrameDiff<frame_bytes>>);
  // The frames of an episode of random actions, recorded as DreamerV2 records them.
  Env env;
  loca::Rng rng(4);
  std::vector<Env::Observation> observations{env.reset(loca::Start::phase1, rng)};
  std::vector<Env::Action> actions;
  std::vector<double> rewards;
  for (int k = 0; k < Env::decisions_per_episode; ++k) {
    actions.emplace_back(rng.uniform(-1, 1), rng.uniform(-1, 1));
    auto r = env.step(actions.back(), rng);
    observations.push_back(r.observation);
    rewards.push_back(r.reward);
  }
  PixelDreamer agent(loca::Rng(1), loca::dreamerv2_cpu_params(loca::ReplayMode::keep));
  agent.remember(observations, actions, rewards);
  const auto& stored = agent.replay().episodes.at(0).observations;
  REQUIRE(stored.size() == observations.size());
  const auto& ref = PixelDreamer::Coding::reference();
  const loca::reacher::Renderer<64> renderer;  // the reference is the renderer's static layers
  CHECK(std::memcmp(ref.data(), renderer.background().pixels, frame_bytes) == 0);
  std::size_t bytes = 0;
  for (std::size_t t = 0; t < stored.size(); ++t) {
    Env::Frame f{};
    stored[t].decode(ref.data(), f.data());
    CAPTURE(t);
    CHECK(f == observations[t]);
    CHECK(!stored[t].data.empty());  // the arm is in every frame
    bytes += stored[t].data.size();
  }
  CHECK(bytes * 20 < stored.size() * frame_bytes);
  // Frames unlike the reference: the same, alike but at the first or last byte, unlike
  // everywhere, every other byte unlike, random bytes.
  const std::vector<std::uint8_t> reference(ref.begin(), ref.end());
  CHECK(Diff::encode(reference.data(), reference.data()).data.empty());
  std::vector<std::vector<std::uint8_t>> frames(5, reference);
  frames[0][0] ^= 1;
  frames[1][frame_bytes - 1] ^= 0x80;
  for (auto& b : frames[2]) b = static_cast<std::uint8_t>(~b);
  for (std::size_t i = 0; i < frame_bytes; i += 2) frames[3][i] ^= 7;
  for (auto& b : frames[4]) b = static_cast<std::uint8_t>(rng.next() & 0xFF);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    CAPTURE(i);
    const Diff d = Diff::encode(frames[i].data(), reference.data());
    CHECK(decoded(d, reference) == frames[i]);
    CHECK(d.data.size() <= frame_bytes * 3 / 2 + 4);
  }
  CHECK(Diff::encode(frames[0].data(), reference.data()).data == std::vector<std::uint8_t>{0, 1, frames[0][0]});
  CHECK(Diff::encode(frames[1].data(), reference.data()).data ==
        std::vector<std::uint8_t>{0xFF, 0x5F, 1, frames[1][frame_bytes - 1]});  // 12,287 as a varint, then 1
  CHECK(Diff::encode(frames[2].data(), reference.data()).data.size() == frame_bytes + 3);  // 0, then 12,288 in 2 bytes
  // Saved and loaded, the buffer is the same.
  std::stringstream state;
  loca::save_state(state, agent.replay(), "replay");
  PixelDreamer::Replay loaded;
  loca::load_state(state, loaded, "replay");
  REQUIRE(loaded.episodes.size() == 1);
  CHECK(loaded.episodes[0].observations == stored);
  CHECK(loaded.episodes[0].rewards == agent.replay().episodes[0].rewards);
}

TEST_CASE("pixel replay: a corrupt frame record, or a state whose buffer holds whole frames, is refused") {
  const std::vector<std::uint8_t> reference(frame_bytes, 0);
  std::vector<std::uint8_t> out(frame_bytes);
  const auto refused = [&](std::vector<std::uint8_t> data) {
    Diff d;
    d.data = std::move(data);
    CHECK_THROWS_WITH_AS(d.decode(reference.data(), out.data()), doctest::Contains("corrupt frame record"), loca::Error);
    CHECK_THROWS_WITH_AS(d.decode(nullptr, nullptr), doctest::Contains("corrupt frame record"), loca::Error);
  };
  refused({0x80});                    // a varint that does not end
  refused({0, 5, 1, 2});              // 5 bytes announced, 2 there
  refused({0x80, 0x60, 1, 9});        // a skip to byte 12,288, past the frame
  refused({0xFF, 0x5F, 2, 9, 9});     // 2 bytes from the last one
  refused({0x80, 0x80, 0x80, 0x80, 0x01, 1, 9});  // a varint of 5 bytes
  Diff last;
  last.data = {0xFF, 0x5F, 1, 9};  // the last byte alone is fine
  last.decode(reference.data(), out.data());
  CHECK(out[frame_bytes - 1] == 9);
  // A corrupt record in a state file is refused when the state loads, not when a batch samples it.
  PixelDreamer::Replay replay;
  replay.episodes.resize(1);
  replay.episodes[0].observations.resize(1);
  replay.episodes[0].observations[0].data = {0, 5, 1, 2};
  replay.episodes[0].actions = {0, 0};
  replay.episodes[0].rewards = {0};
  std::stringstream bad;
  loca::save_state(bad, replay, "replay");
  PixelDreamer::Replay loaded;
  CHECK_THROWS_WITH_AS(loca::load_state(bad, loaded, "replay"), doctest::Contains("corrupt frame record"), loca::Error);
  // Forged buffers: an episode of 2^39 frames (refused before anything is allocated), and one
  // whose actions and rewards do not match its frames.
  std::stringstream huge, mismatched;
  ForgedReplay forged;
  forged.frames = std::uint64_t{1} << 39;
  loca::save_state(huge, forged, "replay");
  CHECK_THROWS_WITH_AS(loca::load_state(huge, loaded, "replay"), doctest::Contains("ended early"), loca::Error);
  forged.frames = 1;
  loca::save_state(mismatched, forged, "replay");
  CHECK_THROWS_WITH_AS(loca::load_state(mismatched, loaded, "replay"), doctest::Contains("do not match its steps"),
                       loca::Error);
  // A buffer of whole frames (as loca.hpp stored them before FrameDiff) is refused by name.
  loca::EpisodeReplay<loca::ReacherLoCA<bench::Pixels>::Frame, 2> whole;
  whole.episodes.resize(1);
  whole.episodes[0].observations.resize(1);
  whole.episodes[0].actions = {0, 0};
  whole.episodes[0].rewards = {0};
  std::stringstream old;
  loca::save_state(old, whole, "replay");
  CHECK_THROWS_WITH_AS(loca::load_state(old, loaded, "replay"), doctest::Contains("holds whole frames"), loca::Error);
}

TEST_CASE("planet: random episodes act uniformly, then the planner acts; the model trains per episode") {
  run_phases(loca::ReplayMode::keep, 3, [&](auto& exp) {
    const auto& agent = exp.agent();
    if (exp.steps() == 29) CHECK(agent.updates() == 0);   // two random episodes stored, no update
    if (exp.steps() == 30) CHECK(agent.updates() == 1);   // the third seeds the buffer: first update
    if (exp.steps() == 40) CHECK(agent.updates() == 2);
  });
}

TEST_CASE("planet: with an action repeat of 3 each action is held 3 decisions and a model step sums their rewards") {
  auto p = tiny_params();
  p.action_repeat = 3;
  p.seed_episodes = 1;
  p.length = 4;  // episodes of 10 decisions are 5 model steps
  TinyPlaNet agent(loca::Rng(2), p);
  ShortEnv env;
  loca::Rng er(1), ar(2);
  for (int episode = 0; episode < 2; ++episode) {  // random, then planned
    CAPTURE(episode);
    auto o = env.reset(loca::Start::phase2, er);  // in the T1-zone: rewards come
    agent.begin_episode(o, ar);
    std::vector<Eigen::Vector2d> actions;
    double ret = 0;
    for (int k = 0; k < ShortEnv::decisions_per_episode; ++k) {
      actions.push_back(agent.act(o, ar));
      auto r = env.step(actions.back(), er);
      ret += r.reward;
      agent.observe({o, actions.back(), r.reward, r.observation, false, r.truncated}, ar);
      o = r.observation;
    }
    for (int k = 0; k < ShortEnv::decisions_per_episode; ++k) CHECK(actions[static_cast<std::size_t>(k)] == actions[static_cast<std::size_t>(k - k % 3)]);
    CHECK(actions[0] != actions[3]);
    const auto& e = agent.replay().episodes.back();
    REQUIRE(e.steps() == 1 + 4);  // the start, then blocks of 3, 3, 3 and the last decision
    double stored = 0;
    for (float r : e.rewards) stored += r;
    CHECK(stored == doctest::Approx(ret));
    CHECK(ret > 0);
    CHECK(e.actions[3 * 2] == static_cast<float>(actions[6](0)));  // step 3 holds the third block's action
  }
}

TEST_CASE("planet: a killed and resumed experiment gives byte-identical curves") {
  for (const auto mode : {loca::ReplayMode::keep, loca::ReplayMode::reset}) {
    CAPTURE(loca::to_string(mode));
    auto p = tiny_params();
    p.seed_episodes = 3;
    p.updates_per_episode = 3;
    p.replay = mode;
    loca::Schedule s;
    s.phases = loca::loca_phases(100, 60, 60);
    s.eval_interval = 40;
    s.eval_episodes = 2;
    using Exp = loca::Experiment<ShortEnv, TinyPlaNet>;
    Exp whole(ShortEnv(), TinyPlaNet(loca::Rng(2), p), s, 4, 1);
    whole.run();
    for (const std::int64_t cut : {55, 103, 165}) {  // mid-episode while planning; after a phase change; phase 3
      CAPTURE(cut);
      Exp first(ShortEnv(), TinyPlaNet(loca::Rng(2), p), s, 4, 1);
      first.run(cut);
      std::stringstream state;
      loca::save_state(state, first, "planet test");
      Exp resumed(ShortEnv(), TinyPlaNet(loca::Rng(99), p), s, 4, 1);
      loca::load_state(state, resumed, "planet test");
      resumed.run();
      REQUIRE(resumed.evaluations().size() == whole.evaluations().size());
      for (std::size_t i = 0; i < whole.evaluations().size(); ++i)
        CHECK(resumed.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
      CHECK(resumed.agent().model().parameters().parameters() == whole.agent().model().parameters().parameters());
      // The same actions were taken after the cut (the planner's warm start was restored too).
      const auto& a = whole.agent().replay().episodes;
      const auto& b = resumed.agent().replay().episodes;
      REQUIRE(a.size() == b.size());
      for (std::size_t e = 0; e < a.size(); ++e) CHECK(a[e].actions == b[e].actions);
    }
  }
}

TEST_CASE("planet: a kept run's state at phase 1's end, given to a reset agent by repeat_phase_start, is the reset run") {
  auto p = tiny_params();
  p.seed_episodes = 3;
  p.updates_per_episode = 3;
  loca::Schedule s;
  s.phases = loca::loca_phases(100, 60, 60);
  s.eval_interval = 40;
  s.eval_episodes = 2;
  using Exp = loca::Experiment<ShortEnv, TinyPlaNet>;
  auto keep = p, reset = p;
  keep.replay = loca::ReplayMode::keep;
  reset.replay = loca::ReplayMode::reset;
  Exp whole(ShortEnv(), TinyPlaNet(loca::Rng(2), reset), s, 4, 1);
  whole.run();
  Exp kept(ShortEnv(), TinyPlaNet(loca::Rng(2), keep), s, 4, 1);
  kept.run(100);  // phase 1's last step: phase 2 has begun, with nothing for a kept replay to do
  REQUIRE(kept.phase() == 2);
  std::stringstream state;
  loca::save_state(state, kept, "planet test");
  Exp shared(ShortEnv(), TinyPlaNet(loca::Rng(99), reset), s, 4, 1);
  loca::load_state(state, shared, "planet test");
  CHECK(shared.agent().replay().episodes.size() == 10);  // the kept run's phase-1 episodes
  shared.repeat_phase_start();
  CHECK(shared.agent().replay().episodes.empty());  // what the reset run did at step 100
  CHECK(shared.agent().random_episodes_left() == 3);
  shared.run();
  REQUIRE(shared.evaluations().size() == whole.evaluations().size());
  for (std::size_t i = 0; i < whole.evaluations().size(); ++i) {
    CAPTURE(i);
    CHECK(shared.evaluations()[i].step == whole.evaluations()[i].step);
    CHECK(shared.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
  }
  CHECK(shared.agent().model().parameters().parameters() == whole.agent().model().parameters().parameters());
  // Only at a phase's first step, from phase 2 on.
  Exp early(ShortEnv(), TinyPlaNet(loca::Rng(2), reset), s, 4, 1);
  CHECK_THROWS_WITH_AS(early.repeat_phase_start(), doctest::Contains("not at the first step of phase 2 or later"), loca::Error);
  early.run(101);
  CHECK_THROWS_WITH_AS(early.repeat_phase_start(), doctest::Contains("at step 101"), loca::Error);
}

TEST_CASE("planet: a kept run saved at phase 1's end and given a longer phase 1 is the longer schedule's run") {
  // Phase 1 of 80 decisions (8 episodes of 10) ends on an evaluation (every 40) and an episode's
  // end; lengthened to 120 from its state at step 80, where phase 2 has begun and taken no step.
  auto p = tiny_params();
  p.seed_episodes = 3;
  p.updates_per_episode = 3;
  p.replay = loca::ReplayMode::keep;
  loca::Schedule s, longer;
  s.phases = loca::loca_phases(80, 40, 40);
  longer.phases = loca::loca_phases(120, 40, 40);
  s.eval_interval = longer.eval_interval = 40;
  s.eval_episodes = longer.eval_episodes = 2;
  using Exp = loca::Experiment<ShortEnv, TinyPlaNet>;
  const auto bytes = [](const Exp& e) {
    std::stringstream out;
    loca::save_state(out, e, "planet test");
    return out.str();
  };
  Exp whole(ShortEnv(), TinyPlaNet(loca::Rng(2), p), longer, 4, 1);
  Exp ended(ShortEnv(), TinyPlaNet(loca::Rng(2), p), s, 4, 1);
  REQUIRE(ended.run(80) == 80);
  REQUIRE(ended.phase() == 2);
  REQUIRE(ended.env().task() == loca::Task::B);
  std::stringstream state(bytes(ended));
  Exp later(ShortEnv(), TinyPlaNet(loca::Rng(99), p), s, 4, 1);
  loca::load_state(state, later, "planet test");
  later.reschedule(longer);
  CHECK(later.phase() == 1);
  CHECK(later.env().task() == loca::Task::A);
  CHECK(later.total_steps() == 200);
  whole.run(80);
  CHECK(bytes(later) == bytes(whole));  // the whole run, at the same step
  later.run();
  whole.run();
  REQUIRE(later.evaluations().size() == whole.evaluations().size());
  for (std::size_t i = 0; i < whole.evaluations().size(); ++i) {
    CAPTURE(i);
    CHECK(later.evaluations()[i].step == whole.evaluations()[i].step);
    CHECK(later.evaluations()[i].phase == whole.evaluations()[i].phase);
    CHECK(later.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
  }
  CHECK(bytes(later) == bytes(whole));
}

TEST_CASE("planet: an ended phase that a longer schedule's run would not have ended there is not lengthened") {
  auto p = tiny_params();
  p.seed_episodes = 3;
  p.updates_per_episode = 1;
  using Exp = loca::Experiment<ShortEnv, TinyPlaNet>;
  const auto at_phase_2 = [&](loca::ReplayMode mode, std::int64_t phase1, int interval) {
    auto q = p;
    q.replay = mode;
    loca::Schedule s;
    s.phases = loca::loca_phases(phase1, 40, 40);
    s.eval_interval = interval;
    s.eval_episodes = 1;
    Exp e(ShortEnv(), TinyPlaNet(loca::Rng(2), q), s, 4, 1);
    REQUIRE(e.run(phase1) == phase1);
    REQUIRE(e.phase() == 2);
    return e;
  };
  const auto longer = [](const Exp& e, std::int64_t phase1) {
    loca::Schedule s = e.schedule();
    s.phases[0].steps = phase1;
    return s;
  };
  const auto refused = [&](Exp& e, const loca::Schedule& s, const char* why) {
    const std::int64_t step = e.steps(), total = e.total_steps();
    CHECK_THROWS_WITH_AS(e.reschedule(s), doctest::Contains(why), loca::Error);
    CHECK(e.phase() == 2);  // unchanged
    CHECK(e.env().task() == loca::Task::B);
    CHECK(e.total_steps() == total);
    CHECK(e.steps() == step);
  };
  {  // a reset replay cleared its buffer when phase 2 began
    Exp e = at_phase_2(loca::ReplayMode::reset, 80, 40);
    refused(e, longer(e, 120), "the agent changed when phase 2 began (a reset replay)");
  }
  {  // phase 1 ended at step 90, between evaluations at 80 and 120
    Exp e = at_phase_2(loca::ReplayMode::keep, 90, 40);
    refused(e, longer(e, 120), "fell on an evaluation (every 40 steps)");
  }
  {  // phase 1 ended at step 85, halfway through an episode
    Exp e = at_phase_2(loca::ReplayMode::keep, 85, 5);
    refused(e, longer(e, 120), "its last episode was cut there");
  }
  {
    Exp e = at_phase_2(loca::ReplayMode::keep, 80, 40);
    refused(e, longer(e, 40), "lengthened, not shortened");
    REQUIRE(e.run(1) == 1);  // phase 2 has taken a step
    refused(e, longer(e, 120), "phase 1 has ended; its length cannot change");
  }
}

TEST_CASE("phase-1 board: a reset run waits for its keep run's word, the first word stands, a failure ends every wait") {
  driver::detail::PhaseOneBoard board(3);
  board.settle(0, true);
  board.settle(0, false);  // too late: the first word stands
  CHECK(board.wait(0));
  std::atomic<int> answer{-1};
  std::thread waiter([&] { answer = board.wait(1) ? 1 : 0; });
  board.settle(1, false);
  waiter.join();
  CHECK(answer.load() == 0);
  // A job failed before run 2's keep run said anything (it may never start): the wait rethrows
  // that failure, in every thread that waits.
  std::string seen[2];
  std::thread a([&] {
    try {
      board.wait(2);
    } catch (const std::runtime_error& e) {
      seen[0] = e.what();
    }
  });
  std::thread b([&] {
    try {
      board.wait(2);
    } catch (const std::runtime_error& e) {
      seen[1] = e.what();
    }
  });
  board.abort(std::make_exception_ptr(std::runtime_error("planet-keep run 1, training step 7: diverged")));
  board.abort(std::make_exception_ptr(std::runtime_error("a later failure")));
  a.join();
  b.join();
  CHECK(seen[0] == "planet-keep run 1, training step 7: diverged");
  CHECK(seen[1] == seen[0]);
  CHECK(board.wait(0));  // a run that has said keeps its word
}

TEST_CASE("planet: an absurd step size diverges with an error naming the update and the loss term") {
  auto p = tiny_params();
  p.seed_episodes = 2;
  p.updates_per_episode = 20;
  p.learning_rate = 1e6;
  loca::Schedule s;
  s.phases = {{loca::Task::A, loca::Start::phase1, 200}};
  s.eval_interval = 1000;
  s.eval_episodes = 1;
  s.evaluate_at_start = false;
  loca::Experiment exp(ShortEnv(), TinyPlaNet(loca::Rng(2), p), s, 1, 0);
  std::string message;
  try {
    exp.run();
  } catch (const loca::Error& e) {
    message = e.what();
  }
  CHECK(message.find("PlaNet: non-finite") != std::string::npos);
  CHECK(message.find("at world-model update") != std::string::npos);
  // A loss that overflows names its term and the values of all three.
  auto q = tiny_params();
  q.seed_episodes = 1;
  q.updates_per_episode = 0;
  TinyPlaNet agent(loca::Rng(2), q);
  ShortEnv env;
  loca::Rng er(1), ar(2);
  auto o = env.reset(loca::Start::phase1, er);
  agent.begin_episode(o, ar);
  for (int k = 0; k < ShortEnv::decisions_per_episode; ++k) {
    const auto a = agent.act(o, ar);
    auto r = env.step(a, er);
    agent.observe({o, a, 1e30, r.observation, false, r.truncated}, ar);  // a reward whose square overflows float
    o = r.observation;
  }
  CHECK_THROWS_WITH(agent.train(1, ar), doctest::Contains("PlaNet: non-finite reward loss at world-model update 1 (loss: observation"));
}

TEST_CASE("rssm: trained on ReacherLoCA it predicts the next observation and reward better than a constant") {
  using Env = loca::ReacherLoCA<>;
  using Agent = loca::PlaNet<TinyFloat, Env>;
  // 40 random episodes of task A to train on, 5 more to test on.
  Env env;
  env.set_task(loca::Task::A);
  loca::Rng er(1), ar(2);
  auto p = tiny_params();
  p.batch = 16;
  p.length = 20;
  p.seed_episodes = 1000;  // stays random: this test drives the updates itself
  Agent agent(loca::Rng(3), p);
  std::vector<typename Agent::Replay::Episode> test;
  bench::run_episodes(agent, env, 45, er, ar);
  loca::Rng tr(4);
  agent.train(2000, tr);
  // One-step predictions on the last 5 episodes (not all were trained on, but the model is small).
  auto& model = agent.model();
  nn::Tape<float> t;
  double obs_err = 0, obs_const = 0, rew_err = 0, rew_const = 0;
  Eigen::VectorXd mean_obs = Eigen::VectorXd::Zero(10);
  double mean_rew = 0;
  long n = 0;
  const auto& eps = agent.replay().episodes;
  for (std::size_t e = 0; e + 5 < eps.size(); ++e)
    for (std::size_t k = 1; k < eps[e].steps(); ++k, ++n) {
      for (int i = 0; i < 10; ++i) mean_obs(i) += eps[e].observations[k][static_cast<std::size_t>(i)];
      mean_rew += eps[e].rewards[k];
    }
  mean_obs /= static_cast<double>(n);
  mean_rew /= static_cast<double>(n);
  for (std::size_t e = eps.size() - 5; e < eps.size(); ++e) {
    Eigen::VectorXf h = Eigen::VectorXf::Zero(TinyFloat::deterministic), z = Eigen::VectorXf::Zero(TinyFloat::stochastic);
    loca::Rng br(5);
    for (std::size_t k = 0; k + 1 < eps[e].steps(); ++k) {
      Eigen::VectorXf x(10), a(2), next(10);
      for (int i = 0; i < 10; ++i) x(i) = eps[e].observations[k][static_cast<std::size_t>(i)];
      for (int i = 0; i < 10; ++i) next(i) = eps[e].observations[k + 1][static_cast<std::size_t>(i)];
      for (int i = 0; i < 2; ++i) a(i) = eps[e].actions[2 * k + static_cast<std::size_t>(i)];
      Eigen::VectorXf prev(2);
      for (int i = 0; i < 2; ++i) prev(i) = k == 0 ? 0.0f : eps[e].actions[2 * k - 2 + static_cast<std::size_t>(i)];
      model.update_belief(t, h, z, prev, x, br);
      // The prior's mean one step ahead, decoded.
      t.clear();
      const nn::Var hn = model.transition(t, t.constant(h), t.constant(z), t.constant(a));
      const auto prior = model.prior(t, hn);
      const nn::Var hz = t.concat_rows(hn, prior.first);
      const Eigen::VectorXf o_hat = t.value(model.decode(t, hz)).col(0);
      const float r_hat = t.value(model.predict_reward(t, hz))(0, 0);
      const double r = eps[e].rewards[k + 1];
      obs_err += (o_hat - next).cast<double>().squaredNorm();
      obs_const += (mean_obs - next.cast<double>()).squaredNorm();
      rew_err += (r_hat - r) * (r_hat - r);
      rew_const += (mean_rew - r) * (mean_rew - r);
    }
  }
  MESSAGE("observation error " << obs_err / obs_const << " of the constant's; reward " << rew_err / rew_const);
  CHECK(rew_const > 0.0);  // the test episodes do pass through a target
  CHECK(obs_err < 0.2 * obs_const);  // measured: 0.10
  CHECK(rew_err < 0.4 * rew_const);  // measured: 0.21
}

TEST_CASE("planet: the evaluation policy does not change the agent and repeats itself for one generator") {
  auto p = tiny_params();
  p.seed_episodes = 2;
  loca::Schedule s;
  s.phases = {{loca::Task::A, loca::Start::phase1, 40}};
  s.eval_interval = 1000;
  s.eval_episodes = 1;
  s.evaluate_at_start = false;
  loca::Experiment exp(ShortEnv(), TinyPlaNet(loca::Rng(2), p), s, 1, 0);
  exp.run();
  const Eigen::VectorXf before = exp.agent().model().parameters().parameters();
  ShortEnv env;
  loca::Rng r1(3), r2(3);
  auto pol = exp.agent().evaluation_policy();
  const double g1 = loca::evaluate_policy(env, pol, loca::Start::evaluation, 3, r1);
  const double g2 = loca::evaluate_policy(env, pol, loca::Start::evaluation, 3, r2);
  CHECK(g1 == g2);
  CHECK(exp.agent().model().parameters().parameters() == before);
}

TEST_CASE("the CPU and pixel schedules keep the paper's proportions of phases 2 and 3 to phase 1, or longer") {
  const std::pair<loca::Schedule, loca::Schedule> pairs[] = {{loca::planet_cpu_schedule(), loca::planet_schedule()},
                                                             {loca::dreamerv2_cpu_schedule(), loca::dreamerv2_schedule()},
                                                             {loca::dreamerv2_pixel_schedule(), loca::dreamerv2_schedule()},
                                                             {loca::planet_pixel_schedule(), loca::planet_schedule()}};
  for (const auto& [cpu, paper] : pairs) {
    REQUIRE(cpu.phases.size() == 3);
    for (std::size_t k = 1; k < 3; ++k) {
      CAPTURE(k);
      CHECK(cpu.phases[k].steps * paper.phases[0].steps >= paper.phases[k].steps * cpu.phases[0].steps);
      CHECK(cpu.phases[k].steps % cpu.eval_interval == 0);
    }
  }
  // The pixel schedule is the CPU one with a longer phase 1 (and phases 2 and 3 to match).
  const loca::Schedule cpu = loca::dreamerv2_cpu_schedule(), pixels = loca::dreamerv2_pixel_schedule();
  CHECK(pixels.phases[0].steps == 250000);
  CHECK(pixels.phases[0].steps * cpu.phases[1].steps == pixels.phases[1].steps * cpu.phases[0].steps);
  CHECK(pixels.eval_interval == cpu.eval_interval);
  CHECK(pixels.eval_episodes == cpu.eval_episodes);
  // PlaNet's: phase 1 of 350,000, phases 2 and 3 the fewest whole evaluation intervals at 125 : 150.
  const loca::Schedule planet = loca::planet_pixel_schedule(), planet_cpu = loca::planet_cpu_schedule();
  CHECK(planet.phases[0].steps == 350000);
  for (std::size_t k = 1; k < 3; ++k) CHECK((planet.phases[k].steps - planet.eval_interval) * 150 < 125 * planet.phases[0].steps);
  CHECK(planet.eval_interval == planet_cpu.eval_interval);
  CHECK(planet.eval_episodes == planet_cpu.eval_episodes);
  CHECK(planet.evaluate_at_start == planet_cpu.evaluate_at_start);
}

TEST_CASE("planet study: a run resumed from its last checkpoint ends with the same curves") {
  driver::ReacherStudy st;
  st.runs = 1;
  for (auto& q : st.planet) {
    q.seed_episodes = 2;
    q.updates_per_episode = 2;
    q.cem = {3, 2, 10, 2, true};
  }
  st.schedule.phases = loca::loca_phases(1100, 300, 300);
  st.schedule.eval_interval = 550;
  st.schedule.eval_episodes = 1;
  const std::string path = std::filesystem::temp_directory_path().string() + "/loca_planet_resume_test.state";
  std::filesystem::remove(path);
  std::atomic<std::int64_t> steps{0};
  const auto whole = driver::run_planet(st, loca::ReplayMode::reset, 0, steps);
  driver::RunControl c;
  c.checkpoint_path = path;
  c.checkpoint_every = 400;  // the last one at decision 1600, mid-episode in phase 3
  c.checkpoint_kind = "planet resume test";
  driver::run_planet(st, loca::ReplayMode::reset, 0, steps, c);
  REQUIRE(std::filesystem::exists(path));
  c.resume = true;
  std::atomic<std::int64_t> resumed{0};
  c.resumed_steps = &resumed;
  const auto again = driver::run_planet(st, loca::ReplayMode::reset, 0, steps, c);
  CHECK(resumed.load() == 1600);
  REQUIRE(again.evaluations.size() == whole.evaluations.size());
  for (std::size_t i = 0; i < whole.evaluations.size(); ++i) {
    CHECK(again.evaluations[i].step == whole.evaluations[i].step);
    CHECK(again.evaluations[i].mean_return == whole.evaluations[i].mean_return);
  }
  // Stopped right after a checkpoint at the end of phase 1, before that phase's probe: the
  // resumed run takes it, and its probes are the uninterrupted run's.
  std::filesystem::remove(path);
  std::filesystem::remove(path + ".probes");
  c.resume = false;
  c.checkpoint_every = 1100;  // the only checkpoint before the end: decision 1100, phase 1's end
  driver::run_planet(st, loca::ReplayMode::reset, 0, steps, c);  // saves at 1100 (and the final state is not kept)
  REQUIRE(std::filesystem::exists(path));
  c.resume = true;
  const auto at_end = driver::run_planet(st, loca::ReplayMode::reset, 0, steps, c);
  REQUIRE(at_end.probes.size() == whole.probes.size());
  for (std::size_t i = 0; i < whole.probes.size(); ++i) {
    CAPTURE(i);
    CHECK(at_end.probes[i].phase == whole.probes[i].phase);
    CHECK(at_end.probes[i].step == whole.probes[i].step);
    CHECK(at_end.probes[i].t2 == whole.probes[i].t2);
  }
  std::filesystem::remove(path);
  std::filesystem::remove(path + ".probes");
}

TEST_CASE("behaviour probe: the oracle's episodes replay its plans; a still actor, a constant critic, a buffer on T2") {
  using Env = loca::ReacherLoCA<>;
  using Agent = loca::DreamerV2<loca::DreamerV2CpuConfig, Env>;
  loca::DreamerV2Params params;
  params.seed_episodes = 1;
  params.pretrain = 0;
  Agent agent(loca::Rng(3), params);
  // All actor parameters zero: mean 0 (no torque) and standard deviation 2 sigmoid(0) + 0.1. The
  // critic's parameters zero but its output bias (the last parameter): the value 7 everywhere.
  agent.actor_parameters().parameters().setZero();
  auto& critic = agent.critic_parameters().parameters();
  critic.setZero();
  critic(critic.size() - 1) = 7.0f;
  // One buffered episode at rest on T2's centre (zero actions; the buffer's single seed episode).
  Env env;
  env.set_task(loca::Task::B);
  const auto at_t2 = driver::reacher_rest_pose(env, loca::reacher::target_t2());
  REQUIRE(at_t2.has_value());
  loca::Rng rng(5);
  auto o = env.reset_to(*at_t2);
  agent.begin_episode(o, rng);
  for (int k = 0; k < Env::decisions_per_episode; ++k) {
    const auto r = env.step(Env::Action::Zero(), rng);
    agent.observe({o, Env::Action::Zero(), r.reward, r.observation, false, r.truncated}, rng);
    o = r.observation;
  }
  REQUIRE(agent.replay().episodes.size() == 1);
  const int starts = 6;
  const driver::BehaviourProbe b = driver::behaviour_probe<Env>(agent, loca::Task::B, starts, 11);
  CHECK(b.starts == starts);
  CHECK(b.stays_t2 == 1.0);  // no torque at rest: the arm stays on T2 the whole episode
  CHECK(b.sd == doctest::Approx(1.1).epsilon(1e-6));
  CHECK(b.saturated == 0.0);
  CHECK(b.value_start == doctest::Approx(7.0));
  CHECK(b.value_t1 == doctest::Approx(7.0));
  CHECK(b.value_t2 == doctest::Approx(7.0));
  CHECK(b.replay_t1 == 0.0);
  CHECK(b.replay_t2 == 1.0);
  // The same starts: the actor, still, earns what each start pays at rest; the oracle's episodes
  // earn what its planner's own rollouts found.
  loca::Rng start_rng(11);
  double oracle = 0, still = 0, still_t1 = 0, still_t2 = 0;
  loca::reacher::OracleParams op;
  op.openings = 0;
  for (int i = 0; i < starts; ++i) {
    const auto s = env.sample_start(loca::Start::evaluation, start_rng);
    oracle += loca::reacher::oracle_plan(env, s, loca::Task::B, op).expected_return;
    still += Env::step_reward(loca::Task::B, loca::reacher::finger(s)) * Env::episode_steps;
    still_t1 += (loca::reacher::finger(s) - loca::reacher::target_t1()).norm() <= Env::reward_radius ? 1 : 0;
    still_t2 += (loca::reacher::finger(s) - loca::reacher::target_t2()).norm() <= Env::reward_radius ? 1 : 0;
  }
  CHECK(b.oracle_return == doctest::Approx(oracle / starts));
  CHECK(b.oracle_return > 1500.0);  // from these starts the oracle reaches T2 (2 per physics step)
  CHECK(b.oracle_t2 == 1.0);
  CHECK(b.actor_return == doctest::Approx(still / starts));
  CHECK(b.actor_t2 == doctest::Approx(still_t2 / starts));
  CHECK(b.actor_t1 == doctest::Approx(still_t1 / starts));
  // Discounted by gamma per decision: a still arm's return is its first decision's times the
  // geometric sum.
  const double gamma = agent.params().discount, geometric = (1 - std::pow(gamma, Env::decisions_per_episode)) / (1 - gamma);
  CHECK(b.true_actor == doctest::Approx(still / Env::decisions_per_episode * geometric / starts));
  CHECK(b.true_oracle > b.true_actor);
  // The reward model's return of the actor's episode, from one start, against the belief filtered
  // here step by step (the same draws: the start from Rng(seed), the belief's from Rng(seed + 1)):
  // decision k's prediction is read after its observation.
  const driver::BehaviourProbe one = driver::behaviour_probe<Env>(agent, loca::Task::B, 1, 21);
  loca::Rng first(21), belief_rng(22);
  auto ep = env.reset_to(env.sample_start(loca::Start::evaluation, first));
  loca::nn::Tape<float> tape;
  Agent::Vec h = Agent::Vec::Zero(Agent::Model::H), z = Agent::Vec::Zero(Agent::Model::Z), a = Agent::Vec::Zero(2), x(Agent::inputs);
  Agent::features(ep, x);
  agent.model().update_belief(tape, h, z, a, x, belief_rng);
  double model = 0, truth = 0, w = 1;
  for (int k = 0; k < Env::decisions_per_episode; ++k) {
    const auto r = env.step(Env::Action::Zero(), belief_rng);  // the still actor: tanh(0)
    Agent::features(r.observation, x);
    agent.model().update_belief(tape, h, z, a, x, belief_rng);
    model += w * agent.model().reward_at(tape, h, z);
    truth += w * r.reward;
    w *= gamma;
  }
  CHECK(one.model_actor == doctest::Approx(model).epsilon(1e-9));
  CHECK(one.true_actor == doctest::Approx(truth).epsilon(1e-12));
  CHECK(one.model_actor != doctest::Approx(one.model_oracle));
  // On T2 at rest, zero torque and the still actor earn 2 per physics step, 4 per decision.
  CHECK(b.true_stay_t2 == 4.0);
  CHECK(b.true_actor_t2 == 4.0);
  CHECK(b.action_t2_1 == 0.0);  // the still actor: tanh(0)
  CHECK(b.action_t2_2 == 0.0);
  // Imagination from T2: with the reward head a constant rho and the critic 7, every imagined
  // reward is rho and the lambda-return R_0 the recursion's value, whatever the dynamics.
  auto& store = agent.model().parameters();
  const float rho = 0.75f;
  for (int i = 0; i < store.count(); ++i)
    if (store.name({i}).rfind("rssm.reward.", 0) == 0) store.value({i}).setConstant(store.name({i}) == "rssm.reward.2.bias" ? rho : 0.0f);
  const driver::BehaviourProbe im = driver::behaviour_probe<Env>(agent, loca::Task::B, 1, 21);
  const double lambda = agent.params().lambda;
  double R = 7;
  for (int k = 0; k < agent.params().horizon; ++k) R = rho + gamma * ((1 - lambda) * 7 + lambda * R);
  CHECK(im.imagined_stay_t2 == doctest::Approx(rho).epsilon(1e-6));
  CHECK(im.imagined_actor_t2 == doctest::Approx(rho).epsilon(1e-6));
  CHECK(im.return_stay_t2 == doctest::Approx(R).epsilon(1e-5));
  CHECK(im.return_actor_t2 == doctest::Approx(R).epsilon(1e-5));
  for (const double r : {im.return_t2_s25, im.return_t2_s50, im.return_t2_s75}) CHECK(r == doctest::Approx(R).epsilon(1e-5));
}

TEST_CASE("behaviour probe: imagination from T2 under zero torque is the prior's rollout, its return loca::lambda_returns'") {
  using Env = loca::ReacherLoCA<>;
  using Agent = loca::DreamerV2<loca::DreamerV2CpuConfig, Env>;
  Agent agent(loca::Rng(3), loca::DreamerV2Params{});  // untrained: rewards and values vary along the rollout
  const std::uint64_t seed = 31;
  const driver::BehaviourProbe b = driver::behaviour_probe<Env>(agent, loca::Task::B, 1, seed);
  Env env;
  env.set_task(loca::Task::B);
  const auto at_t2 = driver::reacher_rest_pose(env, loca::reacher::target_t2());
  REQUIRE(at_t2.has_value());
  Agent::Vec x(Agent::inputs);
  Agent::features(env.reset_to(*at_t2), x);
  nn::Tape<float> tape;
  const auto [h0, z0] = agent.model().first_belief_mean(tape, x);
  loca::Rng rng(seed + 2);  // the probe's imagination draws
  const int H = agent.params().horizon, samples = 64;
  double reward = 0, ret = 0;
  for (int j = 0; j < samples; ++j) {
    Agent::Vec h = h0, z = z0;
    const Agent::Vec still = Agent::Vec::Zero(2);
    nn::Tape<double> t;
    std::vector<nn::Var> r, v;
    for (int k = 0; k <= H; ++k) {
      v.push_back(t.constant(Eigen::MatrixXd::Constant(1, 1, agent.behaviour_at(h, z).value)));
      if (k == H) break;
      const double rk = agent.model().reward_at(tape, h, z);
      reward += rk;
      r.push_back(t.constant(Eigen::MatrixXd::Constant(1, 1, rk)));
      agent.model().prior_step(tape, h, z, still, rng);
    }
    ret += t.value(loca::lambda_returns(t, r, v, agent.params().discount, agent.params().lambda)[0])(0, 0);
  }
  CHECK(b.imagined_stay_t2 == doctest::Approx(reward / (samples * H)).epsilon(1e-9));
  CHECK(b.return_stay_t2 == doctest::Approx(ret / samples).epsilon(1e-9));
  CHECK(b.return_stay_t2 != doctest::Approx(b.return_actor_t2));  // the actor's torques imagine elsewhere
}

TEST_CASE("remember_oracle_episodes: the oracle's plans from the phase's starts, in the buffer with the returns they expect") {
  using Env = loca::ReacherLoCA<>;
  using Agent = loca::DreamerV2<loca::DreamerV2CpuConfig, Env>;
  Agent agent(loca::Rng(3), loca::DreamerV2Params{});
  loca::Rng rng(5), again(5);
  driver::remember_oracle_episodes<Env>(agent, loca::Task::B, loca::Start::phase3, 3, rng);
  REQUIRE(agent.replay().episodes.size() == 3);
  Env env;
  env.set_task(loca::Task::B);
  for (const auto& e : agent.replay().episodes) {
    const loca::reacher::Joints start = env.sample_start(loca::Start::phase3, again);
    const double expected = loca::reacher::oracle_plan(env, start, loca::Task::B).expected_return;
    CHECK(e.steps() == static_cast<std::size_t>(Env::decisions_per_episode) + 1);
    double g = 0;
    for (const float r : e.rewards) g += r;
    CHECK(g == doctest::Approx(expected).epsilon(1e-9));
    CHECK(e.observations.front() == Agent::Coding::store(env.reset_to(start)));
  }
  CHECK(agent.updates() == 0);
}
