// MountainCarLoCA, the tile coder, the linear methods against dense reference computations, and
// the optimal baseline against exhaustive search.
#include <doctest/doctest.h>

#include <cmath>
#include <functional>
#include <map>
#include <set>
#include <sstream>

#include "loca.hpp"
#include "studies.hpp"  // examples/driver/: the driver's studies

using MC = loca::MountainCarLoCA;
using loca::CarState;

TEST_CASE("dynamics on hand-computed steps") {
  SUBCASE("a push right on the left slope") {
    // v' = 0 + 0.001 - 0.0025 cos(-2.4) = 0.001 + 0.0025 * 0.737393715541246
    const auto [s, t] = MC::dynamics({-0.8, 0.0}, 2);
    CHECK(s.v == doctest::Approx(0.002843484288853115).epsilon(1e-12));
    CHECK(s.x == doctest::Approx(-0.797156515711146885).epsilon(1e-12));
    CHECK(t == loca::Terminal::none);
    CHECK(MC::dynamics({-0.5, 0.0}, 2).second == loca::Terminal::T2);  // (-0.5, 0) lies next to T2
  }
  SUBCASE("the T1-zone forces push right") {
    // (0.45, 0.01) with push left is executed as push right: v' = 0.011 - 0.0025 cos(1.35).
    const auto [s, t] = MC::dynamics({0.45, 0.01}, 0);
    CHECK(s.v == doctest::Approx(0.011 - 0.0025 * 0.219006687093041).epsilon(1e-12));
    CHECK(MC::dynamics({0.45, 0.01}, 1).first == s);
    CHECK(MC::in_t1_zone({0.45, 0.01}));
    CHECK(!MC::in_t1_zone({0.45, -0.001}));
    CHECK(!MC::in_t1_zone({0.39, 0.05}));
  }
  SUBCASE("the left wall stops the car") {
    // v' = -0.05 - 0.001 - 0.0025 cos(-3.57) = -0.051 + 0.0025 * 0.910361...; x' = -1.2387 -> -1.2, v' = 0
    const auto [s, t] = MC::dynamics({-1.19, -0.05}, 0);
    CHECK(s.x == -1.2);
    CHECK(s.v == 0.0);
  }
  SUBCASE("velocity is clipped to 0.07") {
    const auto [s, t] = MC::dynamics({-0.5, 0.0695}, 2);
    CHECK(s.v == 0.07);
    CHECK(s.x == doctest::Approx(-0.43));
  }
  SUBCASE("both terminals") {
    const auto [s1, t1] = MC::dynamics({0.49, 0.02}, 2);
    CHECK(t1 == loca::Terminal::T1);
    CHECK(s1.x == 0.5);
    const auto [s2, t2] = MC::dynamics({-0.52, 0.001}, 1);  // (x'+0.52)^2 + 100 v'^2 well inside 0.07^2
    CHECK(t2 == loca::Terminal::T2);
    CHECK(MC::in_t2({-0.52 + 0.0699, 0.0}));
    CHECK(!MC::in_t2({-0.52 + 0.0701, 0.0}));
    CHECK(MC::in_t2({-0.52, 0.00699}));
    CHECK(!MC::in_t2({-0.52, 0.00701}));
  }
  SUBCASE("rewards per task through step()") {
    MC env;
    loca::Rng rng(1);
    env.reset_to({0.49, 0.02});
    env.set_task(loca::Task::A);
    auto r = env.step(0, rng);
    CHECK(r.terminated);
    CHECK(r.terminal == loca::Terminal::T1);
    CHECK(r.reward == 4.0);
    env.reset_to({0.49, 0.02});
    env.set_task(loca::Task::B);
    CHECK(env.step(0, rng).reward == 1.0);
    env.reset_to({-0.52, 0.001});
    CHECK(env.step(1, rng).reward == 2.0);
  }
}

