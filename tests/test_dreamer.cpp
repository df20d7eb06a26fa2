// DreamerV2 (Section 4 and Appendix B of the paper): the categorical KL with balancing and free
// nats, the straight-through estimator and the lambda-return against hand-computed numbers; the
// categorical RSSM's KL term against a direct computation; the actor's and critic's gradients
// against central finite differences; behaviour learned in imagination reaching a known optimum;
// the update cadence, the replay variants, save and resume, a phase lengthened while it runs or
// at its end, and a diverging run.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <sstream>
#include <string>
#include <vector>

#include "../bench/rssm_agents.hpp"
#include "loca.hpp"
#include "rssm_fixtures.hpp"

namespace nn = loca::nn;
using Eigen::MatrixXd;

namespace {
struct TinyCategorical : loca::RssmDefaults {
  using Scalar = double;
  static constexpr int deterministic = 5, stochastic = 3, classes = 4, hidden = 6, embedding = 5, head_layers = 2,
                       head_units = 7;
  static constexpr nn::ActivationKind activation = nn::ActivationKind::elu;
  static constexpr loca::RssmLatent latent = loca::RssmLatent::categorical;
  static constexpr int behaviour_layers = 2, behaviour_units = 6;
};
struct TinyCategoricalFloat : TinyCategorical {
  using Scalar = float;
  static constexpr int deterministic = 16, stochastic = 4, classes = 4, hidden = 16, embedding = 16, head_units = 16,
                       behaviour_units = 16;
};

using rssm_fixtures::random_batch, rssm_fixtures::ShortEnv;
using TinyDreamer = loca::DreamerV2<TinyCategoricalFloat, ShortEnv>;

loca::DreamerV2Params tiny_params() {
  loca::DreamerV2Params p;
  p.batch = 4;
  p.length = 6;
  p.horizon = 4;
  p.train_every = 5;
  p.pretrain = 3;
  p.seed_episodes = 3;
  return p;
}

const double ln2 = std::log(2.0), ln3 = std::log(3.0);
}  // namespace

TEST_CASE("categorical KL with balancing 0.8 and free nats, against hand-computed numbers") {
  // Column 0: posterior softmax(0, ln 2, ln 3) = (1/6, 1/3, 1/2), prior uniform; column 1 the reverse.
  MatrixXd post(3, 2), prior(3, 2);
  post << 0, 0, ln2, 0, ln3, 0;
  prior << 0, 0, 0, ln2, 0, ln3;
  const double kl0 = (1.0 / 6) * std::log(0.5) + 0.5 * std::log(1.5);  // sum p log(p / q) = 0.0872
  const double kl1 = (std::log(2.0) + std::log(2.0 / 3.0)) / 3.0;      // 0.0959
  for (const double free : {0.09, 0.1}) {
    CAPTURE(free);
    nn::Tape<double> t;
    const auto p = t.input(post), q = t.input(prior);
    const auto loss = nn::kl_balanced_categorical(t, p, q, 3, {.balance = 0.8, .free_nats = free});
    t.backward(loss);
    const double mean = (kl0 + kl1) / 2;  // 0.09155
    if (free < mean) {
      CHECK(t.value(loss)(0, 0) == doctest::Approx(mean).epsilon(1e-12));
      // d KL / d prior logits = q - p per column, halved by the mean, 0.8 of it to the prior.
      CHECK(t.grad(q)(0, 0) == doctest::Approx(0.8 * (1.0 / 3 - 1.0 / 6) / 2).epsilon(1e-12));
      CHECK(t.grad(q)(1, 0) == doctest::Approx(0.0).epsilon(1e-12));
      CHECK(t.grad(q)(2, 0) == doctest::Approx(0.8 * (1.0 / 3 - 0.5) / 2).epsilon(1e-12));
      CHECK(t.grad(q)(0, 1) == doctest::Approx(0.8 * (1.0 / 6 - 1.0 / 3) / 2).epsilon(1e-12));
      CHECK(std::abs(t.grad(p)(0, 0)) > 1e-3);  // the posterior gets its 0.2 too
    } else {
      CHECK(t.value(loss)(0, 0) == 0.1);  // floored: no gradient
      CHECK(t.grad(q).cwiseAbs().maxCoeff() == 0.0);
      CHECK(t.grad(p).cwiseAbs().maxCoeff() == 0.0);
    }
  }
}

TEST_CASE("straight-through one-hot: the value is a one-hot, the gradient softmax's, by hand") {
  // softmax(0, ln 2, ln 3) = (1/6, 1/3, 1/2); loss = sum_k w_k onehot_k with w = (1, 2, 3):
  // d loss / d logit_k = p_k (w_k - sum_j p_j w_j), sum p w = 7/3.
  MatrixXd logits(3, 1);
  logits << 0, ln2, ln3;
  MatrixXd w(3, 1);
  w << 1, 2, 3;
  nn::Tape<double> t;
  loca::Rng rng(3);
  const auto x = t.input(logits);
  const auto s = t.sample_onehot(x, 3, rng);
  t.backward(t.sum(t.mul(s, t.constant(w))));
  CHECK(t.value(s).sum() == 1.0);
  CHECK((t.value(s).array() == 0.0 || t.value(s).array() == 1.0).all());
  CHECK(t.grad(x)(0, 0) == doctest::Approx((1.0 / 6) * (1 - 7.0 / 3)).epsilon(1e-12));
  CHECK(t.grad(x)(1, 0) == doctest::Approx((1.0 / 3) * (2 - 7.0 / 3)).epsilon(1e-12));
  CHECK(t.grad(x)(2, 0) == doctest::Approx(0.5 * (3 - 7.0 / 3)).epsilon(1e-12));
}

