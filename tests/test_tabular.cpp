// The tabular methods: every update of Appendix A on small hand-computed cases.
#include <doctest/doctest.h>

#include <cmath>

#include "loca.hpp"

namespace {
using T = loca::Transition<int, int>;
T tr(const int& s, int a, double r, const int& s2, bool terminated = false, bool truncated = false) {
  return T{s, a, r, s2, terminated, truncated};
}
}  // namespace

TEST_CASE("1-step model update, planning and look-ahead by hand") {
  loca::TabularModelParams p;
  p.alpha = 0.5;
  loca::MB1R agent(3, 2, 0.9, p);
  loca::Rng rng(1);
  const int s0 = 0, s1 = 1, s2 = 2;
  CHECK(agent.q(0, 0) == 8.0);  // r̂ = 8, p̂ = 0
  agent.observe(tr(s0, 1, 1.0, s2), rng);
  CHECK(agent.reward_model(0, 1) == 4.5);            // 8 + 0.5 (1 - 8)
  CHECK(agent.transition_model(0, 1, 2) == 0.5);     // 0 + 0.5 (1 - 0)
  CHECK(agent.transition_model(0, 1, 1) == 0.0);
  CHECK(agent.q(0, 1) == doctest::Approx(4.5 + 0.9 * 0.5 * 8.0));
  agent.plan(0);
  CHECK(agent.value(0) == doctest::Approx(8.1));     // max(8, 8.1)
  agent.observe(tr(s0, 1, 0.0, s1), rng);
  CHECK(agent.reward_model(0, 1) == 2.25);
  CHECK(agent.transition_model(0, 1, 2) == 0.25);
  CHECK(agent.transition_model(0, 1, 1) == 0.5);
  agent.observe(tr(s0, 1, 2.0, s1, /*terminated=*/true), rng);  // terminal: zero vector
  CHECK(agent.reward_model(0, 1) == 2.125);
  CHECK(agent.transition_model(0, 1, 2) == 0.125);
  CHECK(agent.transition_model(0, 1, 1) == 0.25);
  // Rows sum to less than 1 near terminals: 1 - 0.5 (the last, terminal, update) here.
  double sum = 0;
  for (const auto& e : agent.successors(0, 1)) sum += e.weight;
  CHECK(sum == doctest::Approx(0.375));
  // V(1) = 8 still; q(0,1) = 2.125 + 0.9 (0.125 V(2) + 0.25 V(1)).
  CHECK(agent.q(0, 1) == doctest::Approx(2.125 + 0.9 * (0.125 * 8 + 0.25 * 8)));
}

TEST_CASE("mb-1-c plans the current state, mb-1-r a random one") {
  loca::TabularModelParams p;
  p.alpha = 1.0;
  p.epsilon = 0.0;
  loca::MB1C c(5, 1, 0.5, p);
  loca::Rng rng(2);
  c.observe(tr(3, 0, 0.0, 4), rng);  // r̂(3) = 0, p̂(4|3) = 1: q(3) = 0 + 0.5 * 8 = 4
  for (int i = 0; i < 10; ++i) c.act(1, rng);
  CHECK(c.value(3) == 8.0);           // never planned
  c.act(3, rng);
  CHECK(c.value(3) == 4.0);
  loca::MB1R r(5, 1, 0.5, p);
  r.observe(tr(3, 0, 0.0, 4), rng);
  for (int i = 0; i < 200; ++i) r.act(1, rng);
  CHECK(r.value(3) == 4.0);           // reached by the uniform draws
}

TEST_CASE("2-step model: delayed updates, terminals flush, cuts drop") {
  loca::TabularModelParams p;
  p.alpha = 0.5;
  const double g = 0.9;
  SUBCASE("three steps ending in a terminal") {
    loca::MB2R agent(4, 1, g, p);
    loca::Rng rng(3);
    const int s0 = 0, s1 = 1, s2 = 2, s3 = 3;
    agent.begin_episode(s0, rng);
    agent.observe(tr(s0, 0, 1.0, s1), rng);
    CHECK(agent.pending_updates() == 1);
    CHECK(agent.reward_model(0, 0) == 8.0);      // not yet updated
    agent.observe(tr(s1, 0, 2.0, s2), rng);      // (s0): R0 + γ R1 = 2.8, target S2
    CHECK(agent.reward_model(0, 0) == doctest::Approx(8 + 0.5 * (2.8 - 8)));
    CHECK(agent.transition_model(0, 0, 2) == 0.5);
    CHECK(agent.transition_model(0, 0, 1) == 0.0);
    agent.observe(tr(s2, 0, 3.0, s3, /*terminated=*/true), rng);
    // (s1): R1 + γ R2 = 4.7 with the zero vector; (s2): R2 = 3 with the zero vector.
    CHECK(agent.reward_model(1, 0) == doctest::Approx(8 + 0.5 * (4.7 - 8)));
    CHECK(agent.successors(1, 0).empty());
    CHECK(agent.reward_model(2, 0) == doctest::Approx(8 + 0.5 * (3 - 8)));
    CHECK(agent.successors(2, 0).empty());
    CHECK(agent.pending_updates() == 0);
    CHECK(agent.q(0, 0) == doctest::Approx(8 + 0.5 * (2.8 - 8) + g * g * 0.5 * 8));  // γ² in planning
  }
  SUBCASE("a cut drops the incomplete update") {
    loca::MB2R agent(4, 1, g, p);
    loca::Rng rng(4);
    const int s0 = 0, s1 = 1, s2 = 2;
    agent.begin_episode(s0, rng);
    agent.observe(tr(s0, 0, 1.0, s1), rng);
    agent.observe(tr(s1, 0, 2.0, s2, false, /*truncated=*/true), rng);
    CHECK(agent.reward_model(0, 0) == doctest::Approx(8 + 0.5 * (2.8 - 8)));  // complete: made
    CHECK(agent.reward_model(1, 0) == 8.0);                                   // incomplete: dropped
    CHECK(agent.pending_updates() == 0);
  }
  SUBCASE("a new episode starts without pending updates") {
    loca::MB2R agent(4, 1, g, p);
    loca::Rng rng(5);
    const int s0 = 0, s1 = 1;
    agent.observe(tr(s0, 0, 1.0, s1), rng);
    agent.begin_episode(s1, rng);
    CHECK(agent.pending_updates() == 0);
  }
  SUBCASE("the 1-step model updates at a cut") {
    loca::MB1R agent(4, 1, g, p);
    loca::Rng rng(6);
    const int s0 = 0, s1 = 1;
    agent.observe(tr(s0, 0, 1.0, s1, false, true), rng);
    CHECK(agent.transition_model(0, 0, 1) == 0.5);
  }
}