TEST_CASE("the 500-step cut and the stochasticity") {
  MC env(0.0);
  loca::Rng rng(2);
  env.reset_to({-0.9, 0.0});
  for (int i = 0; i < 499; ++i) {
    REQUIRE(!env.step(1, rng).truncated);  // no push: the car swings forever
    REQUIRE(!env.episode_ended());
  }
  const auto r = env.step(1, rng);
  CHECK(r.truncated);
  CHECK(env.episode_ended());
  CHECK(!r.terminated);
  // With p = 0.6 the chosen action is executed with probability 1 - p + p/3 = 0.6.
  MC noisy(0.6);
  int kept = 0;
  const int n = 30000;
  const auto left = MC::dynamics({0.0, 0.0}, 0).first;
  for (int i = 0; i < n; ++i) {
    noisy.reset_to({0.0, 0.0});
    kept += noisy.step(0, rng).observation == left ? 1 : 0;
  }
  CHECK(std::abs(kept / double(n) - 0.6) < 0.014);  // 5 standard errors
  CHECK_THROWS_AS(MC(-0.1), loca::Error);
  CHECK_THROWS_AS(env.step(3, rng), loca::Error);
}

TEST_CASE("initial-state distributions with the T2 rejection") {
  MC env(0.0, loca::EvalRegion::paper), full(0.0, loca::EvalRegion::full);
  loca::Rng rng(3);
  bool outside_paper_box = false;
  for (int i = 0; i < 20000; ++i) {
    const auto a = env.reset(loca::Start::phase1, rng);
    CHECK(!MC::rejected_start(a));
    const auto z = env.reset(loca::Start::phase2, rng);
    CHECK((z.x >= 0.4 && z.x < 0.5 && z.v >= 0 && z.v < 0.07));
    const auto e = env.reset(loca::Start::evaluation, rng);
    CHECK((e.x >= -0.2 && e.x < -0.1 && e.v >= -0.01 && e.v < 0.01));
    const auto f = full.reset(loca::Start::evaluation, rng);
    outside_paper_box = outside_paper_box || f.x < -0.2 || f.x > -0.1;
    CHECK(!MC::rejected_start(f));
  }
  CHECK(outside_paper_box);
  CHECK(env.step_cap(loca::Start::top_terminal) == 400);
}

TEST_CASE("tile coder: one feature per tiling, Sutton's offsets, exact indices") {
  using Coder = loca::TileCoder<5, 14, 2>;
  const auto coder = loca::mountaincar_tile_coder<5, 14>();
  // Coordinate ranges: variable 1 of tiling 4 runs from floor(12/5) = 2 to floor(77/5) = 15:
  // 14 values, as every variable of every tiling.
  CHECK(Coder::max_coordinate(0, 0) == 13);
  CHECK(Coder::min_coordinate(4, 1) == 2);
  CHECK(Coder::max_coordinate(4, 1) == 15);
  CHECK(Coder::features == 5 * 14 * 14);
  // The tile-coding formula by hand at one state: f = scaled state, coordinate = (floor(5 f) + i (1 + 2d)) / 5.
  const std::array<double, 2> s{-0.3, 0.01};
  const double f0 = (-0.3 + 1.2) * 13 / 1.7, f1 = (0.01 + 0.07) * 13 / 0.14;
  const int q0 = static_cast<int>(std::floor(5 * f0)), q1 = static_cast<int>(std::floor(5 * f1));
  for (int i = 0; i < 5; ++i) {
    const auto c = coder.coordinates(s, i);
    CHECK(c[0] == (q0 + i) / 5);
    CHECK(c[1] == (q1 + 3 * i) / 5);
  }
  const auto active = coder.active(s);
  for (int i = 0; i < 5; ++i) {
    CHECK(active[static_cast<std::size_t>(i)] >= Coder::tiling_offset(i));
    CHECK(active[static_cast<std::size_t>(i)] < Coder::tiling_offset(i + 1));
  }
  // Exactness: over a fine grid the map (tiling, coordinates) -> index is injective and every
  // index is reached.
  std::map<int, std::pair<int, std::array<int, 2>>> seen;
  bool injective = true;
  for (int a = 0; a <= 400; ++a)
    for (int b = 0; b <= 400; ++b) {
      const std::array<double, 2> x{-1.2 + 1.7 * a / 400.0, -0.07 + 0.14 * b / 400.0};
      const auto act = coder.active(x);
      for (int i = 0; i < 5; ++i) {
        const auto key = std::pair{i, coder.coordinates(x, i)};
        const auto [it, fresh] = seen.emplace(act[static_cast<std::size_t>(i)], key);
        injective = injective && (fresh || it->second == key);
      }
    }
  CHECK(injective);
  CHECK(seen.size() == static_cast<std::size_t>(Coder::features));
  // Out-of-box values are clamped to the box.
  CHECK(coder.active({5.0, 5.0}) == coder.active({0.5, 0.07}));
  CHECK(loca::TileCoder<10, 10, 2>::features == 1000);
  CHECK(loca::TileCoder<3, 18, 2>::features == 972);
}