TEST_CASE("lambda-returns against hand-computed numbers") {
  // r = (1, 2, 3), v = (0.5, 1, 1.5, 2), gamma 0.9.
  const auto returns = [](double lambda) {
    nn::Tape<double> t;
    std::vector<nn::Var> r, v;
    for (double x : {1.0, 2.0, 3.0}) r.push_back(t.constant(MatrixXd::Constant(1, 2, x)));
    for (double x : {0.5, 1.0, 1.5, 2.0}) v.push_back(t.constant(MatrixXd::Constant(1, 2, x)));
    std::vector<double> out;
    for (const auto R : loca::lambda_returns(t, r, v, 0.9, lambda)) out.push_back(t.value(R)(0, 1));
    return out;
  };
  // lambda 0.8: R2 = 3 + 0.9 * 2 = 4.8; R1 = 2 + 0.9 (0.2 * 1.5 + 0.8 * 4.8) = 5.726;
  // R0 = 1 + 0.9 (0.2 * 1 + 0.8 * 5.726) = 5.30272.
  const auto a = returns(0.8);
  CHECK(a[2] == doctest::Approx(4.8).epsilon(1e-14));
  CHECK(a[1] == doctest::Approx(5.726).epsilon(1e-14));
  CHECK(a[0] == doctest::Approx(5.30272).epsilon(1e-14));
  CHECK(returns(1.0)[0] == doctest::Approx(1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 2).epsilon(1e-14));  // Monte Carlo
  CHECK(returns(0.0)[0] == doctest::Approx(1 + 0.9 * 1).epsilon(1e-14));                          // one step
  nn::Tape<double> t;
  CHECK_THROWS_WITH(loca::lambda_returns<double>(t, {t.constant(MatrixXd::Zero(1, 1))}, {}, 0.9, 0.9),
                    doctest::Contains("n rewards and n + 1 values"));
}

namespace {
/// The gradients of `store`'s parameters whose names start with `prefix`.
Eigen::VectorXd grads_of(const nn::Parameters<double>& store, const std::string& prefix) {
  std::vector<double> g;
  auto& s = const_cast<nn::Parameters<double>&>(store);
  for (int i = 0; i < s.count(); ++i)
    if (s.name({i}).rfind(prefix, 0) == 0) {
      const auto m = s.grad({i});
      g.insert(g.end(), m.data(), m.data() + m.size());
    }
  return Eigen::Map<Eigen::VectorXd>(g.data(), static_cast<Eigen::Index>(g.size()));
}
}  // namespace

TEST_CASE("rssm, categorical: the KL term is the mean over all steps of the KL of its logits, then floored") {
  using Model = loca::Rssm<TinyCategorical, 4>;
  static_assert(Model::Z == 12 && Model::stats == 12 && Model::K == 4);
  loca::Rng init(5), data(6);
  Model model(init);
  const int B = 2, L = 3;
  const auto batch = random_batch(4, B, L, data);
  const auto terms_with = [&](double free, double balance, nn::Tape<double>& t) {
    loca::Rng rng(7);
    return model.loss(t, batch, {1.0, free, balance}, rng);
  };
  // The KL by hand from the same logits: the loss's recursion replayed with the same draws.
  double kl = 0;
  std::vector<double> step_kl;  // each step's KL, the mean over its B columns
  {
    nn::Tape<double> t;
    loca::Rng rng(7);
    const auto e = model.encode(t, t.constant(batch.observations));
    auto h = t.constant(MatrixXd::Zero(Model::H, B)), z = t.constant(MatrixXd::Zero(Model::Z, B));
    for (int s = 0; s < L; ++s) {
      h = model.transition(t, h, z, t.constant(batch.actions.middleCols(s * B, B)));
      const MatrixXd p = t.value(model.prior_stats(t, h));
      const auto qv = model.posterior_stats(t, h, t.slice_cols(e, s * B, B));
      const MatrixXd q = t.value(qv);
      z = t.sample_onehot(qv, Model::K, rng);
      step_kl.push_back(0);
      for (int b = 0; b < B; ++b)
        for (int v = 0; v < 3; ++v) {
          const Eigen::VectorXd lq = q.col(b).segment(v * 4, 4), lp = p.col(b).segment(v * 4, 4);
          const Eigen::ArrayXd pq = (lq.array() - lq.maxCoeff()).exp() / (lq.array() - lq.maxCoeff()).exp().sum();
          const Eigen::ArrayXd pp = (lp.array() - lp.maxCoeff()).exp() / (lp.array() - lp.maxCoeff()).exp().sum();
          kl += (pq * (pq / pp).log()).sum() / (B * L);
          step_kl.back() += (pq * (pq / pp).log()).sum() / B;
        }
    }
  }
  REQUIRE(kl > 1e-4);
  // The floor applies to the mean over all steps, not to each step: with free nats between the
  // smallest step's KL and the mean, the term is the mean itself.
  REQUIRE(step_kl.size() == static_cast<std::size_t>(L));
  const double smallest = *std::min_element(step_kl.begin(), step_kl.end());
  REQUIRE(smallest < kl - 1e-6);
  {
    nn::Tape<double> t;
    const auto terms = terms_with((smallest + kl) / 2, 0.8, t);
    CHECK(t.value(terms.kl)(0, 0) == doctest::Approx(kl).epsilon(1e-12));
  }
  nn::Tape<double> t1;
  const auto a = terms_with(0.0, 0.8, t1);
  CHECK(t1.value(a.kl)(0, 0) == doctest::Approx(kl).epsilon(1e-12));
  CHECK(a.h.size() == static_cast<std::size_t>(L));
  // Balancing: the prior's layers get 0.8 of the KL gradient with balance 0.8, and all of it with
  // 0.5, which is no balancing (DreamerV2's kl_loss takes the plain KL there).
  model.parameters().zero_grad();
  t1.backward(a.kl);
  const Eigen::VectorXd g08 = grads_of(model.parameters(), "rssm.prior");
  nn::Tape<double> t2;
  const auto b = terms_with(0.0, 0.5, t2);
  model.parameters().zero_grad();
  t2.backward(b.kl);
  const Eigen::VectorXd g05 = grads_of(model.parameters(), "rssm.prior");
  REQUIRE(g05.cwiseAbs().maxCoeff() > 1e-6);
  CHECK((g08 - g05 * 0.8).cwiseAbs().maxCoeff() < 1e-12);
  // Free nats above the mean: the term is the floor and passes no gradient.
  nn::Tape<double> t3;
  const auto c = terms_with(kl + 0.5, 0.8, t3);
  CHECK(t3.value(c.kl)(0, 0) == kl + 0.5);
  model.parameters().zero_grad();
  t3.backward(c.kl);
  CHECK(model.parameters().gradients().cwiseAbs().maxCoeff() == 0.0);
  // The total is observation + reward + beta KL.
  CHECK(t3.value(c.total)(0, 0) ==
        doctest::Approx(t3.value(c.observation)(0, 0) + t3.value(c.reward)(0, 0) + t3.value(c.kl)(0, 0)).epsilon(1e-12));
}

