// Shared by test_planet.cpp and test_dreamer.cpp: a random sequence batch and a reacher with
// short episodes.
#pragma once

#include "loca.hpp"

namespace rssm_fixtures {
/// B sequences of L steps: observations and actions uniform in [-1, 1], rewards in [0, 4].
inline loca::SequenceBatch<double> random_batch(int inputs, int B, int L, loca::Rng& rng) {
  loca::SequenceBatch<double> b;
  b.batch = B;
  b.length = L;
  b.observations.resize(inputs, B * L);
  b.actions.resize(2, B * L);
  b.rewards.resize(1, B * L);
  for (Eigen::Index i = 0; i < b.observations.size(); ++i) b.observations.data()[i] = rng.uniform(-1, 1);
  for (Eigen::Index i = 0; i < b.actions.size(); ++i) b.actions.data()[i] = rng.uniform(-1, 1);
  for (Eigen::Index i = 0; i < b.rewards.size(); ++i) b.rewards.data()[i] = rng.uniform(0, 4);
  return b;
}

/// A ReacherLoCA with 10-decision episodes: replay tests need many short episodes.
struct ShortEpisodes : loca::ReacherDefaults {
  static constexpr int episode_steps = 20;
};
using ShortEnv = loca::ReacherLoCA<ShortEpisodes>;
}  // namespace rssm_fixtures