namespace {
// Dense double-precision references of the updates (Algorithm 1 and true-online Sarsa(λ)), independent of the sparse code.
template <class Coder>
Eigen::VectorXd onehot_sum(const typename Coder::Active& phi) {
  Eigen::VectorXd v = Eigen::VectorXd::Zero(Coder::features);
  for (auto j : phi) v(j) += 1.0;
  return v;
}
}  // namespace

TEST_CASE("linear Dyna model and TD updates against a dense reference") {
  using Coder = loca::TileCoder<3, 18, 2>;
  const auto coder = loca::mountaincar_tile_coder<3, 18>();
  const int m = Coder::features;
  loca::LinearDynaParams p;
  p.planning_steps = 0;
  p.alpha = 0.1;
  p.beta = 0.05;
  p.epsilon = 0.5;  // exploratory actions happen: the TD update must skip them
  const double g = 0.99, alpha = p.alpha / 3, beta = p.beta / 3;
  loca::AdaptiveLinearDyna<Coder, double> agent(coder, 3, g, p);
  std::vector<Eigen::MatrixXd> F(3, Eigen::MatrixXd::Zero(m, m));
  Eigen::MatrixXd b = Eigen::MatrixXd::Zero(m, 3);
  Eigen::VectorXd theta = Eigen::VectorXd::Zero(m);
  MC env(0.0);
  loca::Rng rng(4), arng(5);
  // Episodes start in the T1-zone: rewards come within a few steps, so the action values separate
  // and exploratory (non-greedy) actions occur.
  auto start = [&] { return env.reset(loca::Start::phase2, rng); };
  auto s = start();
  int exploratory = 0;
  for (int t = 0; t < 600; ++t) {
    const int a = agent.act(s, arng);
    // Greedy, per the dense model: q(φ, a) = b_aᵀφ + γ θᵀ F_a φ is the largest.
    const Eigen::VectorXd phi_now = onehot_sum<Coder>(coder.active(loca::state_vector(s)));
    double qa = 0, qmax = -1e300;
    for (int k = 0; k < 3; ++k) {
      const double q = b.col(k).dot(phi_now) + g * theta.dot(F[static_cast<std::size_t>(k)] * phi_now);
      qmax = std::max(qmax, q);
      if (k == a) qa = q;
    }
    const bool greedy = qa >= qmax - 1e-12;
    CHECK(greedy == agent.last_action_greedy());
    exploratory += greedy ? 0 : 1;
    const auto r = env.step(a, rng);
    agent.observe(loca::Transition<CarState, int>{s, a, r.reward, r.observation, r.terminated, r.truncated}, arng);
    // reference
    const Eigen::VectorXd phi = onehot_sum<Coder>(coder.active(loca::state_vector(s)));
    const Eigen::VectorXd phi2 = r.terminated ? Eigen::VectorXd::Zero(m) : onehot_sum<Coder>(coder.active(loca::state_vector(r.observation)));
    if (greedy) theta += alpha * (r.reward + g * theta.dot(phi2) - theta.dot(phi)) * phi;
    const Eigen::VectorXd e = phi2 - F[static_cast<std::size_t>(a)] * phi;
    F[static_cast<std::size_t>(a)] += beta * e * phi.transpose();
    b.col(a) += beta * (r.reward - b.col(a).dot(phi)) * phi;
    s = r.observation;
    if (r.terminated || r.truncated) s = start();
  }
  double df = 0, db = 0, dt = 0;
  for (int a = 0; a < 3; ++a)
    for (int i = 0; i < m; i += 7)
      for (int j = 0; j < m; j += 5) df = std::max(df, std::abs(agent.model(i, j, a) - F[static_cast<std::size_t>(a)](i, j)));
  for (int j = 0; j < m; ++j) {
    dt = std::max(dt, std::abs(agent.theta(j) - theta(j)));
    for (int a = 0; a < 3; ++a) db = std::max(db, std::abs(agent.reward_weight(j, a) - b(j, a)));
  }
  CHECK(df < 1e-12);
  CHECK(db < 1e-12);
  CHECK(dt < 1e-12);
  CHECK(exploratory > 20);  // the case the greedy-only TD update exists for did occur
  CHECK(F[0].cwiseAbs().sum() + F[1].cwiseAbs().sum() + F[2].cwiseAbs().sum() > 1.0);  // the model did learn
  // Action values and one planning update against the dense formulas.
  const auto x = coder.active({-0.4, 0.02});
  const Eigen::VectorXd xv = onehot_sum<Coder>(x);
  double best = -1e300;
  for (int a = 0; a < 3; ++a) {
    const double q = b.col(a).dot(xv) + g * theta.dot(F[static_cast<std::size_t>(a)] * xv);
    double qa[3];
    agent.action_values(x, qa);
    CHECK(qa[a] == doctest::Approx(q).epsilon(1e-10));
    best = std::max(best, q);
  }
  const double delta = best - theta.dot(xv);
  agent.plan(x);
  theta += alpha * delta * xv;
  for (auto j : x) CHECK(agent.theta(j) == doctest::Approx(theta(j)).epsilon(1e-10));
  // One-hot planning: δ_j = max_a (b_a(j) + γ θᵀ F_a e_j) − θ(j).
  const int j = x[1];
  double bj = -1e300;
  for (int a = 0; a < 3; ++a) bj = std::max(bj, b(j, a) + g * theta.dot(F[static_cast<std::size_t>(a)].col(j)));
  CHECK(agent.plan_one_hot(static_cast<Coder::Index>(j)) == doctest::Approx(bj - theta(j)).epsilon(1e-10));
}

