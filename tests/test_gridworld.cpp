// GridWorldLoCA: moves, terminals, the T1-zone, caps, initial states, the exact model and the
// optimal values quoted below.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <map>

#include "loca.hpp"

using G = loca::GridWorldLoCA;

TEST_CASE("moves, edges, terminals and the one-way T1-zone") {
  CHECK(G::move(0, G::up) == std::pair{0, loca::Terminal::none});               // top edge
  CHECK(G::move(0, G::down) == std::pair{25, loca::Terminal::none});
  CHECK(G::move(75, G::down) == std::pair{75, loca::Terminal::none});           // bottom edge
  CHECK(G::move(30, G::right) == std::pair{31, loca::Terminal::none});
  CHECK(G::move(30, G::left) == std::pair{29, loca::Terminal::none});
  CHECK(G::move(25, G::left) == std::pair{-1, loca::Terminal::T2});             // left of column 0
  CHECK(G::move(49, G::right) == std::pair{-1, loca::Terminal::T1});            // right of column 24
  CHECK(G::move(49, G::left) == std::pair{49, loca::Terminal::none});           // zone: stays
  CHECK(G::move(49, G::up) == std::pair{24, loca::Terminal::none});             // zone: up/down allowed
  for (int s = 0; s < G::states; ++s) CHECK(G::in_t1_zone(s) == (s % 25 == 24));
  // No action leaves the zone without terminating.
  for (int s = 24; s < 100; s += 25)
    for (int a = 0; a < 4; ++a) {
      const auto [next, t] = G::move(s, a);
      CHECK((t != loca::Terminal::none || G::in_t1_zone(next)));
    }
}

TEST_CASE("rewards by task, terminated apart from truncated, the caps") {
  G env(0.0);
  loca::Rng rng(1);
  env.reset(loca::Start::phase1, rng);
  env.reset_to(49);
  env.set_task(loca::Task::A);
  CHECK(!env.episode_ended());
  auto r = env.step(G::right, rng);
  CHECK(env.episode_ended());
  CHECK(r.terminated);
  CHECK(!r.truncated);
  CHECK(r.terminal == loca::Terminal::T1);
  CHECK(r.reward == 4.0);
  env.reset_to(49);
  env.set_task(loca::Task::B);
  CHECK(env.step(G::right, rng).reward == 1.0);
  env.reset_to(50);
  r = env.step(G::left, rng);
  CHECK(r.terminal == loca::Terminal::T2);
  CHECK(r.reward == 2.0);
  // Training episodes are cut after 100 steps, evaluation episodes after 40.
  env.reset_to(49, loca::Start::phase2);
  for (int i = 0; i < 99; ++i) {
    REQUIRE(!env.step(G::left, rng).truncated);
    REQUIRE(!env.episode_ended());
  }
  r = env.step(G::left, rng);
  CHECK(r.truncated);
  CHECK(env.episode_ended());
  CHECK(!r.terminated);
  CHECK(r.reward == 0.0);
  CHECK_THROWS_AS(env.step(G::left, rng), loca::Error);  // stepping past the end
  env.reset_to(49, loca::Start::evaluation);
  for (int i = 0; i < 39; ++i) REQUIRE(!env.step(G::left, rng).truncated);
  CHECK(env.step(G::left, rng).truncated);
  CHECK_THROWS_AS(env.step(7, rng), loca::Error);
  CHECK_THROWS_AS(G(1.5), loca::Error);
}

TEST_CASE("initial-state distributions of the phases, evaluation and the top-terminal region") {
  G env;
  loca::Rng rng(2);
  std::map<int, int> p2, top, all;
  for (int i = 0; i < 40000; ++i) {
    ++p2[env.reset(loca::Start::phase2, rng)];
    ++top[env.reset(loca::Start::top_terminal, rng)];
    ++all[env.reset(loca::Start::evaluation, rng)];
  }
  CHECK(p2.size() == 4);
  for (auto [s, n] : p2) {
    CHECK(G::in_t1_zone(s));
    CHECK(std::abs(n / 40000.0 - 0.25) < 0.011);  // 5 standard errors
  }
  CHECK(top.size() == 20);
  for (auto [s, n] : top) CHECK((G::col_of(s) >= 10 && G::col_of(s) <= 14));
  CHECK(all.size() == 100);
  CHECK(G::start_probability(loca::Start::phase2, 24) == 0.25);
  CHECK(G::start_probability(loca::Start::phase2, 23) == 0.0);
  CHECK(G::start_probability(loca::Start::phase1, 23) == 0.01);
}

TEST_CASE("sampled transitions match the exposed model P(s'|s,a) and R(s,a)") {
  G env(0.25);
  loca::Rng rng(3);
  for (int s : {0, 24, 37, 75, 99})
    for (int a = 0; a < 4; ++a) {
      const auto P = env.transition_matrix(a);
      const auto R = env.expected_reward(a, loca::Task::A);
      std::map<int, int> seen;  // next state, or -1 for T1 and -2 for T2
      const int n = 20000;
      double reward = 0, reward2 = 0;
      for (int i = 0; i < n; ++i) {
        env.reset_to(s);
        const auto r = env.step(a, rng);
        reward += r.reward;
        reward2 += r.reward * r.reward;
        ++seen[r.terminated ? (r.terminal == loca::Terminal::T1 ? -1 : -2) : r.observation];
      }
      double terminal_p = 1.0 - P.row(s).sum();
      for (int k = 0; k < G::states; ++k) {
        const double p = P(s, k), f = seen.count(k) ? seen[k] / double(n) : 0.0;
        CHECK(std::abs(f - p) <= 4 * std::sqrt(p * (1 - p) / n) + 1e-12);
      }
      const double ft = (seen[-1] + seen[-2]) / double(n);
      CHECK(std::abs(ft - terminal_p) <= 4 * std::sqrt(terminal_p * (1 - terminal_p) / n) + 1e-12);
      // The mean reward within 4 standard errors of the model's, as the frequencies above (a
      // deterministic reward, as away from the terminals, has none: then they agree exactly).
      const double mean = reward / n, se = std::sqrt(std::max(0.0, reward2 / n - mean * mean) / n);
      CHECK(std::abs(mean - R(s)) <= 4 * se + 1e-12);
    }
  // Rows: the deterministic model puts probability 1 on one outcome.
  G det(0.0);
  CHECK(det.transition_matrix(G::right)(30, 31) == 1.0);
  CHECK(det.transition_matrix(G::right).row(24).sum() == 0.0);
  CHECK(det.expected_reward(G::right, loca::Task::A)(24) == 4.0);
  CHECK(det.expected_reward(G::left, loca::Task::B)(0) == 2.0);
}