TEST_CASE("rssm, categorical: every term of the loss by hand, with DreamerV2's free nats after the mean") {
  using Model = loca::Rssm<TinyCategorical, 4>;
  loca::Rng init(5), data(6);
  Model model(init);
  const auto batch = random_batch(4, 2, 3, data);
  const auto plain = rssm_fixtures::hand_loss_terms(model, batch, 0.0, 7);
  const double smallest = *std::min_element(plain.per_column.begin(), plain.per_column.end());
  REQUIRE(smallest < plain.kl - 1e-3);
  for (const double free : {0.0, (smallest + plain.kl) / 2, plain.kl + 0.25}) {
    CAPTURE(free);
    const auto want = rssm_fixtures::hand_loss_terms(model, batch, free, 7);
    nn::Tape<double> t;
    loca::Rng rng(7);
    const auto terms = model.loss(t, batch, {0.3, free, 0.8}, rng);
    CHECK(t.value(terms.observation)(0, 0) == doctest::Approx(want.observation).epsilon(1e-12));
    CHECK(t.value(terms.reward)(0, 0) == doctest::Approx(want.reward).epsilon(1e-12));
    CHECK(t.value(terms.kl)(0, 0) == doctest::Approx(want.kl).epsilon(1e-12));
    CHECK(t.value(terms.total)(0, 0) == doctest::Approx(want.observation + want.reward + 0.3 * want.kl).epsilon(1e-12));
  }
}

TEST_CASE("rssm, categorical: the KL term is nn::kl_balanced_categorical over all steps' logits, in value and gradient") {
  using Model = loca::Rssm<TinyCategorical, 4>;
  loca::Rng init(5), data(6);
  Model model(init);
  const int B = 2, L = 3;
  const auto batch = random_batch(4, B, L, data);
  const double mean_kl = rssm_fixtures::hand_loss_terms(model, batch, 0.0, 7).kl;
  for (const double free : {0.0, mean_kl / 2}) {
    CAPTURE(free);
    // The shared function on every step's posterior and prior logits side by side (B x L columns).
    nn::Tape<double> t;
    loca::Rng rng(7);
    const auto e = model.encode(t, t.constant(batch.observations));
    auto h = t.constant(MatrixXd::Zero(Model::H, B)), z = t.constant(MatrixXd::Zero(Model::Z, B));
    nn::Var post{}, prior{};
    for (int s = 0; s < L; ++s) {
      h = model.transition(t, h, z, t.constant(batch.actions.middleCols(s * B, B)));
      const auto p = model.prior_stats(t, h), q = model.posterior_stats(t, h, t.slice_cols(e, s * B, B));
      z = t.sample_onehot(q, Model::K, rng);
      post = s == 0 ? q : t.concat_cols(post, q);
      prior = s == 0 ? p : t.concat_cols(prior, p);
    }
    const auto shared = nn::kl_balanced_categorical(t, post, prior, Model::K, {.balance = 0.8, .free_nats = free});
    model.parameters().zero_grad();
    t.backward(shared);
    const Eigen::VectorXd want = model.parameters().gradients();
    nn::Tape<double> t2;
    loca::Rng rng2(7);
    const auto terms = model.loss(t2, batch, {1.0, free, 0.8}, rng2);
    CHECK(t2.value(terms.kl)(0, 0) == doctest::Approx(t.value(shared)(0, 0)).epsilon(1e-12));
    model.parameters().zero_grad();
    t2.backward(terms.kl);
    const Eigen::VectorXd got = model.parameters().gradients();
    REQUIRE(want.cwiseAbs().maxCoeff() > 1e-6);
    CHECK((got - want).cwiseAbs().maxCoeff() <= 1e-12 * want.cwiseAbs().maxCoeff());
  }
}

namespace {
using DoubleDreamer = loca::DreamerV2<TinyCategorical, ShortEnv>;
/// Central differences of f over v's entries against `analytic` (relative 1e-5 or absolute 1e-8).
template <class F>
void check_fd(Eigen::Ref<Eigen::VectorXd> v, const Eigen::VectorXd& analytic, F&& f, const std::string& what) {
  CAPTURE(what);
  int checked = 0;
  for (Eigen::Index i = 0; i < v.size(); ++i) {
    const double keep = v(i), h = 1e-6;
    v(i) = keep + h;
    const double up = f();
    v(i) = keep - h;
    const double down = f();
    v(i) = keep;
    const double fd = (up - down) / (2 * h);
    CAPTURE(i);
    CAPTURE(fd);
    CAPTURE(analytic(i));
    CHECK(std::abs(fd - analytic(i)) <= 1e-5 * std::abs(fd) + 1e-8);
    ++checked;
  }
  CHECK(checked == v.size());
}
}  // namespace

