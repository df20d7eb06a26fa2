// Exploration: the action distribution of every agent's ε-greedy behaviour. With greedy set G,
// action a has probability ε/k + (1 − ε)·[a in G]/|G|; each frequency of n draws must lie within
// 5 standard errors, sqrt(p (1 − p) / n), of it (a draw beyond has probability below 1e-6; the
// seeds are fixed, so the test is deterministic). ε = 1 catches an exploratory draw that misses
// an action; ε = 0.4 with a strict greedy action catches a wrong mixture.
#include <doctest/doctest.h>

#include <array>
#include <cmath>
#include <set>
#include <vector>

#include "loca.hpp"

namespace {

using MC = loca::MountainCarLoCA;
constexpr int draws = 40000;

template <class Act>
void check_frequencies(Act&& act, const std::vector<double>& p) {
  std::vector<int> count(p.size(), 0);
  for (int i = 0; i < draws; ++i) ++count.at(static_cast<std::size_t>(act()));
  for (std::size_t a = 0; a < p.size(); ++a) {
    CAPTURE(a);
    const double f = count[a] / double(draws), se = std::sqrt(p[a] * (1 - p[a]) / draws);
    CHECK(std::abs(f - p[a]) <= 5 * se + 1e-12);
  }
}

/// The probabilities of ε-greedy over `k` actions with greedy set `greedy`.
std::vector<double> epsilon_greedy(double epsilon, int k, const std::set<int>& greedy) {
  std::vector<double> p(static_cast<std::size_t>(k), epsilon / k);
  for (int a : greedy) p[static_cast<std::size_t>(a)] += (1 - epsilon) / static_cast<double>(greedy.size());
  return p;
}

const MC::Observation s0{-0.5, 0.01}, s1{-0.49, 0.012};

/// One rewarding transition from s0 with action 0, cut after it: afterwards action 0 is the
/// strictly greedy action at s0 of every linear agent (its reward model or values saw it).
template <class Agent>
void reward_action_0(Agent& agent) {
  loca::Rng rng(5);
  agent.begin_episode(s0, rng);
  (void)agent.act(s0, rng);
  agent.observe(loca::Transition<MC::Observation, int>(s0, 0, 1.0, s1, false, true), rng);
}

/// The greedy set at s0: the actions an ε = 0 copy takes there.
template <class Agent>
std::set<int> greedy_set(Agent agent) {
  loca::Rng rng(6);
  std::set<int> g;
  for (int i = 0; i < 200; ++i) g.insert(agent.act(s0, rng));
  return g;
}

template <class Make>
void check_linear(Make make) {
  SUBCASE("ε = 1: every action equally often") {
    auto agent = make(1.0);
    loca::Rng rng(7);
    check_frequencies([&] { return agent.act(s0, rng); }, epsilon_greedy(1.0, 3, {0, 1, 2}));
  }
  SUBCASE("ε = 0.4 with a strictly greedy action") {
    auto greedy = make(0.0), agent = make(0.4);
    reward_action_0(greedy);
    reward_action_0(agent);
    const std::set<int> g = greedy_set(greedy);
    CHECK(g == std::set<int>{0});
    loca::Rng rng(8);
    check_frequencies([&] { return agent.act(s0, rng); }, epsilon_greedy(0.4, 3, g));
  }
}

}  // namespace

TEST_CASE("exploration: linear Sarsa(λ)") {
  check_linear([](double epsilon) {
    loca::LinearSarsaParams p;
    p.epsilon = epsilon;
    return loca::LinearSarsaLambda(loca::mountaincar_tile_coder<10, 10>(), 3, 0.99, p);
  });
}

TEST_CASE("exploration: linear Dyna (prioritized sweeping) and adaptive linear Dyna") {
  const auto params = [](double epsilon) {
    loca::LinearDynaParams p;
    p.epsilon = epsilon;
    p.buffer = 1000;
    return p;
  };
  using Coder = decltype(loca::mountaincar_tile_coder<5, 14>());
  SUBCASE("linear Dyna") {
    check_linear([&](double e) { return loca::PrioritizedLinearDyna<Coder>(loca::mountaincar_tile_coder<5, 14>(), 3, 0.99, params(e)); });
  }
  SUBCASE("adaptive linear Dyna") {
    check_linear([&](double e) { return loca::AdaptiveLinearDyna<Coder>(loca::mountaincar_tile_coder<5, 14>(), 3, 0.99, params(e)); });
  }
}

TEST_CASE("exploration: nonlinear Dyna Q") {
  // Freshly initialised networks: q(s0, ·) has one strictly greatest action.
  for (const double epsilon : {1.0, 0.5, 0.0}) {
    CAPTURE(epsilon);
    loca::NonlinearDynaParams p;
    p.epsilon = epsilon;
    loca::NonlinearDynaQ<float> agent(loca::Rng::stream(1, 0, loca::Stream::initialisation), 0.99, p);
    loca::Rng tie(9), rng(10);
    const int g = agent.greedy_action(s0, tie);
    check_frequencies([&] { return agent.act(s0, rng); }, epsilon_greedy(epsilon, 3, {g}));
  }
}