TEST_CASE("value iteration reproduces the reference optimal values") {
  CHECK(std::abs(loca::optimal_return(G(0.0), loca::Task::A) - 2.8458) < 1e-3);
  CHECK(std::abs(loca::optimal_return(G(0.0), loca::Task::B) - 1.4229) < 1e-3);
  CHECK(std::abs(loca::optimal_return(G(0.25), loca::Task::A) - 2.5961) < 1e-3);
  CHECK(std::abs(loca::optimal_return(G(0.25), loca::Task::B) - 1.2951) < 1e-3);
  // Deterministic case by hand: from column c, T1 is 25 - c steps away (reward 4, discounted
  // 24 - c times), T2 is c + 1 steps away (reward 2).
  double a = 0, b = 0;
  for (int c = 0; c < 25; ++c) {
    a += std::max(4 * std::pow(0.97, 24 - c), 2 * std::pow(0.97, c));
    b += c == 24 ? 1.0 : std::max(1 * std::pow(0.97, 24 - c), 2 * std::pow(0.97, c));
  }
  CHECK(loca::optimal_return(G(0.0), loca::Task::A) == doctest::Approx(a / 25).epsilon(1e-12));
  CHECK(loca::optimal_return(G(0.0), loca::Task::B) == doctest::Approx(b / 25).epsilon(1e-12));
  // In task B the optimal policy leaves the zone through T1 and elsewhere heads for T2.
  const auto sol = loca::solve_optimal(G(0.25), loca::Task::B, 40);
  CHECK(sol.policy(24, G::right) == 1.0);
  CHECK(sol.policy(37, G::left) == 1.0);
  CHECK(sol.value(0) > sol.value(23));
}

TEST_CASE("value iteration on the paper's grid gives Eigen's matrix-vector products bit for bit") {
  // The reference: the same three steps written with Eigen's products (the header's loops must
  // round as they do, so that the optimal returns, and every fraction of optimal, stay the same).
  for (const double p : {0.0, 0.25, 0.5})
    for (const auto task : {loca::Task::A, loca::Task::B}) {
      CAPTURE(p);
      const G env(p);
      const int n = env.num_states(), m = env.num_actions();
      const double gamma = env.discount();
      Eigen::VectorXd v = Eigen::VectorXd::Zero(n);
      Eigen::MatrixXd q(n, m);
      for (int it = 1; it <= 100000; ++it) {
        for (int a = 0; a < m; ++a) q.col(a).noalias() = env.expected_reward(a, task) + gamma * env.transition_matrix(a) * v;
        const Eigen::VectorXd best = q.rowwise().maxCoeff();
        const double change = (best - v).cwiseAbs().maxCoeff();
        v = best;
        if (change < 1e-13) break;
      }
      for (int a = 0; a < m; ++a) q.col(a).noalias() = env.expected_reward(a, task) + gamma * env.transition_matrix(a) * v;
      const auto sol = loca::solve_optimal(env, task, 40);
      CHECK((sol.value.array() == v.array()).all());
      CHECK((sol.q.array() == q.array()).all());
      Eigen::MatrixXd ppi = Eigen::MatrixXd::Zero(n, n);
      Eigen::VectorXd rpi = Eigen::VectorXd::Zero(n), capped = Eigen::VectorXd::Zero(n);
      for (int a = 0; a < m; ++a) {
        ppi += sol.policy.col(a).asDiagonal() * env.transition_matrix(a);
        rpi += sol.policy.col(a).cwiseProduct(env.expected_reward(a, task));
      }
      for (int k = 0; k < 40; ++k) capped = rpi + gamma * ppi * capped;
      CHECK((sol.capped_return.array() == capped.array()).all());
    }
}

namespace {
struct Small : loca::GridWorldDefaults {
  static constexpr int rows = 1, cols = 3;
  static constexpr double stochasticity = 0.0;
  static constexpr int top_terminal_first_col = 1, top_terminal_last_col = 1;
};
}  // namespace

TEST_CASE("a custom grid through the defaults struct") {
  loca::GridWorld<Small> env;
  CHECK(env.num_states() == 3);
  CHECK(env.stochasticity() == 0.0);
  // T1 is 3 - c steps away (4, discounted 2 - c times), T2 is c + 1 steps away (2, discounted c).
  CHECK(loca::optimal_return(env, loca::Task::A) == doctest::Approx((4 * 0.97 * 0.97 + 4 * 0.97 + 4) / 3));
  CHECK(loca::optimal_return(env, loca::Task::B) == doctest::Approx((2.0 + 2 * 0.97 + 1) / 3));
}