TEST_CASE("dreamerv2: the actor's and the critic's losses' gradients match central finite differences (double)") {
  loca::DreamerV2Params p = tiny_params();
  p.actor_entropy = 0.05;  // large enough to matter in the gradient
  p.discount = 0.9;
  DoubleDreamer agent(loca::Rng(11), p);
  // A prior so sharp that its samples are certain: the straight-through gradient through z is
  // then exactly 0, as the finite differences of the sampled path are, and everything else is
  // smooth (actions, dynamics, rewards, target values, returns, entropy).
  auto& ms = agent.model().parameters();
  for (int i = 0; i < ms.count(); ++i)
    if (ms.name({i}).rfind("rssm.prior.1", 0) == 0) ms.value({i}) *= 1e4;
  // The target critic differs from the critic.
  loca::Rng noise(12);
  for (Eigen::Index i = 0; i < agent.target_critic_parameters().parameters().size(); ++i)
    agent.target_critic_parameters().parameters()(i) += noise.uniform(-0.3, 0.3);
  const int N = 3;
  MatrixXd h0(TinyCategorical::deterministic, N), z0 = MatrixXd::Zero(12, N);
  for (Eigen::Index i = 0; i < h0.size(); ++i) h0.data()[i] = noise.uniform(-1, 1);
  for (int j = 0; j < N; ++j)
    for (int v = 0; v < 3; ++v) z0(v * 4 + (j + v) % 4, j) = 1;
  // The actor sees the imagined features with their gradient stopped: the differences hold
  // them at the unperturbed values.
  std::vector<MatrixXd> inputs;
  nn::Tape<double> t;
  loca::Rng rng(13);
  const auto b = agent.behaviour_loss(t, h0, z0, rng, &inputs);
  REQUIRE(inputs.size() == static_cast<std::size_t>(p.horizon));
  const auto loss = [&](bool actor) {
    nn::Tape<double> u;
    loca::Rng r(13);
    const auto c = agent.behaviour_loss(u, h0, z0, r, nullptr, &inputs);
    return u.value(actor ? c.actor : c.critic)(0, 0);
  };
  CHECK(loss(true) == t.value(b.actor)(0, 0));
  agent.actor_parameters().zero_grad();
  agent.critic_parameters().zero_grad();
  t.backward(b.actor);
  const Eigen::VectorXd da = agent.actor_parameters().gradients();
  CHECK(agent.critic_parameters().gradients().cwiseAbs().maxCoeff() == 0.0);  // the actor's loss leaves the critic
  t.backward(b.critic);
  const Eigen::VectorXd dc = agent.critic_parameters().gradients();
  CHECK((agent.actor_parameters().gradients() - da).cwiseAbs().maxCoeff() == 0.0);  // and the critic's the actor
  REQUIRE(da.cwiseAbs().maxCoeff() > 1e-4);
  REQUIRE(dc.cwiseAbs().maxCoeff() > 1e-4);
  CHECK(b.entropy != 0.0);
  check_fd(agent.actor_parameters().parameters(), da, [&] { return loss(true); }, "actor");
  check_fd(agent.critic_parameters().parameters(), dc, [&] { return loss(false); }, "critic");
}

TEST_CASE("dreamerv2: the actor's entropy estimate is the tanh-normal's entropy on average") {
  // Horizon 2: the estimate averages step 0 only, where every column has the same feature and so
  // the same (mean, std). Closed form: H = log(sqrt(2 pi e) s) + E[log(1 - tanh(u)^2)], u ~ N(m, s),
  // the expectation by Simpson's rule with log(1 - tanh^2 u) = -2 log cosh u.
  loca::DreamerV2Params p = tiny_params();
  p.horizon = 2;
  DoubleDreamer agent(loca::Rng(21), p);
  loca::Rng noise(22);
  const int N = 40000;
  Eigen::VectorXd h(TinyCategorical::deterministic), z = Eigen::VectorXd::Zero(12);
  for (Eigen::Index i = 0; i < h.size(); ++i) h(i) = noise.uniform(-1, 1);
  z(1) = z(4) = z(11) = 1;
  nn::Tape<double> t;
  loca::Rng rng(23);
  const auto b = agent.behaviour_loss(t, h.replicate(1, N), z.replicate(1, N), rng);
  MatrixXd f(h.size() + z.size(), 1);
  f << h, z;
  nn::Tape<double> u;
  const auto d = DoubleDreamer::actor_distribution(u, agent.actor(), agent.actor_parameters(), u.constant(f));
  double expected = 0;
  for (int i = 0; i < 2; ++i) {
    const double m = u.value(d.first)(i, 0), s = u.value(d.second)(i, 0);
    CAPTURE(m);
    CAPTURE(s);
    REQUIRE(s > 0.1);
    const int n = 20000;  // Simpson over m +- 12 s
    const double lo = m - 12 * s, step = 24 * s / n;
    double integral = 0;
    for (int k = 0; k <= n; ++k) {
      const double x = lo + k * step, w = (k == 0 || k == n) ? 1 : (k % 2 ? 4 : 2);
      const double density = std::exp(-0.5 * ((x - m) / s) * ((x - m) / s)) / (s * std::sqrt(2 * M_PI));
      const double log_cosh = std::abs(x) + std::log1p(std::exp(-2 * std::abs(x))) - std::log(2.0);
      integral += w * density * (-2 * log_cosh);
    }
    expected += 0.5 * std::log(2 * M_PI * std::exp(1.0) * s * s) + integral * step / 3;
  }
  // The estimate's spread per sample is about 1 nat: 40000 samples give a standard error of 0.005.
  CAPTURE(b.entropy);
  CAPTURE(expected);
  CHECK(std::abs(b.entropy - expected) < 0.02);
}

namespace {
/// A one-state bandit of 10-decision episodes whose reward 1 - |a - (0.5, -0.3)|^2 peaks at
/// a* = (0.5, -0.3): the best return is 10. Observations are the 8 zeros of ReacherLoCA's state.
struct Bandit {
  static constexpr bool pixels = false;
  static constexpr int image_size = 0;
  using Frame = int;
  using Observation = Eigen::Matrix<double, 8, 1>;
  using Action = Eigen::Vector2d;
  static double reward(const Action& a) { return 1 - (a - Action(0.5, -0.3)).squaredNorm(); }
};
}  // namespace