TEST_CASE("linear Sarsa(λ) against a dense true-online reference") {
  using Coder = loca::TileCoder<3, 18, 2>;
  const auto coder = loca::mountaincar_tile_coder<3, 18>();
  const int m = Coder::features;
  for (auto trace : {loca::Trace::dutch, loca::Trace::accumulating, loca::Trace::replacing}) {
    CAPTURE(loca::to_string(trace));
    loca::LinearSarsaParams p;
    p.alpha = 0.3;
    p.lambda = 0.8;
    p.epsilon = 0.2;
    p.trace = trace;
    const double g = 0.99, alpha = p.alpha / 3, gl = g * p.lambda;
    loca::LinearSarsaLambda<Coder> agent(coder, 3, g, p);
    Eigen::MatrixXd w = Eigen::MatrixXd::Zero(m, 3), e = Eigen::MatrixXd::Zero(m, 3);
    double q_old = 0;
    MC env(0.0);
    env.set_task(loca::Task::A);
    loca::Rng rng(6), arng(7);
    env.reset_to({0.3, 0.03});
    CarState st{0.3, 0.03};
    agent.begin_episode(st, arng);
    int a = agent.act(st, arng);
    for (int t = 0; t < 200; ++t) {
      const auto r = env.step(a, rng);
      agent.observe(loca::Transition<CarState, int>{st, a, r.reward, r.observation, r.terminated, r.truncated}, arng);
      const auto phi = coder.active(loca::state_vector(st));
      double q = 0, qn = 0;
      for (auto j : phi) q += w(j, a);
      int a2 = -1;
      if (!r.terminated) {
        a2 = agent.act(r.observation, arng);  // the action the agent chose for S'
        for (auto j : coder.active(loca::state_vector(r.observation))) qn += w(j, a2);
      }
      if (trace == loca::Trace::dutch) {
        const double delta = r.reward + g * qn - q_old;
        double et = 0;
        for (auto j : phi) et += e(j, a);
        for (auto j : phi) e(j, a) += alpha * (1 - et);
        w += delta * e;
        for (auto j : phi) w(j, a) -= alpha * (q - q_old);
        q_old = qn;
      } else {
        const double delta = r.reward + g * qn - q;
        for (auto j : phi) e(j, a) = (trace == loca::Trace::accumulating ? e(j, a) : 0.0) + alpha;
        w += delta * e;
      }
      e *= gl;
      if (r.terminated || r.truncated) {
        st = CarState{0.3, 0.03};
        env.reset_to(st);
        agent.begin_episode(st, arng);
        e.setZero();
        q_old = 0;
        a = agent.act(st, arng);
      } else {
        st = r.observation;
        a = a2;
      }
    }
    double dw = 0;
    for (int j = 0; j < m; ++j)
      for (int k = 0; k < 3; ++k) dw = std::max(dw, std::abs(agent.weight(j, k) - w(j, k)));
    CHECK(dw < 1e-12);
    CHECK(w.cwiseAbs().maxCoeff() > 0.01);
  }
}

