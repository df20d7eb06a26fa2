// Shared by test_planet.cpp and test_dreamer.cpp: a random sequence batch and a reacher with
// short episodes.
#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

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

/// The world-model loss's terms recomputed by hand: Rssm::loss's recursion replayed on a fresh
/// tape with the same draws (a generator seeded `seed`), each term then computed from the
/// networks' outputs in plain Eigen. Observation and reward: the mean over all B x L steps of
/// 1/2 |x - prediction|^2. KL: PlaNet's (Gaussian) mean over all steps and columns of
/// max(KL, free nats); DreamerV2's (categorical) max(mean KL, free nats), whose value balancing
/// leaves as it is. `per_column` receives each step's and column's KL.
struct HandTerms {
  double observation = 0, reward = 0, kl = 0;
  std::vector<double> per_column;
};
template <class Model>
HandTerms hand_loss_terms(Model& model, const loca::SequenceBatch<double>& batch, double free_nats, std::uint64_t seed) {
  namespace nn = loca::nn;
  constexpr bool categorical = Model::latent == loca::RssmLatent::categorical;
  const int B = batch.batch, L = batch.length;
  nn::Tape<double> t;
  loca::Rng rng(seed);
  const nn::Var e = model.encode(t, t.constant(batch.observations));
  nn::Var h = t.constant(Eigen::MatrixXd::Zero(Model::H, B)), z = t.constant(Eigen::MatrixXd::Zero(Model::Z, B));
  HandTerms out;
  const auto softmax = [](const Eigen::VectorXd& l) {
    const Eigen::ArrayXd x = (l.array() - l.maxCoeff()).exp();
    return Eigen::ArrayXd(x / x.sum());
  };
  for (int s = 0; s < L; ++s) {
    h = model.transition(t, h, z, t.constant(batch.actions.middleCols(s * B, B)));
    Eigen::MatrixXd kl_step(1, B);
    if constexpr (categorical) {
      const Eigen::MatrixXd p = t.value(model.prior_stats(t, h));
      const nn::Var qv = model.posterior_stats(t, h, t.slice_cols(e, s * B, B));
      const Eigen::MatrixXd q = t.value(qv);
      z = t.sample_onehot(qv, Model::K, rng);
      for (int b = 0; b < B; ++b) {
        double k = 0;
        for (int v = 0; v < Model::Z / Model::K; ++v) {
          const Eigen::ArrayXd pq = softmax(q.col(b).segment(v * Model::K, Model::K));
          const Eigen::ArrayXd pp = softmax(p.col(b).segment(v * Model::K, Model::K));
          k += (pq * (pq / pp).log()).sum();
        }
        kl_step(0, b) = k;
      }
    } else {
      const auto [pm, ps] = model.prior(t, h);
      const auto [qm, qs] = model.posterior(t, h, t.slice_cols(e, s * B, B));
      z = t.sample_gaussian(qm, qs, rng);
      const Eigen::ArrayXXd mp = t.value(pm), sp = t.value(ps), mq = t.value(qm), sq = t.value(qs);
      kl_step = ((sp / sq).log() + (sq.square() + (mq - mp).square()) / (2 * sp.square()) - 0.5).colwise().sum().matrix();
    }
    const nn::Var hz = t.concat_rows(h, z);
    const Eigen::MatrixXd dec = t.value(model.decode(t, hz)), rew = t.value(model.predict_reward(t, hz));
    out.observation += 0.5 * (dec - batch.observations.middleCols(s * B, B)).squaredNorm();
    out.reward += 0.5 * (rew - batch.rewards.middleCols(s * B, B)).squaredNorm();
    for (int b = 0; b < B; ++b) out.per_column.push_back(kl_step(0, b));
  }
  const double n = static_cast<double>(B) * L;
  out.observation /= n;
  out.reward /= n;
  if constexpr (categorical) {
    double mean = 0;
    for (const double k : out.per_column) mean += k / n;
    out.kl = std::max(mean, free_nats);
  } else {
    for (const double k : out.per_column) out.kl += std::max(k, free_nats) / n;
  }
  return out;
}

/// A ReacherLoCA with 10-decision episodes: replay tests need many short episodes.
struct ShortEpisodes : loca::ReacherDefaults {
  static constexpr int episode_steps = 20;
};
using ShortEnv = loca::ReacherLoCA<ShortEpisodes>;
}  // namespace rssm_fixtures
