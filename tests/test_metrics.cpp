// The numbers a verdict rests on, pinned where they are known in closed form: the discounted
// return of evaluate_policy, the top-terminal fraction of every evaluation and the LoCA regret
// over the whole of phase 3, with scripted policies on the deterministic GridWorldLoCA.
#include <doctest/doctest.h>

#include <vector>

#include "loca.hpp"

namespace {

// A scripted episode: rewards[k] on step k; the last step terminates in `terminal`, or, with
// Terminal::none, is cut (truncated) by the step cap.
struct Script {
  using Observation = int;
  using Action = int;
  using State = int;
  std::vector<double> rewards;
  loca::Terminal terminal = loca::Terminal::none;
  double gamma = 0.5;
  int k = 0;
  loca::Task task_ = loca::Task::A;
  int reset(loca::Start, loca::Rng&) { return k = 0; }
  loca::StepResult<int> step(int, loca::Rng&) {
    loca::StepResult<int> r;
    r.reward = rewards[static_cast<std::size_t>(k)];
    r.observation = ++k;
    const bool last = k == static_cast<int>(rewards.size());
    r.terminated = last && terminal != loca::Terminal::none;
    r.truncated = last && terminal == loca::Terminal::none;
    r.terminal = r.terminated ? terminal : loca::Terminal::none;
    return r;
  }
  void set_task(loca::Task t) { task_ = t; }
  loca::Task task() const { return task_; }
  double discount() const { return gamma; }
  int state() const { return k; }
  bool in_t1_zone(int) const { return false; }
};
static_assert(loca::Environment<Script>);

struct Any {
  int operator()(int, loca::Rng&) const { return 0; }
};

}  // namespace

TEST_CASE("evaluate_policy: the discounted return of a scripted episode, terminated or cut") {
  loca::Rng rng(1);
  int hits = -1;
  // Powers of two: every sum below is exact. Undiscounted, the first would be 1 + 2 + 4 = 7.
  Script terminates{{1.0, 2.0, 4.0}, loca::Terminal::T1};
  CHECK(loca::evaluate_policy(terminates, Any{}, loca::Start::evaluation, 3, rng, &hits) == 1.0 + 0.5 * 2.0 + 0.25 * 4.0);
  CHECK(hits == 3);  // T1 is task A's top terminal
  terminates.set_task(loca::Task::B);
  loca::evaluate_policy(terminates, Any{}, loca::Start::evaluation, 3, rng, &hits);
  CHECK(hits == 0);  // task B's is T2
  Script cut{{1.0, 1.0, 1.0, 1.0}, loca::Terminal::none};
  CHECK(loca::evaluate_policy(cut, Any{}, loca::Start::evaluation, 2, rng, &hits) == 1.875);
  CHECK(hits == 0);  // a cut episode reaches no terminal
  Script ends_in_t2{{0.0, 0.0, 2.0}, loca::Terminal::T2, 0.75};
  ends_in_t2.set_task(loca::Task::B);
  CHECK(loca::evaluate_policy(ends_in_t2, Any{}, loca::Start::evaluation, 1, rng, &hits) == 0.5625 * 2.0);
  CHECK(hits == 1);
}

namespace {

// Heads for T1 (always right) or for T2 (always left) in its evaluations; trains nothing. With
// `switch_after` >= 0, it heads for T1 until it has seen `switch_after` training steps, then for T2.
struct Scripted {
  bool right = true;
  long long switch_after = -1;
  long long steps = 0;
  void begin_episode(int, loca::Rng&) {}
  int act(int, loca::Rng& rng) { return rng.integer(4); }
  void observe(const loca::Transition<int, int>&, loca::Rng&) { ++steps; }
  struct Policy {
    int action;
    int operator()(int, loca::Rng&) const { return action; }
  };
  Policy evaluation_policy() const {
    const bool r = switch_after >= 0 ? steps < switch_after : right;
    return {r ? loca::GridWorldLoCA::right : loca::GridWorldLoCA::left};
  }
};

loca::Schedule schedule() {
  loca::Schedule s;
  s.phases = loca::loca_phases(1000, 500, 500);
  s.eval_interval = 100;
  s.eval_episodes = 4;
  s.top_terminal_episodes = 10;
  return s;
}

std::vector<loca::Evaluation> run(Scripted agent) {
  loca::Experiment exp(loca::GridWorldLoCA(0.0), agent, schedule(), 1, 0);
  exp.run();
  return exp.evaluations();
}

}  // namespace

