// One method through the LoCA protocol: mb-1-r on GridWorldLoCA, one run, printed per phase.
#include <cstdio>

#include "loca.hpp"

int main() {
  loca::GridWorldLoCA env;  // 4x25 grid, stochasticity 0.25, discount 0.97
  loca::MB1R agent(env.num_states(), env.num_actions(), env.discount());
  loca::Experiment exp(env, agent, loca::gridworld_schedule(), /*seed=*/1, /*run=*/0);
  while (!exp.done()) exp.step();  // trains, evaluates every 500 steps, switches phases

  const double optimal[] = {loca::optimal_return(env, loca::Task::A), loca::optimal_return(env, loca::Task::B)};
  for (int phase = 1; phase <= 3; ++phase) {
    const double end = loca::stats::phase_end_return(exp.evaluations(), phase, 5);
    const double best = optimal[phase == 1 ? 0 : 1];
    std::printf("phase %d: return %.3f of optimal %.3f (%.0f%%)\n", phase, end, best, 100 * end / best);
  }
}