TEST_CASE("prioritized sweeping: predecessors are the structural non-zeros, the queue is bounded") {
  using Coder = loca::TileCoder<3, 18, 2>;
  const auto coder = loca::mountaincar_tile_coder<3, 18>();
  loca::LinearDynaParams p;
  p.alpha = 0.5;
  p.queue = 60;
  loca::PrioritizedLinearDyna<Coder, double> agent(coder, 3, 0.99, p);
  MC env(0.0);
  loca::Rng rng(8), arng(9);
  auto s = env.reset(loca::Start::phase1, rng);
  std::size_t max_queue = 0;
  for (int t = 0; t < 400; ++t) {
    const int a = agent.act(s, arng);
    const auto r = env.step(a, rng);
    agent.observe(loca::Transition<CarState, int>{s, a, r.reward, r.observation, r.terminated, r.truncated}, arng);
    max_queue = std::max(max_queue, agent.queue_size());
    s = r.observation;
    if (r.terminated || r.truncated) s = env.reset(loca::Start::phase1, rng);
  }
  CHECK(max_queue <= 60);
  CHECK(max_queue >= 48);
  for (int i = 0; i < Coder::features; i += 3) {
    std::set<int> want, got;
    for (int j = 0; j < Coder::features; ++j)
      for (int a = 0; a < 3; ++a)
        if (agent.model(i, j, a) != 0.0) want.insert(j);
    for (auto j : agent.predecessors(i)) got.insert(j);
    REQUIRE(got.size() == agent.predecessors(i).size());  // no duplicates
    CHECK(got == want);
  }
}

TEST_CASE("the optimal baseline agrees with exhaustive search where search is feasible") {
  // Exhaustive search over all action sequences of up to `depth` steps (deterministic case).
  // Inside the T1-zone every action is executed as push right, so one branch suffices there.
  std::function<double(CarState, int, loca::Task)> search = [&](CarState s, int depth, loca::Task task) -> double {
    if (depth == 0) return 0.0;
    double best = 0.0;
    for (int a = MC::in_t1_zone(s) ? 2 : 0; a < 3; ++a) {
      const auto [n, t] = MC::dynamics(s, a);
      best = std::max(best, t != loca::Terminal::none ? loca::terminal_reward(task, t) : 0.99 * search(n, depth - 1, task));
    }
    return best;
  };
  const loca::MountainCarValueGrid grid_a(0.0, loca::Task::A, 401, 401), grid_b(0.0, loca::Task::B, 401, 401);
  // Sequences longer than D steps return at most 4 * 0.99^D (task A) or 2 * 0.99^D (task B), so a
  // search result above that bound is the exact optimum.
  const int D = 12;
  const std::vector<CarState> starts{{0.3, 0.04}, {0.42, 0.01}, {0.35, 0.05}, {-0.40, -0.01}, {-0.6, 0.012}, {-0.45, -0.004}, {-0.62, 0.008}};
  int exact = 0;
  for (const auto& s : starts) {
    CAPTURE(s.x);
    CAPTURE(s.v);
    for (auto task : {loca::Task::A, loca::Task::B}) {
      const double best = search(s, D, task), bound = (task == loca::Task::A ? 4 : 2) * std::pow(0.99, D);
      if (best <= bound) continue;  // a longer route might be better: not decidable by this search
      ++exact;
      // Bilinear interpolation on the 401 x 401 grid: the largest difference at these states is
      // 0.37 % of the optimum; 0.5 % bounds it.
      CHECK((task == loca::Task::A ? grid_a : grid_b).value(s) == doctest::Approx(best).epsilon(0.005));
    }
  }
  CHECK(exact >= 6);
  // The greedy policy of the DP, run on the true dynamics, returns the DP's value within its
  // interpolation error (0.5 %, above) and 3 standard errors of the 300 episodes.
  loca::Rng rng(10);
  const double dp = grid_a.mean_value(MC::paper_eval_box);
  const auto [greedy, se] = loca::mountaincar_greedy_return(grid_a, 0.0, loca::Task::A, loca::EvalRegion::paper, 300, rng);
  CHECK(greedy <= dp * 1.005 + 3 * se);
  CHECK(greedy >= dp * 0.995 - 3 * se);
}