TEST_CASE("greedy ties are broken uniformly at random, ε-greedy explores") {
  loca::TabularModelParams p;
  p.epsilon = 0.0;
  loca::MB1R agent(2, 4, 0.97, p);  // everything tied at 8
  loca::Rng rng(7);
  std::array<int, 4> count{};
  for (int i = 0; i < 40000; ++i) ++count[static_cast<std::size_t>(agent.act(0, rng))];
  for (int c : count) CHECK(std::abs(c / 40000.0 - 0.25) < 0.011);  // 5 standard errors
  const auto policy = agent.evaluation_policy();
  CHECK(policy.greedy_actions(0).size() == 4);
  // A strict best action is always chosen by the frozen policy, and with ε = 0.1 by the
  // behaviour 92.5 % of the time.
  loca::TabularModelParams q;
  q.alpha = 1.0;
  loca::MB1R b(2, 4, 0.97, q);
  const int s0 = 0, s1 = 1;
  b.observe(tr(s0, 2, 9.0, s1, true), rng);  // r̂(0,2) = 9 > 8
  const auto pol = b.evaluation_policy();
  for (int i = 0; i < 100; ++i) CHECK(pol(0, rng) == 2);
  int greedy = 0;
  for (int i = 0; i < 40000; ++i) greedy += b.act(0, rng) == 2 ? 1 : 0;
  CHECK(std::abs(greedy / 40000.0 - 0.925) < 0.0066);  // 5 standard errors
}

TEST_CASE("Sarsa(λ) traces on hand-computed episodes") {
  loca::SarsaParams p;
  p.alpha = 0.5;
  p.lambda = 0.5;
  p.initial_value = 1.0;
  p.epsilon = 0.0;
  const double g = 0.5;
  loca::Rng rng(8);
  const int s0 = 0, s1 = 1;
  SUBCASE("dutch: two states, matches the true-online TD(λ) recursion") {
    loca::SarsaLambda agent(2, 1, g, p);
    agent.begin_episode(s0, rng);
    CHECK(agent.act(s0, rng) == 0);
    agent.observe(tr(s0, 0, 1.0, s1), rng);
    CHECK(agent.q(0, 0) == 1.25);
    CHECK(agent.trace(0, 0) == 0.125);
    agent.observe(tr(s1, 0, 2.0, s1, true), rng);
    CHECK(agent.q(0, 0) == 1.375);
    CHECK(agent.q(1, 0) == 1.5);
  }
  SUBCASE("revisiting a state tells the three traces apart") {
    for (auto [trace, expected] : {std::pair{loca::Trace::dutch, 1.4375}, std::pair{loca::Trace::accumulating, 1.53125},
                                   std::pair{loca::Trace::replacing, 1.375}}) {
      p.trace = trace;
      loca::SarsaLambda agent(1, 1, g, p);
      agent.begin_episode(s0, rng);
      agent.observe(tr(s0, 0, 0.0, s0), rng);
      CHECK(agent.q(0, 0) == 0.75);
      agent.observe(tr(s0, 0, 2.0, s0, true), rng);
      CHECK(agent.q(0, 0) == expected);
    }
  }
  SUBCASE("a cut bootstraps from Q(S',A'); the next episode starts with zero traces") {
    p.trace = loca::Trace::accumulating;
    loca::SarsaLambda agent(2, 1, g, p);
    agent.begin_episode(s0, rng);
    agent.observe(tr(s0, 0, 0.0, s1, false, /*truncated=*/true), rng);
    CHECK(agent.q(0, 0) == 1.0 + 0.5 * (0 + g * 1.0 - 1.0));  // bootstrapped, not a terminal
    agent.begin_episode(s1, rng);
    CHECK(agent.trace(0, 0) == 0.0);
  }
}

TEST_CASE("bad parameters are rejected with loca::Error") {
  loca::TabularModelParams p;
  p.alpha = 0.0;
  CHECK_THROWS_AS(loca::MB1R(4, 4, 0.9, p), loca::Error);
  CHECK_THROWS_AS(loca::MB1R(0, 4, 0.9), loca::Error);
  CHECK_THROWS_AS(loca::MB1R(4, 4, 1.5), loca::Error);
  loca::SarsaParams s;
  s.lambda = 2;
  CHECK_THROWS_AS(loca::SarsaLambda(4, 4, 0.9, s), loca::Error);
}