TEST_CASE("top-terminal fraction: 1 where the policy reaches the task's better terminal, else 0") {
  // From columns 10-14 the deterministic grid takes at most 15 steps to either edge, inside the
  // 40-step cut-off, so every one of the 10 episodes ends where the policy heads.
  for (const bool right : {true, false}) {
    CAPTURE(right);
    const auto ev = run(Scripted{right});
    REQUIRE(ev.size() == 21);  // before training, then every 100 of 2,000 steps
    for (const auto& e : ev) {
      CAPTURE(e.step);
      const bool top = e.phase == 1 ? right : !right;  // task A: T1 is the better; task B: T2
      CHECK(e.top_terminal_fraction == (top ? 1.0 : 0.0));
    }
  }
}

TEST_CASE("LoCA regret: the area above phase 3's top-terminal fractions, in steps") {
  const auto regret = [](const std::vector<loca::Evaluation>& ev) {
    return loca::stats::loca_regret(ev, 3, schedule().eval_interval);
  };
  // Phase 3 holds the evaluations at steps 1,600 to 2,000 (the one at 1,500 closes phase 2).
  CHECK(regret(run(Scripted{false})) == 0.0);             // adapted: heads for T2 throughout
  CHECK(regret(run(Scripted{true})) == 5 * 100.0);        // never adapts: all 5 miss
  CHECK(regret(run(Scripted{true, 1750})) == 2 * 100.0);  // heads for T1 at steps 1,600 and 1,700
  // Over runs, as the study's table reports it: the mean and its standard error.
  const loca::RunResult a{"m", 0, run(Scripted{true, 1750}), 0.0, {}}, b{"m", 1, run(Scripted{true}), 0.0, {}};
  const std::vector<const loca::RunResult*> runs{&a, &b};
  const auto m = loca::summarize("m", runs, schedule(), [](loca::Task) { return 1.0; });
  CHECK(m.loca_regret == 350.0);
  CHECK(m.loca_regret_stderr == doctest::Approx(150.0));  // sample s.d. 212.1 over sqrt(2)
}

namespace {

// Rewards each step with the action taken; an episode is 3 steps, then cut.
struct Echo {
  using Observation = int;
  using Action = int;
  using State = int;
  int k = 0, resets = 0;
  loca::Task task_ = loca::Task::A;
  int reset(loca::Start, loca::Rng&) { k = 0; return 100 + resets++; }  // each reset shows a new observation
  loca::StepResult<int> step(int a, loca::Rng&) {
    loca::StepResult<int> r;
    r.reward = a;
    r.observation = ++k;
    r.truncated = k == 3;
    return r;
  }
  void set_task(loca::Task t) { task_ = t; }
  loca::Task task() const { return task_; }
  double discount() const { return 0.5; }
  int state() const { return k; }
  bool in_t1_zone(int) const { return false; }
};
static_assert(loca::Environment<Echo>);

// Acts with its step count since begin_episode (0, 1, 2 in every episode), as a planner's belief is
// the episode's own; it records the observations begin_episode was given.
struct Counting {
  int t = 0;
  std::vector<int> starts;
  void begin_episode(int o, loca::Rng&) { t = 0; starts.push_back(o); }
  int operator()(int, loca::Rng&) { return t++; }
};
static_assert(loca::EpisodicPolicy<Counting, Echo> && loca::Policy<Counting, Echo>);
static_assert(!loca::StatelessPolicy<Counting, Echo>);
static_assert(loca::StatelessPolicy<Any, Echo> && !loca::EpisodicPolicy<Any, Echo>);

// Trains nothing; evaluates with a Counting policy.
struct EpisodicAgent {
  void begin_episode(int, loca::Rng&) {}
  int act(int, loca::Rng&) { return 0; }
  void observe(const loca::Transition<int, int>&, loca::Rng&) {}
  Counting evaluation_policy() const { return {}; }
};
static_assert(loca::Agent<EpisodicAgent, Echo>);

}  // namespace

TEST_CASE("an episodic policy is told of every evaluation episode's start and keeps its state within it") {
  loca::Rng rng(1);
  Echo env;
  Counting policy;
  // Actions 0, 1, 2 in each episode: 0 + 0.5 * 1 + 0.25 * 2 = 1. Were the count not reset, the
  // second and third episodes would act 3, 4, 5 and 6, 7, 8 and the mean would be 3.5.
  CHECK(loca::evaluate_policy(env, policy, loca::Start::evaluation, 3, rng) == 1.0);
  CHECK(policy.starts == std::vector<int>{100, 101, 102});
  // Through the protocol: the evaluation policy is a fresh mutable copy at every evaluation.
  loca::Schedule s;
  s.phases = loca::loca_phases(6, 3, 3);
  s.eval_interval = 3;
  s.eval_episodes = 2;
  loca::Experiment exp(Echo{}, EpisodicAgent{}, s, 1, 0);
  exp.run();
  REQUIRE(exp.evaluations().size() == 5);
  for (const auto& e : exp.evaluations()) CHECK(e.mean_return == 1.0);
}
