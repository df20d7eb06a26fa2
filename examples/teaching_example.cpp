// Does my agent adapt? The LoCA test (Section 2.3 of the paper) for an agent of your own,
// beside one of the library's.
//
// The protocol trains an agent in three phases without telling it when a phase changes:
//   phase 1  task A (T1 pays 4, T2 pays 2), episodes start anywhere: learn the task;
//   phase 2  task B (T1 now pays 1), episodes start only in the T1-zone, from which T2 cannot
//            be reached: the agent sees T1's reward drop but never sees T2 again;
//   phase 3  task B, episodes start anywhere again.
// Every 500 steps learning is frozen and the greedy policy is evaluated from everywhere. An agent
// is *adaptive* if it is near-optimal (>= 90 % of the optimal return) at the end of phase 1 and
// still at the end of phase 2: it must work out, from the change at T1 alone, that T2 is now the
// better terminal. A model-based agent can (its model still knows T2's reward); a model-free one
// cannot, since phase 2 never shows it the states whose values must change.
#include <cstdio>

#include "loca.hpp"

// Your agent: tabular Q-learning, ε-greedy, with optimistic initial values. What the protocol
// asks of an agent is the loca::Agent concept: begin_episode, act, observe, evaluation_policy.
// Every random draw comes from the generator it is handed, so a seed gives the same run anywhere.
class QLearning {
 public:
  QLearning(int states, int actions, double discount)
      : states_(states), actions_(actions), gamma_(discount), q_(static_cast<std::size_t>(states * actions), 4.0) {}

  void begin_episode(int /*state*/, loca::Rng& /*rng*/) {}

  int act(int s, loca::Rng& rng) {
    if (rng.uniform() < epsilon_) return rng.integer(actions_);
    return greedy(s, rng);
  }

  // A terminal's value is 0; a cut episode (truncated) is not a terminal, so it bootstraps.
  void observe(const loca::Transition<int, int>& t, loca::Rng& /*rng*/) {
    double target = t.reward;
    if (!t.terminated) target += gamma_ * q(t.next_observation, argmax(t.next_observation));
    double& v = q_[index(t.observation, t.action)];
    v += alpha_ * (target - v);
  }

  // The frozen greedy policy that evaluations run (ties broken at random).
  loca::TabularGreedyPolicy evaluation_policy() const {
    return loca::TabularGreedyPolicy(states_, actions_, [this](int s, int a) { return q(s, a); });
  }

 private:
  std::size_t index(int s, int a) const { return static_cast<std::size_t>(s * actions_ + a); }
  double q(int s, int a) const { return q_[index(s, a)]; }
  // The first action of highest value.
  int argmax(int s) const {
    int best = 0;
    for (int a = 1; a < actions_; ++a) best = q(s, a) > q(s, best) ? a : best;
    return best;
  }
  // An action of highest value, ties broken uniformly at random.
  int greedy(int s, loca::Rng& rng) const {
    const double best = q(s, argmax(s));
    int ties = 0;
    for (int a = 0; a < actions_; ++a) ties += q(s, a) == best ? 1 : 0;
    int k = ties == 1 ? 0 : rng.integer(ties);
    for (int a = 0; a < actions_; ++a)
      if (q(s, a) == best && k-- == 0) return a;
    return argmax(s);  // not reached: the k-th tie exists
  }

  int states_, actions_;
  double gamma_, alpha_ = 0.3, epsilon_ = 0.1;
  std::vector<double> q_;
};
static_assert(loca::Agent<QLearning, loca::GridWorldLoCA>, "QLearning must satisfy the protocol's Agent concept");

// Runs one agent through the three phases and prints each phase's end as a fraction of optimal.
template <class Agent>
void test(const char* name, Agent agent) {
  const loca::GridWorldLoCA env;  // the paper's 4 x 25 grid, stochasticity 0.25, discount 0.97
  loca::Experiment exp(env, std::move(agent), loca::gridworld_schedule(), /*seed=*/1, /*run=*/0);
  while (!exp.done()) exp.step();

  const double optimal[] = {loca::optimal_return(env, loca::Task::A), loca::optimal_return(env, loca::Task::B)};
  double fraction[3];
  std::printf("%-12s", name);
  for (int phase = 1; phase <= 3; ++phase) {
    const double end = loca::stats::phase_end_return(exp.evaluations(), phase, /*window=*/5);
    fraction[phase - 1] = end / optimal[phase == 1 ? 0 : 1];
    std::printf("  phase %d: %3.0f%% of optimal", phase, 100 * fraction[phase - 1]);
  }
  std::printf("  -> %s\n", loca::stats::verdict(fraction[0], fraction[1], /*near_optimal=*/0.9).c_str());
}

int main() {
  const loca::GridWorldLoCA env;
  test("mb-1-r", loca::MB1R(env.num_states(), env.num_actions(), env.discount()));  // the library's
  test("Q-learning", QLearning(env.num_states(), env.num_actions(), env.discount()));  // yours
}