TEST_CASE("dreamerv2: behaviour learned in imagination reaches a bandit's known optimum") {
  loca::DreamerV2Params p;
  p.seed_episodes = 50;
  p.pretrain = 3000;  // a model fitted to the random episodes before the actor exploits it
  p.batch = 8;
  p.length = 10;
  p.horizon = 5;
  p.train_every = 1;
  p.discount = 0.9;
  p.model_learning_rate = 1e-3;
  loca::DreamerV2<TinyCategoricalFloat, Bandit> agent(loca::Rng(1), p);
  loca::Rng rng(2);
  const Bandit::Observation o = Bandit::Observation::Zero();
  const auto evaluate = [&] {
    auto policy = agent.evaluation_policy();
    policy.begin_episode(o, rng);
    double ret = 0;
    for (int k = 0; k < 10; ++k) ret += Bandit::reward(policy(o, rng));
    return ret;
  };
  double random_return = 0;
  for (int e = 0; e < 80; ++e) {
    agent.begin_episode(o, rng);
    for (int k = 0; k < 10; ++k) {
      const auto a = agent.act(o, rng);
      const double r = Bandit::reward(a);
      if (e < 50) random_return += r / 50;
      agent.observe({o, a, r, o, false, k == 9}, rng);
    }
  }
  CHECK(random_return < 1.0);  // uniform actions: about 0
  CHECK(agent.updates() == 3000 + 30 * 10);
  CHECK(evaluate() >= 9.5);  // within 95 % of the optimum
}

namespace {
/// Runs a tiny DreamerV2 through 3 phases of 600 decisions (60 episodes) each, calling f(exp)
/// after every step.
template <class F>
void run_phases(loca::ReplayMode mode, F&& f) {
  auto p = tiny_params();
  p.replay = mode;
  p.seed_episodes = 50;
  loca::Schedule s;
  s.phases = loca::loca_phases(600, 600, 600);
  s.eval_interval = 600;
  s.eval_episodes = 1;
  loca::Experiment exp(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 1, 0);
  while (!exp.done()) {
    exp.step();
    f(exp);
  }
}
}  // namespace

TEST_CASE("dreamerv2: seed episodes, pretraining once, then one update every 5 decisions; reset refills with 50") {
  int boundaries = 0;
  run_phases(loca::ReplayMode::reset, [&](auto& exp) {
    const auto& agent = exp.agent();
    const std::int64_t s = exp.steps();
    if (s == 499) CHECK(agent.updates() == 0);  // 49 random episodes, no update
    if (s == 500) CHECK(agent.updates() == 3);  // the 50th fills the buffer: 3 pretraining updates
    if (s == 505) CHECK(agent.updates() == 4);
    if (s == 599) CHECK(agent.updates() == 3 + 19);
    if (s == 600 || s == 1200) {  // phase end: the buffer is cleared, 50 random episodes to come
      ++boundaries;
      CHECK(agent.replay().episodes.empty());
      CHECK(agent.random_episodes_left() == 50);
    }
    if (s == 1099) CHECK(agent.updates() == 3 + 20);  // no training while refilling
    if (s == 1100) {
      CHECK(agent.updates() == 3 + 20);  // no pretraining after the refill (the authors' code: only once)
      CHECK(agent.replay().episodes.size() == 50);
    }
    if (s == 1105) CHECK(agent.updates() == 3 + 20 + 1);  // the usual cadence
    if (s == 1800) CHECK(agent.updates() == 3 + 20 + 100 / 5 + 100 / 5);
  });
  CHECK(boundaries == 2);
  run_phases(loca::ReplayMode::keep, [&](auto& exp) {
    if (exp.steps() == 1800) {
      CHECK(exp.agent().replay().episodes.size() == 180);
      CHECK(exp.agent().updates() == 3 + 1300 / 5);
    }
  });
}