TEST_CASE("mountaincar study: identical CSV with 1 and 2 threads; resume is exact") {
  driver::MountainCarStudy st;
  st.runs = 2;
  st.schedule = loca::mountaincar_schedule(3000);
  st.schedule.eval_interval = 1000;
  st.schedule.eval_episodes = 2;
  st.sarsa_baseline_steps = 0;
  st.optimal_grid = 51;
  for (const auto& m : driver::mountaincar_all_methods()) {
    auto s = driver::mountaincar_best_settings(m, 0.0);
    s.dyna.buffer = 5000;
    st.settings[m] = s;
  }
  st.methods = driver::mountaincar_all_methods();
  // Nonlinear Dyna Q's updates on smaller batches, fewer of them: the same code paths, and the
  // case no longer dominates the suite.
  st.nonlinear.batch = 4;
  st.nonlinear.model_steps = 1;
  st.nonlinear.planning_steps = 1;
  st.nonlinear.learning_buffer = st.nonlinear.planning_buffer = 10000;
  st.threads = 1;
  const auto one = driver::run_mountaincar_study(st);
  st.threads = 2;
  const auto two = driver::run_mountaincar_study(st);
  std::ostringstream a, b;
  loca::io::write_csv(a, one.study.runs);
  loca::io::write_csv(b, two.study.runs);
  CHECK(a.str() == b.str());
  CHECK(one.study.runs.size() == 2 * driver::mountaincar_all_methods().size());
  // Resume an adaptive linear Dyna experiment from a saved state.
  const auto coder = loca::mountaincar_tile_coder<5, 14>();
  loca::LinearDynaParams p;
  p.buffer = 1000;
  const loca::AdaptiveLinearDyna<decltype(coder)> agent(coder, 3, 0.99, p);
  loca::Experiment whole(MC(0.3), agent, st.schedule, 3, 1);
  whole.run();
  loca::Experiment first(MC(0.3), agent, st.schedule, 3, 1);
  first.run(2500);
  std::stringstream file;
  loca::save_state(file, first, "mountaincar");
  loca::Experiment second(MC(0.3), agent, st.schedule, 0, 0);
  loca::load_state(file, second, "mountaincar");
  second.run();
  REQUIRE(second.evaluations().size() == whole.evaluations().size());
  for (std::size_t i = 0; i < whole.evaluations().size(); ++i)
    CHECK(second.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
  for (int j = 0; j < 100; ++j) CHECK(second.agent().theta(j) == whole.agent().theta(j));
}

namespace {
/// A reward model that knows the true reward of `task` (max over actions is the true one).
struct TrueRewardModel {
  loca::Task task;
  bool t2_known = true;
  double reward_model(const CarState& s, int a) const {
    const loca::Terminal t = MC::dynamics(s, a).second;
    if (t == loca::Terminal::T2 && !t2_known) return 0.0;
    return loca::terminal_reward(task, t);
  }
};
}  // namespace

TEST_CASE("reward-model probe: the states that enter each terminal, and what a model predicts there") {
  const auto t1 = driver::mountaincar_rewarding_states(loca::Terminal::T1);
  const auto t2 = driver::mountaincar_rewarding_states(loca::Terminal::T2);
  REQUIRE(t2.size() > 50);
  REQUIRE(t1.size() > 50);
  for (const auto& s : t2) {
    CHECK(!MC::in_t2(s));
    // One step moves x by at most 0.07 and v by at most 0.0035: the state lies near the disc.
    CHECK((s.x + 0.52) * (s.x + 0.52) / (0.077 * 0.077) + s.v * s.v / (0.0105 * 0.0105) <= 1.0);
    bool enters = false;
    for (int a = 0; a < 3; ++a) enters = enters || MC::dynamics(s, a).second == loca::Terminal::T2;
    CHECK(enters);
  }
  for (const auto& s : t1) CHECK(s.x > 0.5 - 0.071);
  // A finer grid finds more of the same states; a coarse one fewer.
  CHECK(driver::mountaincar_rewarding_states(loca::Terminal::T2, 101).size() < t2.size());
  CHECK_THROWS_AS(driver::mountaincar_rewarding_states(loca::Terminal::none), loca::Error);

  // A model that knows the rewards scores them exactly; one that has forgotten T2 scores 0 there.
  const auto a = driver::mountaincar_reward_probe(TrueRewardModel{loca::Task::A}, loca::Task::A, t1, t2);
  CHECK(a.t1 == 4.0);
  CHECK(a.t2 == 2.0);
  CHECK(a.t2_covered == 1.0);
  CHECK(a.t1_true == 4.0);
  CHECK(a.t2_true == 2.0);
  const auto b = driver::mountaincar_reward_probe(TrueRewardModel{loca::Task::B, false}, loca::Task::B, t1, t2);
  CHECK(b.t1 == 1.0);
  CHECK(b.t2 == 0.0);
  CHECK(b.t2_covered == 0.0);
  CHECK(b.t1_true == 1.0);
}

TEST_CASE("mountaincar study: reward-model probes at the start, every probe_every steps and at the phase ends") {
  driver::MountainCarStudy st;
  st.runs = 1;
  st.methods = {"adaptive-linear-dyna", "sarsa-lambda"};
  st.schedule = loca::mountaincar_schedule(2500);
  st.schedule.eval_interval = 1000;
  st.schedule.eval_episodes = 1;
  st.sarsa_baseline_steps = 0;
  st.optimal_grid = 51;
  auto s = driver::mountaincar_best_settings("adaptive-linear-dyna", 0.0);
  s.dyna.buffer = 2000;
  st.settings["adaptive-linear-dyna"] = s;
  st.probe_every = 1000;
  const auto r = driver::run_mountaincar_study(st);
  REQUIRE(r.study.runs.size() == 2);
  const auto& dyna = r.study.runs[0].method == "adaptive-linear-dyna" ? r.study.runs[0] : r.study.runs[1];
  const auto& sarsa = r.study.runs[0].method == "adaptive-linear-dyna" ? r.study.runs[1] : r.study.runs[0];
  CHECK(sarsa.probes.empty());  // no reward model
  std::vector<std::int64_t> steps;
  std::vector<int> phases;
  for (const auto& p : dyna.probes) {
    steps.push_back(p.step);
    phases.push_back(p.phase);
    CHECK(p.t1_true == (p.phase == 1 ? 4.0 : 1.0));
    CHECK(std::isfinite(p.t2));
  }
  CHECK(steps == std::vector<std::int64_t>{0, 1000, 2000, 2500, 3000, 4000, 5000});
  CHECK(phases == std::vector<int>{1, 1, 1, 1, 2, 2, 2});
  std::ostringstream csv;
  loca::io::write_probe_csv(csv, r.study.runs);
  CHECK(csv.str().rfind(std::string(loca::io::probe_csv_header) + "\nadaptive-linear-dyna,0,1,0,", 0) == 0);
  // The plot: one T1 and one T2 curve for the method with a model (one run: the means are its probes).
  const auto plot = driver::io::probe_plot(r.study, "probes");
  REQUIRE(plot.curves.size() == 2);
  CHECK(plot.curves[1].name == "adaptive-linear-dyna: T2");
  REQUIRE(plot.curves[1].x.size() == 7);
  CHECK(plot.curves[1].x[3] == 2500.0);
  CHECK(plot.curves[1].mean[3] == dyna.probes[3].t2);
  CHECK(plot.curves[0].mean[6] == dyna.probes[6].t1);
  REQUIRE(plot.levels.size() == 4);
  CHECK(plot.levels[2].y == 1.0);  // T1 in task B
  CHECK(plot.levels[3].y == 2.0);
  {  // four dashed levels, one legend entry for them
    std::ostringstream svg;
    loca::io::write_svg(svg, plot);
    const std::string text = svg.str();
    std::size_t entries = 0;
    for (auto at = text.find(">true reward<"); at != std::string::npos; at = text.find(">true reward<", at + 1)) ++entries;
    CHECK(entries == 1);
    CHECK(text.find(">adaptive-linear-dyna: T2<") != std::string::npos);
  }
  st.probe_every = 0;  // phase ends only
  const auto ends = driver::run_mountaincar_study(st);
  const auto& d2 = ends.study.runs[0].method == "adaptive-linear-dyna" ? ends.study.runs[0] : ends.study.runs[1];
  REQUIRE(d2.probes.size() == 3);
  CHECK(d2.probes[1].step == 2500);
  CHECK(d2.probes[2].step == 5000);
  CHECK(d2.probes[2].t2 == dyna.probes.back().t2);  // probing does not change the run
  st.probe_every = -1;
  CHECK_THROWS_AS(st.validate(), loca::Error);
}

namespace {
/// A value estimate that is the optimum plus a chosen error.
struct OffsetValue {
  const loca::MountainCarValueGrid* optimum;
  std::function<double(double)> error;  // of V*(s)
  double value(const CarState& s) const { return optimum->value(s) + error(optimum->value(s)); }
};
}  // namespace

TEST_CASE("value error against the optimum, overall and by band of V*") {
  const loca::MountainCarValueGrid g(0.0, loca::Task::A, 101, 101);
  const int n = 20;
  int non_terminal = 0;
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j) {
      const CarState s{MC::x_min + (i + 0.5) * (MC::x_max - MC::x_min) / n, MC::v_min + (j + 0.5) * (MC::v_max - MC::v_min) / n};
      non_terminal += !MC::in_t1(s) && !MC::in_t2(s);
    }
  SUBCASE("a constant error is the mean in every band") {
    const auto e = driver::mountaincar_value_error(OffsetValue{&g, [](double) { return 0.25; }}, g, {0.0, 1.0, 2.0, 3.0, 4.5}, n);
    CHECK(e.states_all == non_terminal);
    CHECK(e.states[0] + e.states[1] + e.states[2] + e.states[3] == non_terminal);  // task A: 0 <= V* < 4.5
    CHECK(e.mean_all == doctest::Approx(0.25));
    CHECK(e.mean_abs_all == doctest::Approx(0.25));
    for (std::size_t b = 0; b < e.mean.size(); ++b)
      if (e.states[b]) CHECK(e.mean[b] == doctest::Approx(0.25));
      else CHECK(std::isnan(e.mean[b]));
  }
  SUBCASE("an overestimate far from the goal only") {
    const auto e = driver::mountaincar_value_error(OffsetValue{&g, [](double v) { return v < 2.0 ? 1.0 : -0.5; }}, g,
                                                 {0.0, 2.0, 4.5}, n);
    REQUIRE(e.states[0] > 0);
    REQUIRE(e.states[1] > 0);
    CHECK(e.mean[0] == doctest::Approx(1.0));
    CHECK(e.mean[1] == doctest::Approx(-0.5));
    CHECK(e.mean_abs_all == doctest::Approx((1.0 * e.states[0] + 0.5 * e.states[1]) / non_terminal));
    CHECK(e.mean_all == doctest::Approx((1.0 * e.states[0] - 0.5 * e.states[1]) / non_terminal));
  }
  SUBCASE("states outside the bands count overall only") {
    const auto e = driver::mountaincar_value_error(OffsetValue{&g, [](double) { return -0.75; }}, g, {10.0, 11.0}, n);
    CHECK(e.states_all == non_terminal);
    CHECK(e.states[0] == 0);
    CHECK(std::isnan(e.mean[0]));
    CHECK(e.mean_all == doctest::Approx(-0.75));
    CHECK(e.mean_abs_all == doctest::Approx(0.75));
  }
  CHECK(driver::mountaincar_value_error(OffsetValue{&g, [](double) { return 0.0; }}, g).edges == driver::mountaincar_value_bands());
  CHECK_THROWS_AS(driver::mountaincar_value_error(OffsetValue{&g, [](double) { return 0.0; }}, g, {1.0}, n), loca::Error);
  CHECK_THROWS_AS(driver::mountaincar_value_error(OffsetValue{&g, [](double) { return 0.0; }}, g, {2.0, 1.0}, n), loca::Error);
}