TEST_CASE("dreamerv2: a killed and resumed experiment gives byte-identical curves") {
  for (const auto mode : {loca::ReplayMode::keep, loca::ReplayMode::reset}) {
    CAPTURE(loca::to_string(mode));
    auto p = tiny_params();
    p.replay = mode;
    p.target_every = 7;
    loca::Schedule s;
    s.phases = loca::loca_phases(100, 60, 60);
    s.eval_interval = 40;
    s.eval_episodes = 2;
    using Exp = loca::Experiment<ShortEnv, TinyDreamer>;
    Exp whole(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 4, 1);
    whole.run();
    for (const std::int64_t cut : {33, 103, 165}) {  // mid-episode; after a phase change; phase 3
      CAPTURE(cut);
      Exp first(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 4, 1);
      first.run(cut);
      std::stringstream state;
      loca::save_state(state, first, "dreamer test");
      Exp resumed(ShortEnv(), TinyDreamer(loca::Rng(99), p), s, 4, 1);
      loca::load_state(state, resumed, "dreamer test");
      resumed.run();
      REQUIRE(resumed.evaluations().size() == whole.evaluations().size());
      for (std::size_t i = 0; i < whole.evaluations().size(); ++i)
        CHECK(resumed.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
      auto& a = whole.agent();
      auto& b = resumed.agent();
      CHECK(b.model().parameters().parameters() == a.model().parameters().parameters());
      CHECK(b.actor_parameters().parameters() == a.actor_parameters().parameters());
      CHECK(b.critic_parameters().parameters() == a.critic_parameters().parameters());
      CHECK(b.target_critic_parameters().parameters() == a.target_critic_parameters().parameters());
      REQUIRE(a.replay().episodes.size() == b.replay().episodes.size());
      for (std::size_t e = 0; e < a.replay().episodes.size(); ++e)
        CHECK(a.replay().episodes[e].actions == b.replay().episodes[e].actions);
    }
  }
}

TEST_CASE("dreamerv2: an absurd step size diverges with an error naming the update and the loss term") {
  auto p = tiny_params();
  p.model_learning_rate = 1e6;
  p.behaviour_learning_rate = 1e6;
  loca::Schedule s;
  s.phases = {{loca::Task::A, loca::Start::phase1, 400}};
  s.eval_interval = 1000;
  s.eval_episodes = 1;
  s.evaluate_at_start = false;
  loca::Experiment exp(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 1, 0);
  std::string message;
  try {
    exp.run();
  } catch (const loca::Error& e) {
    message = e.what();
  }
  CAPTURE(message);
  CHECK(message.find("DreamerV2: non-finite") != std::string::npos);
  CHECK(message.find("at update") != std::string::npos);
  // A reward whose square overflows float names the reward loss.
  auto q = tiny_params();
  q.seed_episodes = 1;
  q.pretrain = 0;
  q.train_every = 1000;
  TinyDreamer agent(loca::Rng(2), q);
  ShortEnv env;
  loca::Rng er(1), ar(2);
  auto o = env.reset(loca::Start::phase1, er);
  agent.begin_episode(o, ar);
  for (int k = 0; k < ShortEnv::decisions_per_episode; ++k) {
    const auto a = agent.act(o, ar);
    auto r = env.step(a, er);
    agent.observe({o, a, 1e30, r.observation, false, r.truncated}, ar);
    o = r.observation;
  }
  CHECK_THROWS_WITH(agent.train(1, ar), doctest::Contains("DreamerV2: non-finite reward loss at update 1 (loss: observation"));
  // Bad parameters are refused with their name.
  auto bad = tiny_params();
  bad.horizon = 1;
  CHECK_THROWS_WITH(TinyDreamer(loca::Rng(1), bad), doctest::Contains("horizon"));
  bad = tiny_params();
  bad.discount = 1.5;
  CHECK_THROWS_WITH(TinyDreamer(loca::Rng(1), bad), doctest::Contains("discount"));
}

TEST_CASE("dreamerv2: the target critic is the critic copied before updates 1, 1 + k, 1 + 2k, ...") {
  auto p = tiny_params();
  p.seed_episodes = 1;
  p.pretrain = 0;
  p.train_every = 1000;
  p.target_every = 2;
  TinyDreamer agent(loca::Rng(2), p);
  ShortEnv env;
  loca::Rng er(1), ar(2);
  bench::run_episodes(agent, env, 1, er, ar);
  std::vector<Eigen::VectorXf> critic{agent.critic_parameters().parameters()};
  std::vector<Eigen::VectorXf> target;
  for (int u = 0; u < 4; ++u) {
    agent.train(1, ar);
    critic.push_back(agent.critic_parameters().parameters());
    target.push_back(agent.target_critic_parameters().parameters());
  }
  CHECK(critic[1] != critic[0]);
  CHECK(target[0] == critic[0]);  // copied before update 1
  CHECK(target[1] == critic[0]);  // kept through update 2
  CHECK(target[2] == critic[2]);  // copied before update 3
  CHECK(target[3] == critic[2]);
}

TEST_CASE("dreamerv2: the actor's and the critic's losses from their terms, by hand (horizon 3)") {
  loca::DreamerV2Params p = tiny_params();
  p.horizon = 3;
  p.discount = 0.8;
  p.lambda = 0.7;
  p.actor_entropy = 0.3;
  DoubleDreamer agent(loca::Rng(31), p);
  loca::Rng noise(32);
  for (Eigen::Index i = 0; i < agent.target_critic_parameters().parameters().size(); ++i)
    agent.target_critic_parameters().parameters()(i) += noise.uniform(-0.3, 0.3);  // target != critic
  const int N = 2;
  MatrixXd h0(TinyCategorical::deterministic, N), z0 = MatrixXd::Zero(12, N);
  for (Eigen::Index i = 0; i < h0.size(); ++i) h0.data()[i] = noise.uniform(-1, 1);
  for (int j = 0; j < N; ++j)
    for (int v = 0; v < 3; ++v) z0(v * 4 + (j + 2 * v) % 4, j) = 1;
  nn::Tape<double> t;
  loca::Rng rng(33);
  const auto b = agent.behaviour_loss(t, h0, z0, rng);
  REQUIRE(b.rewards.size() == 3);
  REQUIRE(b.values.size() == 4);
  REQUIRE(b.entropies.size() == 3);
  REQUIRE(b.critic_values.size() == 3);
  const auto at = [&](const std::vector<nn::Var>& v, int k, int j) { return t.value(v[static_cast<std::size_t>(k)])(0, j); };
  double actor = 0, critic = 0;
  for (int j = 0; j < N; ++j) {
    double R[3];
    R[2] = at(b.rewards, 2, j) + 0.8 * at(b.values, 3, j);
    for (int k = 1; k >= 0; --k) R[k] = at(b.rewards, k, j) + 0.8 * (0.3 * at(b.values, k + 1, j) + 0.7 * R[k + 1]);
    for (int k = 0; k < 3; ++k) CHECK(at(b.returns, k, j) == doctest::Approx(R[k]).epsilon(1e-12));
    // actor: -mean over k < 2 of 0.8^k (R_{k+1} + 0.3 e_k); critic: mean over k < 3 of 0.8^k (v_k - R_k)^2 / 2
    actor -= (R[1] + 0.3 * at(b.entropies, 0, j) + 0.8 * (R[2] + 0.3 * at(b.entropies, 1, j))) / (2 * N);
    for (int k = 0; k < 3; ++k) critic += std::pow(0.8, k) * 0.5 * std::pow(at(b.critic_values, k, j) - R[k], 2) / (3 * N);
  }
  CHECK(t.value(b.actor)(0, 0) == doctest::Approx(actor).epsilon(1e-12));
  CHECK(t.value(b.critic)(0, 0) == doctest::Approx(critic).epsilon(1e-12));
  CHECK(b.imagined_return == doctest::Approx((at(b.returns, 0, 0) + at(b.returns, 0, 1)) / 2).epsilon(1e-12));
  CHECK(b.entropy == doctest::Approx((at(b.entropies, 0, 0) + at(b.entropies, 0, 1) + at(b.entropies, 1, 0) + at(b.entropies, 1, 1)) / 4).epsilon(1e-12));
}

TEST_CASE("dreamerv2: a run rescheduled while its phase runs is the run of the new schedule; ended phases stay") {
  // Stopped at decision 70 of a phase 1 of 100 and saved; loaded and given phases of 145, 70, 90
  // (ends 145 and 215 are not multiples of the evaluation interval 20; the old ends were 100 and 160).
  loca::Schedule s, longer;
  s.phases = loca::loca_phases(100, 60, 80);
  longer.phases = loca::loca_phases(145, 70, 90);
  s.eval_interval = longer.eval_interval = 20;
  s.eval_episodes = longer.eval_episodes = 2;
  using Exp = loca::Experiment<ShortEnv, TinyDreamer>;
  for (const auto mode : {loca::ReplayMode::keep, loca::ReplayMode::reset}) {
    CAPTURE(loca::to_string(mode));
    auto p = tiny_params();
    p.replay = mode;
    Exp whole(ShortEnv(), TinyDreamer(loca::Rng(2), p), longer, 4, 1);
    whole.run();
    Exp first(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 4, 1);
    REQUIRE(first.run(70) == 70);
    std::stringstream state;
    loca::save_state(state, first, "dreamer test");
    Exp later(ShortEnv(), TinyDreamer(loca::Rng(99), p), s, 4, 1);
    loca::load_state(state, later, "dreamer test");
    later.reschedule(longer);
    CHECK(later.total_steps() == 305);
    CHECK(later.run() == 235);
    REQUIRE(later.evaluations().size() == whole.evaluations().size());
    for (std::size_t i = 0; i < whole.evaluations().size(); ++i) {
      CHECK(later.evaluations()[i].step == whole.evaluations()[i].step);
      CHECK(later.evaluations()[i].phase == whole.evaluations()[i].phase);
      CHECK(later.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
    }
    CHECK(later.agent().model().parameters().parameters() == whole.agent().model().parameters().parameters());
    CHECK(later.agent().actor_parameters().parameters() == whole.agent().actor_parameters().parameters());
  }
  // In phase 2 (decision 130): phase 1 cannot change, nor can phase 2 end before decision 131.
  Exp e(ShortEnv(), TinyDreamer(loca::Rng(2), tiny_params()), s, 4, 1);
  e.run(130);
  REQUIRE(e.phase() == 2);
  loca::Schedule other = s;
  other.phases = loca::loca_phases(110, 60, 80);
  CHECK_THROWS_WITH_AS(e.reschedule(other), doctest::Contains("phase 1 has ended"), loca::Error);
  other.phases = loca::loca_phases(100, 30, 80);
  CHECK_THROWS_WITH_AS(e.reschedule(other), doctest::Contains("phase 2 has reached its end (step 130)"), loca::Error);
  other.phases = loca::loca_phases(100, 31, 80);
  e.reschedule(other);
  CHECK(e.total_steps() == 211);
  other.eval_interval = 10;
  CHECK_THROWS_WITH_AS(e.reschedule(other), doctest::Contains("only phase lengths may change"), loca::Error);
  CHECK(e.total_steps() == 211);
  e.run();
  CHECK(e.evaluations().back().step == 211);
}

TEST_CASE("dreamerv2: a kept run saved at phase 1's end takes a longer phase 1; a reset run's is refused") {
  // Phase 1 of 100 decisions (10 episodes) ends on an evaluation (every 20); lengthened to 140.
  loca::Schedule s, longer;
  s.phases = loca::loca_phases(100, 60, 80);
  longer.phases = loca::loca_phases(140, 60, 80);
  s.eval_interval = longer.eval_interval = 20;
  s.eval_episodes = longer.eval_episodes = 2;
  using Exp = loca::Experiment<ShortEnv, TinyDreamer>;
  auto p = tiny_params();
  p.replay = loca::ReplayMode::keep;
  Exp whole(ShortEnv(), TinyDreamer(loca::Rng(2), p), longer, 4, 1);
  whole.run();
  Exp later(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 4, 1);
  REQUIRE(later.run(100) == 100);
  REQUIRE(later.phase() == 2);
  later.reschedule(longer);
  CHECK(later.phase() == 1);
  later.run();
  REQUIRE(later.evaluations().size() == whole.evaluations().size());
  for (std::size_t i = 0; i < whole.evaluations().size(); ++i) {
    CAPTURE(i);
    CHECK(later.evaluations()[i].step == whole.evaluations()[i].step);
    CHECK(later.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
  }
  CHECK(later.agent().model().parameters().parameters() == whole.agent().model().parameters().parameters());
  CHECK(later.agent().actor_parameters().parameters() == whole.agent().actor_parameters().parameters());
  p.replay = loca::ReplayMode::reset;
  Exp reset(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 4, 1);
  reset.run(100);
  CHECK_THROWS_WITH_AS(reset.reschedule(longer), doctest::Contains("the agent changed when phase 2 began"), loca::Error);
  CHECK(reset.phase() == 2);
}

TEST_CASE("dreamerv2: a finished run's last phase extended is the run of the longer schedule") {
  // Phase 3 of 80 decisions ends with an episode (10 decisions) and an evaluation (every 20); 45
  // more end mid-episode, so only the extended phase's own end cuts the episode and evaluates.
  loca::Schedule s, longer;
  s.phases = loca::loca_phases(100, 60, 80);
  longer.phases = loca::loca_phases(100, 60, 125);
  s.eval_interval = longer.eval_interval = 20;
  s.eval_episodes = longer.eval_episodes = 2;
  using Exp = loca::Experiment<ShortEnv, TinyDreamer>;
  for (const auto mode : {loca::ReplayMode::keep, loca::ReplayMode::reset}) {
    CAPTURE(loca::to_string(mode));
    auto p = tiny_params();
    p.replay = mode;
    Exp whole(ShortEnv(), TinyDreamer(loca::Rng(2), p), longer, 4, 1);
    whole.run();
    Exp first(ShortEnv(), TinyDreamer(loca::Rng(2), p), s, 4, 1);
    first.run();
    REQUIRE(first.done());
    std::stringstream state;  // extended as loaded from its final state
    loca::save_state(state, first, "dreamer test");
    Exp extended(ShortEnv(), TinyDreamer(loca::Rng(99), p), s, 4, 1);
    loca::load_state(state, extended, "dreamer test");
    extended.extend_last_phase(45);
    CHECK_FALSE(extended.done());
    CHECK(extended.total_steps() == 285);
    CHECK(extended.run() == 45);
    REQUIRE(extended.evaluations().size() == whole.evaluations().size());
    for (std::size_t i = 0; i < whole.evaluations().size(); ++i) {
      CHECK(extended.evaluations()[i].step == whole.evaluations()[i].step);
      CHECK(extended.evaluations()[i].phase == whole.evaluations()[i].phase);
      CHECK(extended.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
    }
    CHECK(extended.evaluations().back().step == 285);
    CHECK(extended.agent().model().parameters().parameters() == whole.agent().model().parameters().parameters());
    CHECK(extended.agent().actor_parameters().parameters() == whole.agent().actor_parameters().parameters());
    CHECK(extended.schedule().phases.back().steps == 125);
  }
  Exp e(ShortEnv(), TinyDreamer(loca::Rng(2), tiny_params()), s, 4, 1);
  CHECK_THROWS_WITH_AS(e.extend_last_phase(0), doctest::Contains("positive number of steps"), loca::Error);
  // Another entropy weight from the next update on; out of its range it is refused and kept.
  e.agent().set_actor_entropy(0.5);
  CHECK(e.agent().params().actor_entropy == 0.5);
  CHECK_THROWS_WITH_AS(e.agent().set_actor_entropy(-1), doctest::Contains("actor_entropy"), loca::Error);
  CHECK(e.agent().params().actor_entropy == 0.5);
}

TEST_CASE("dreamerv2: remember stores another behaviour's episode as the agent stores its own") {
  auto p = tiny_params();
  p.seed_episodes = 5;  // acting at random, no training: observe only records
  TinyDreamer lived(loca::Rng(2), p), told(loca::Rng(3), p);
  ShortEnv env;
  loca::Rng rng(7);
  std::vector<ShortEnv::Observation> observations{env.reset(loca::Start::phase3, rng)};
  std::vector<ShortEnv::Action> actions;
  std::vector<double> rewards;
  lived.begin_episode(observations[0], rng);
  for (bool end = false; !end;) {
    actions.push_back(lived.act(observations.back(), rng));
    auto r = env.step(actions.back(), rng);
    rewards.push_back(r.reward);
    lived.observe({observations.back(), actions.back(), r.reward, r.observation, r.terminated, r.truncated}, rng);
    observations.push_back(r.observation);
    end = r.terminated || r.truncated;
  }
  REQUIRE(lived.replay().episodes.size() == 1);
  told.remember(observations, actions, rewards);
  REQUIRE(told.replay().episodes.size() == 1);
  const auto& a = lived.replay().episodes[0];
  const auto& b = told.replay().episodes[0];
  CHECK(b.steps() == observations.size());
  CHECK(b.observations == a.observations);
  CHECK(b.actions == a.actions);
  CHECK(b.rewards == a.rewards);
  CHECK(told.updates() == 0);
  CHECK_THROWS_WITH_AS(told.remember(observations, actions, {}), doctest::Contains("n + 1 observations"), loca::Error);
}

TEST_CASE("rssm: prior_step moves h as a belief update does and samples z from the prior, not the posterior") {
  using Model = TinyDreamer::Model;
  TinyDreamer agent(loca::Rng(2), tiny_params());
  Model& m = agent.model();
  // The prior's logits: class 1 of every variable far above the others; the posterior's: class 2.
  auto& store = m.parameters();
  for (int i = 0; i < store.count(); ++i) {
    const std::string& n = store.name({i});
    if (n != "rssm.prior.1.bias" && n != "rssm.posterior.1.bias") continue;
    auto b = store.value({i});
    b.setZero();
    const int hot = n == "rssm.prior.1.bias" ? 1 : 2;
    for (int v = 0; v < TinyCategoricalFloat::stochastic; ++v) b(v * TinyCategoricalFloat::classes + hot, 0) = 60.0f;
  }
  loca::nn::Tape<float> tape;
  loca::Rng rng(4);
  TinyDreamer::Vec h = TinyDreamer::Vec::LinSpaced(Model::H, -0.5f, 0.5f), z = TinyDreamer::Vec::Zero(Model::Z),
                   a = TinyDreamer::Vec::Constant(2, 0.3f), x = TinyDreamer::Vec::Constant(TinyDreamer::inputs, 0.1f);
  z(0) = 1;
  TinyDreamer::Vec h_prior = h, z_prior = z, h_post = h, z_post = z;
  m.prior_step(tape, h_prior, z_prior, a, rng);
  m.update_belief(tape, h_post, z_post, a, x, rng);
  CHECK(h_prior == h_post);  // the same transition
  CHECK(h_prior != h);
  for (int v = 0; v < TinyCategoricalFloat::stochastic; ++v)
    for (int c = 0; c < TinyCategoricalFloat::classes; ++c) {
      CHECK(z_prior(v * TinyCategoricalFloat::classes + c) == (c == 1 ? 1.0f : 0.0f));
      CHECK(z_post(v * TinyCategoricalFloat::classes + c) == (c == 2 ? 1.0f : 0.0f));
    }
}
