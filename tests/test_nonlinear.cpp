// Nonlinear Dyna Q: the model and value losses of Algorithm 2 checked against finite
// differences of the documented loss (through the sign of Adam's first step), the target
// network, the buffers' sampling strategies, save and resume.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <array>
#include <sstream>
#include <type_traits>

#include "loca.hpp"
#include "studies.hpp"  // examples/driver/: the driver's studies

namespace {
using Agent = loca::NonlinearDynaQ<double>;
using loca::CarState;
using T = loca::Transition<CarState, int>;

double sigmoid(double x) { return 1.0 / (1.0 + std::exp(-x)); }

/// Central finite differences of f over every parameter of `net` (a copy is perturbed).
template <class Net, class F>
Eigen::VectorXd fd_gradient(const Net& net, F&& loss) {
  Net copy = net;
  Eigen::VectorXd g(copy.parameters().size());
  for (Eigen::Index i = 0; i < g.size(); ++i) {
    const double keep = copy.parameters()(i), h = 1e-6;
    copy.parameters()(i) = keep + h;
    const double up = loss(copy);
    copy.parameters()(i) = keep - h;
    const double down = loss(copy);
    copy.parameters()(i) = keep;
    g(i) = (up - down) / (2 * h);
  }
  return g;
}
/// A network's outputs at one input vector, and at a normalised state.
template <class Net>
Eigen::VectorXd outputs_at(const Net& net, const Eigen::Vector2d& input) {
  Eigen::Matrix<double, 2, Eigen::Dynamic> x(2, 1);
  x.col(0) = input;
  typename Net::Workspace ws;
  return net.forward(x, ws).col(0);
}
template <class Net>
Eigen::VectorXd outputs(const Net& net, const CarState& s) {
  return outputs_at(net, Agent::normalise(s));
}
/// Adam's first step moves each parameter by -lr * g / (|g| + eps): check its sign and size
/// against the finite-difference gradient wherever that gradient is clearly non-zero. The
/// tolerance is relative (scale(0)): doctest's default scale of 1 would make it an absolute 1e-3,
/// twenty times the step itself, and a step of either sign would pass.
template <class Net>
int check_first_adam_step(const Net& before, const Net& after, const Eigen::VectorXd& g, double lr) {
  int checked = 0;
  for (Eigen::Index i = 0; i < g.size(); ++i) {
    if (std::abs(g(i)) < 1e-4) continue;
    const double step = after.parameters()(i) - before.parameters()(i);
    CHECK(step == doctest::Approx(-lr * g(i) / (std::abs(g(i)) + 1e-8)).epsilon(1e-3).scale(0));
    ++checked;
  }
  return checked;
}
/// The gradient a network was left with (Adam leaves it in place) against finite differences.
template <class Net>
bool same_gradient(const Net& net, const Eigen::VectorXd& fd) {
  return (net.gradients().template cast<double>() - fd).cwiseAbs().maxCoeff() < 1e-7 * (1 + fd.cwiseAbs().maxCoeff());
}
/// Initialises net from rng as the agent does with the initialisation `scheme`.
template <class Net>
void init_as(Net& net, loca::NetInit scheme, loca::Rng& rng) {
  if (scheme == loca::NetInit::pytorch) net.init(rng);
  else net.init_kaiming_uniform(rng);
}
/// Whether two agents hold the same action-value weights, in either layout.
bool same_values(const Agent& x, const Agent& y) {
  if (x.params().q_network != y.params().q_network) return false;
  if (x.params().q_network == loca::QNetwork::shared) return x.q_network().parameters() == y.q_network().parameters();
  for (int a = 0; a < 3; ++a)
    if (x.q_network(a).parameters() != y.q_network(a).parameters()) return false;
  return true;
}
}  // namespace

TEST_CASE("a Transition refers to its observations and refuses temporaries") {
  static_assert(std::is_constructible_v<T, const CarState&, int, double, const CarState&, bool, bool>);
  static_assert(!std::is_constructible_v<T, CarState, int, double, const CarState&, bool, bool>);
  static_assert(!std::is_constructible_v<T, const CarState&, int, double, CarState, bool, bool>);
  static_assert(!std::is_constructible_v<T, CarState, int, double, CarState, bool, bool>);
  const CarState s{-0.4, 0.02}, s2{-0.41, 0.019};
  const T t{s, 2, 1.5, s2, true, false};
  CHECK(&t.observation == &s);
  CHECK(&t.next_observation == &s2);
  CHECK(t.action == 2);
  CHECK(t.reward == 1.5);
  CHECK(t.terminated);
  CHECK(!t.truncated);
}

TEST_CASE("states are normalised to [-1, 1]") {
  CHECK(Agent::normalise({-1.2, -0.07})(0) == doctest::Approx(-1.0));
  CHECK(Agent::normalise({-1.2, -0.07})(1) == doctest::Approx(-1.0));
  CHECK(Agent::normalise({0.5, 0.07})(0) == doctest::Approx(1.0));
  CHECK(Agent::normalise({-0.35, 0.0})(1) == doctest::Approx(0.0));
}

TEST_CASE("initialisation: PyTorch's default or the paper code's scheme, networks drawn in order") {
  for (auto scheme : {loca::NetInit::pytorch, loca::NetInit::paper_code}) {
    CAPTURE(loca::to_string(scheme));
    loca::NonlinearDynaParams p;
    p.init = scheme;
    p.q_network = loca::QNetwork::shared;  // per-action networks: the test below
    const Agent agent(loca::Rng(31), 0.99, p);
    loca::Rng rng(31);
    const auto draw = [&](auto& net) { init_as(net, scheme, rng); };
    std::array<Agent::Dynamics, 3> dyn;
    std::array<Agent::Scalar1, 3> rew, term;
    Agent::Head q;
    for (auto& n : dyn) draw(n);
    for (auto& n : rew) draw(n);
    for (auto& n : term) draw(n);
    draw(q);
    for (int a = 0; a < 3; ++a) {
      CHECK(agent.dynamics_network(a).parameters() == dyn[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.reward_network(a).parameters() == rew[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.termination_network(a).parameters() == term[static_cast<std::size_t>(a)].parameters());
    }
    CHECK(agent.q_network().parameters() == q.parameters());
    CHECK(agent.target_network().parameters() == q.parameters());
    // The paper code's biases are zero, PyTorch's are not.
    const double last_bias = std::abs(q.parameters()(q.parameters().size() - 1));
    CHECK((scheme == loca::NetInit::paper_code) == (last_bias == 0.0));
  }
}

TEST_CASE("one model-learning step follows the gradient of Algorithm 2's model loss") {
  for (int z : {0, 1}) {
    CAPTURE(z);
    loca::NonlinearDynaParams p;
    p.learning_buffer = 1;  // the mini-batch is that one transition
    p.batch = 1;
    p.model_steps = 1;
    p.planning_steps = 0;
    p.sampling = loca::BufferSampling::uniform;
    Agent agent(loca::Rng(3), 0.99, p);
    const Agent before = agent;
    const CarState s{-0.4, 0.02}, s2{-0.38, 0.021};
    const int a = 2;
    const double r = z ? 2.0 : 0.0;
    loca::Rng rng(4);
    agent.observe(T{s, a, r, s2, z == 1, false}, rng);
    const Eigen::Vector2d target = Agent::normalise(s2);
    // L = ½ (1 − z) |s' − (s + f_a(s))|² + ½ (r − b_a(s))² + BCE(sigmoid(t_a(s)), z)
    const Eigen::Vector2d x = Agent::normalise(s);
    const auto gd = fd_gradient(before.dynamics_network(a), [&](const auto& net) {
      const Eigen::VectorXd f = outputs(net, s);
      return 0.5 * (1 - z) * (target - (x + f)).squaredNorm();
    });
    const auto gr = fd_gradient(before.reward_network(a), [&](const auto& net) {
      return 0.5 * std::pow(r - outputs(net, s)(0), 2);
    });
    const auto gt = fd_gradient(before.termination_network(a), [&](const auto& net) {
      const double q = sigmoid(outputs(net, s)(0));
      return -(z * std::log(q) + (1 - z) * std::log(1 - q));
    });
    CHECK(check_first_adam_step(before.reward_network(a), agent.reward_network(a), gr, p.beta) > 100);
    CHECK(check_first_adam_step(before.termination_network(a), agent.termination_network(a), gt, p.beta) > 100);
    CHECK(same_gradient(agent.reward_network(a), gr));
    CHECK(same_gradient(agent.termination_network(a), gt));
    CHECK(same_gradient(agent.dynamics_network(a), gd));  // zero for a terminal transition
    if (z == 0) {
      CHECK(check_first_adam_step(before.dynamics_network(a), agent.dynamics_network(a), gd, p.beta) > 100);
    } else {  // a terminal transition leaves the dynamics model untouched
      CHECK(agent.dynamics_network(a).parameters() == before.dynamics_network(a).parameters());
    }
    // The other actions' networks had no sample: no gradient, and Adam's first step with a zero
    // gradient moves nothing.
    for (int other : {0, 1}) {
      CHECK(agent.dynamics_network(other).parameters() == before.dynamics_network(other).parameters());
      CHECK(agent.reward_network(other).parameters() == before.reward_network(other).parameters());
      CHECK(agent.termination_network(other).parameters() == before.termination_network(other).parameters());
    }
    CHECK(same_values(agent, before));  // no planning step
  }
}

TEST_CASE("a mini-batch of several actions trains each action's own networks on its own samples") {
  loca::NonlinearDynaParams p;
  p.learning_buffer = 3;
  p.batch = 3;
  p.model_steps = 1;
  p.planning_steps = 0;
  p.sampling = loca::BufferSampling::uniform;
  for (std::uint64_t seed = 20; seed < 26; ++seed) {
    CAPTURE(seed);
    Agent agent(loca::Rng(seed), 0.99, p);
    // A Transition refers to its observations (it cannot be built from temporaries), so they
    // live in named arrays beside it.
    const std::array<CarState, 3> from{CarState{-0.4, 0.02}, CarState{0.2, -0.03}, CarState{-0.9, 0.05}};
    const std::array<CarState, 3> to{CarState{-0.41, 0.019}, CarState{0.19, -0.031}, CarState{-0.86, 0.052}};
    const std::array<T, 3> stored{T{from[0], 0, 0.0, to[0], false, false}, T{from[1], 1, 1.0, to[1], false, false},
                                  T{from[2], 2, 0.0, to[2], false, false}};
    loca::Rng rng(seed + 100);
    agent.observe(stored[0], rng);  // no learning before the buffer holds one batch
    agent.observe(stored[1], rng);
    const Agent before = agent;
    loca::Rng probe = rng;
    (void)probe.integer(3);  // the planning buffer's action for the third state
    std::array<int, 3> drawn{};
    for (int& d : drawn) d = probe.integer(3);  // the mini-batch: indices into the learning buffer
    agent.observe(stored[2], rng);
    for (int a = 0; a < 3; ++a) {
      CAPTURE(a);
      // Algorithm 2's loss restricted to action a's networks: means over the whole batch of 3.
      const auto gr = fd_gradient(before.reward_network(a), [&](const auto& net) {
        double loss = 0;
        for (int j : drawn)
          if (stored[static_cast<std::size_t>(j)].action == a)
            loss += 0.5 * std::pow(stored[static_cast<std::size_t>(j)].reward - outputs(net, stored[static_cast<std::size_t>(j)].observation)(0), 2) / 3;
        return loss;
      });
      const auto gd = fd_gradient(before.dynamics_network(a), [&](const auto& net) {
        double loss = 0;
        for (int j : drawn) {
          const T& t = stored[static_cast<std::size_t>(j)];
          if (t.action != a) continue;
          const Eigen::Vector2d f = outputs(net, t.observation);
          loss += 0.5 * (Agent::normalise(t.next_observation) - (Agent::normalise(t.observation) + f)).squaredNorm() / 3;
        }
        return loss;
      });
      const bool sampled = std::count_if(drawn.begin(), drawn.end(),
                                         [&](int j) { return stored[static_cast<std::size_t>(j)].action == a; }) > 0;
      CHECK(same_gradient(agent.reward_network(a), gr));
      CHECK(same_gradient(agent.dynamics_network(a), gd));
      if (sampled) {
        CHECK(check_first_adam_step(before.reward_network(a), agent.reward_network(a), gr, p.beta) > 100);
        CHECK(check_first_adam_step(before.dynamics_network(a), agent.dynamics_network(a), gd, p.beta) > 100);
      } else {
        CHECK(agent.reward_network(a).parameters() == before.reward_network(a).parameters());
        CHECK(agent.dynamics_network(a).parameters() == before.dynamics_network(a).parameters());
      }
    }
  }
}

TEST_CASE("one planning step follows the gradient of ½ (y − q(s, a))² with the model's target") {
  loca::NonlinearDynaParams p;
  p.q_network = loca::QNetwork::shared;  // per-action networks: the tests below
  p.learning_buffer = 1;
  p.planning_buffer = 1;  // the planning mini-batch is the stored (s, a)
  p.batch = 1;
  p.model_steps = 0;
  p.planning_steps = 1;
  const double g = 0.99;
  Agent agent(loca::Rng(5), g, p);
  const Agent before = agent;
  const CarState s{0.1, -0.01}, s2{0.09, -0.011};
  loca::Rng rng(6), probe = rng;
  const int a = probe.integer(3);  // the action the planning buffer draws for s
  agent.observe(T{s, 1, 0.0, s2, false, false}, rng);
  // y = b_a(s) + γ (1 − sigmoid(t_a(s))) max_a' q_target(s + f_a(s), a')
  const Eigen::VectorXd f = outputs(before.dynamics_network(a), s);
  Eigen::Matrix<double, 2, Eigen::Dynamic> next(2, 1);
  next.col(0) = Agent::normalise(s) + f;
  CHECK((before.predicted_next(s, a) - next.col(0)).norm() < 1e-15);
  typename Agent::Head::Workspace ws;
  const double best = before.target_network().forward(next, ws).col(0).maxCoeff();
  const double y = outputs(before.reward_network(a), s)(0) + g * (1 - sigmoid(outputs(before.termination_network(a), s)(0))) * best;
  const auto gq = fd_gradient(before.q_network(), [&](const auto& net) { return 0.5 * std::pow(y - outputs(net, s)(a), 2); });
  CHECK(check_first_adam_step(before.q_network(), agent.q_network(), gq, p.alpha) > 100);
  // The gradient itself (Adam leaves it in place), not only the direction of the step.
  CHECK(same_gradient(agent.q_network(), gq));
  for (int b = 0; b < 3; ++b) CHECK(agent.dynamics_network(b).parameters() == before.dynamics_network(b).parameters());
}

TEST_CASE("the target network is refreshed every target_update real steps") {
  loca::NonlinearDynaParams p;
  p.q_network = loca::QNetwork::shared;  // per-action networks: the test below
  p.batch = 4;
  p.target_update = 10;
  p.learning_buffer = p.planning_buffer = 100;
  Agent agent(loca::Rng(7), 0.99, p);
  loca::MountainCarLoCA env;
  loca::Rng rng(8);
  auto s = env.reset(loca::Start::phase1, rng);
  for (int t = 1; t <= 25; ++t) {
    const int a = agent.act(s, rng);
    const auto r = env.step(a, rng);
    agent.observe(T{s, a, r.reward, r.observation, r.terminated, r.truncated}, rng);
    s = (r.terminated || r.truncated) ? env.reset(loca::Start::phase1, rng) : r.observation;
    const bool same = agent.target_network().parameters() == agent.q_network().parameters();
    if (t < p.batch) CHECK(same);  // no learning before the buffer holds one batch
    else CHECK(same == (t % 10 == 0));
  }
}

TEST_CASE("learning-buffer sampling: uniform, or half of each batch from rewarding transitions") {
  for (auto sampling : {loca::BufferSampling::uniform, loca::BufferSampling::reward_emphasis}) {
    loca::NonlinearDynaParams p;
    p.sampling = sampling;
    p.learning_buffer = p.planning_buffer = 500;  // shorter than the 2000 transitions below
    p.model_steps = 1;
    p.planning_steps = 0;
    Agent agent(loca::Rng(9), 0.99, p);
    loca::Rng rng(10);
    int rewarding = 0, draws = 0, batches_with_half = 0, batches = 0;
    const CarState s{-0.5, 0.0}, s2{-0.49, 0.0};
    for (int t = 0; t < 2000; ++t) {
      const bool paid = t % 100 == 7;  // 1 % of the transitions have a reward
      agent.observe(T{s, 0, paid ? 4.0 : 0.0, s2, paid, false}, rng);
      if (t < 200) continue;
      REQUIRE(agent.last_batch_rewards().size() == p.batch);
      const auto in_batch = (agent.last_batch_rewards().array() != 0).count();
      rewarding += static_cast<int>(in_batch);
      draws += p.batch;
      batches_with_half += in_batch >= p.batch / 2;
      ++batches;
    }
    // 57,600 draws: the standard error of the share is about 0.0004 (uniform) and 0.0006
    // (reward emphasis, whose first half is uniform).
    const double share = static_cast<double>(rewarding) / draws;
    if (sampling == loca::BufferSampling::uniform) {
      CHECK(std::abs(share - 0.01) < 0.003);
      CHECK(agent.rewarding_size() == 0);
    } else {
      CHECK(batches_with_half == batches);  // every batch: its second half is rewarding
      CHECK(std::abs(share - (0.5 + 0.5 * 0.01)) < 0.003);
      // All 20 rewarding transitions are still sampled, though the learning buffer now holds only
      // the last 500 transitions (5 of them rewarding): the paper's code keeps them that way.
      CHECK(agent.rewarding_size() == 20);
      CHECK(agent.learning_size() == 500);
    }
  }
}

TEST_CASE("reward emphasis before any rewarding transition: whole batches from the learning buffer") {
  const loca::NonlinearDynaParams p{
      .sampling = loca::BufferSampling::reward_emphasis, .batch = 8, .model_steps = 1, .planning_steps = 0};
  Agent agent(loca::Rng(13), 0.99, p);
  const Agent before = agent;
  loca::Rng rng(14);
  const CarState s{-0.5, 0.0}, s2{-0.49, 0.0};
  for (int t = 0; t < 20; ++t) agent.observe(T{s, 0, 0.0, s2, false, false}, rng);
  CHECK(agent.rewarding_size() == 0);
  CHECK(agent.last_batch_rewards().size() == p.batch);  // a full batch, though none can be rewarding
  CHECK(agent.reward_network(0).parameters() != before.reward_network(0).parameters());  // it learned
}

TEST_CASE("the learning buffer drops its oldest transitions first") {
  const loca::NonlinearDynaParams p{.learning_buffer = 50, .sampling = loca::BufferSampling::uniform, .batch = 8,
                                    .model_steps = 1, .planning_steps = 0};
  Agent agent(loca::Rng(15), 0.99, p);
  loca::Rng rng(16);
  const CarState s{-0.5, 0.0}, s2{-0.49, 0.0};
  int newest_seen = 0;
  for (int t = 1; t <= 300; ++t) {
    agent.observe(T{s, 0, static_cast<double>(t), s2, false, false}, rng);  // the reward numbers the transition
    if (t < p.batch) continue;
    const auto& r = agent.last_batch_rewards();
    // Only the last 50 transitions can be drawn, and every one of them is still there.
    CHECK(r.minCoeff() >= std::max(1, t - 49));
    CHECK(r.maxCoeff() <= t);
    newest_seen = std::max(newest_seen, static_cast<int>(r.maxCoeff()));
  }
  CHECK(newest_seen > 290);  // the newest transitions are drawn, not only old ones
  CHECK(agent.learning_size() == 50);
}

TEST_CASE("buffers are FIFO with their capacity; save and resume continue exactly") {
  loca::NonlinearDynaParams p;
  p.q_network = loca::QNetwork::shared;  // per-action networks: the test below
  p.batch = 8;
  p.learning_buffer = 50;
  p.planning_buffer = 30;
  loca::Schedule sched = loca::mountaincar_schedule(300);
  sched.eval_interval = 100;
  sched.eval_episodes = 2;
  const Agent agent(loca::Rng(11), 0.99, p);
  loca::Experiment whole(loca::MountainCarLoCA(), agent, sched, 1, 0);
  whole.run();
  CHECK(whole.agent().learning_size() == 50);
  CHECK(whole.agent().planning_size() == 30);
  loca::Experiment first(loca::MountainCarLoCA(), agent, sched, 1, 0);
  first.run(333);
  std::stringstream file;
  loca::save_state(file, first, "nonlinear");
  loca::Experiment second(loca::MountainCarLoCA(), Agent(loca::Rng(99), 0.99, p), sched, 5, 5);
  loca::load_state(file, second, "nonlinear");
  second.run();
  CHECK(same_values(second.agent(), whole.agent()));
  REQUIRE(second.evaluations().size() == whole.evaluations().size());
  for (std::size_t i = 0; i < whole.evaluations().size(); ++i)
    CHECK(second.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
  CHECK_THROWS_AS(loca::NonlinearDynaQ<>(loca::Rng(1), 0.99, loca::NonlinearDynaParams{.alpha = 0}), loca::Error);
}

TEST_CASE("model error: next-state, reward and termination errors against the true dynamics") {
  const Agent agent(loca::Rng(12), 0.99);
  // n = 1: the one cell centre (-0.35, 0), from which no action terminates and every reward is 0.
  const CarState s{-0.35, 0.0};
  double dyn = 0, rew = 0, term = 0;
  for (int a = 0; a < 3; ++a) {
    REQUIRE(loca::MountainCarLoCA::dynamics(s, a).second == loca::Terminal::none);
    dyn += (agent.predicted_next(s, a) - Agent::normalise(loca::MountainCarLoCA::dynamics(s, a).first)).squaredNorm();
    rew += std::abs(agent.reward_model(s, a));
    term += agent.termination_probability(s, a);
  }
  const driver::ModelError e = driver::nonlinear_model_error(agent, loca::Task::A, 1);
  CHECK(e.dynamics_rms == doctest::Approx(std::sqrt(dyn / 3)));
  CHECK(e.reward_mae == doctest::Approx(rew / 3));
  CHECK(e.termination_mae == doctest::Approx(term / 3));
  // A finer grid includes the terminating transitions: T1's reward differs between the tasks.
  CHECK(driver::nonlinear_model_error(agent, loca::Task::A, 40).reward_mae !=
        driver::nonlinear_model_error(agent, loca::Task::B, 40).reward_mae);
  CHECK_THROWS_AS(driver::nonlinear_model_error(agent, loca::Task::A, 0), loca::Error);
}

TEST_CASE("per-action value networks: drawn after the model in either scheme, each q_a trained on its own samples") {
  loca::NonlinearDynaParams p;
  CHECK(p.q_network == loca::QNetwork::per_action);  // the default: Appendix D's "no parameters are shared"
  for (auto scheme : {loca::NetInit::pytorch, loca::NetInit::paper_code}) {
    CAPTURE(loca::to_string(scheme));
    loca::NonlinearDynaParams ps = p;
    ps.init = scheme;
    const Agent agent(loca::Rng(31), 0.99, ps);
    loca::Rng rng(31);
    const auto draw = [&](auto& net) { init_as(net, scheme, rng); };
    std::array<Agent::Dynamics, 3> dyn;
    std::array<Agent::Scalar1, 3> rew, term, q;
    for (auto& n : dyn) draw(n);
    for (auto& n : rew) draw(n);
    for (auto& n : term) draw(n);
    for (auto& n : q) draw(n);
    for (int a = 0; a < 3; ++a) {
      CHECK(agent.dynamics_network(a).parameters() == dyn[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.termination_network(a).parameters() == term[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.reward_network(a).parameters() == rew[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.q_network(a).parameters() == q[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.target_network(a).parameters() == q[static_cast<std::size_t>(a)].parameters());
      CHECK(agent.q_value({-0.3, 0.01}, a) == doctest::Approx(outputs(q[static_cast<std::size_t>(a)], {-0.3, 0.01})(0)));
    }
    CHECK(agent.value({-0.3, 0.01}) == doctest::Approx(std::max({agent.q_value({-0.3, 0.01}, 0), agent.q_value({-0.3, 0.01}, 1),
                                                                 agent.q_value({-0.3, 0.01}, 2)})));
  }
  // One planning step on the stored (s, a): y takes the max over the three target networks, and
  // only q_a moves, along the gradient of ½ (y − q_a(s))².
  p.learning_buffer = p.planning_buffer = 1;
  p.batch = 1;
  p.model_steps = 0;
  p.planning_steps = 1;
  const double g = 0.99;
  Agent agent(loca::Rng(5), g, p);
  const Agent before = agent;
  const CarState s{0.1, -0.01}, s2{0.09, -0.011};
  loca::Rng rng(6), probe = rng;
  const int a = probe.integer(3);
  agent.observe(T{s, 1, 0.0, s2, false, false}, rng);
  Eigen::Matrix<double, 2, Eigen::Dynamic> next(2, 1);
  next.col(0) = before.predicted_next(s, a);
  double best = -1e300;
  for (int b = 0; b < 3; ++b) {
    typename Agent::Scalar1::Workspace ws;
    best = std::max(best, before.target_network(b).forward(next, ws)(0, 0));
  }
  const double y = outputs(before.reward_network(a), s)(0) + g * (1 - sigmoid(outputs(before.termination_network(a), s)(0))) * best;
  const auto gq = fd_gradient(before.q_network(a), [&](const auto& net) { return 0.5 * std::pow(y - outputs(net, s)(0), 2); });
  CHECK(check_first_adam_step(before.q_network(a), agent.q_network(a), gq, p.alpha) > 100);
  for (int b = 0; b < 3; ++b) {
    if (b != a) CHECK(agent.q_network(b).parameters() == before.q_network(b).parameters());
    CHECK(agent.target_network(b).parameters() == before.target_network(b).parameters());
  }
}

TEST_CASE("per-action value networks: a planning batch of several actions, against finite differences") {
  loca::NonlinearDynaParams p;
  p.q_network = loca::QNetwork::per_action;
  p.learning_buffer = p.planning_buffer = 3;
  p.batch = 3;
  p.model_steps = 0;
  p.planning_steps = 1;
  const double g = 0.99;
  const std::array<CarState, 3> from{CarState{-0.4, 0.02}, CarState{0.2, -0.03}, CarState{-0.9, 0.05}};
  const std::array<CarState, 3> to{CarState{-0.41, 0.019}, CarState{0.19, -0.031}, CarState{-0.86, 0.052}};
  int tested = 0;
  for (std::uint64_t seed = 40; seed < 52; ++seed) {
    CAPTURE(seed);
    Agent agent(loca::Rng(seed), g, p);
    loca::Rng rng(seed + 100), probe = rng;
    // The planning buffer's action for each stored state, then the batch: 3 indices into it.
    std::array<int, 3> stored_action{}, drawn{};
    for (int& a : stored_action) a = probe.integer(3);
    for (int& d : drawn) d = probe.integer(3);
    agent.observe(T{from[0], 0, 0.0, to[0], false, false}, rng);
    agent.observe(T{from[1], 1, 0.0, to[1], false, false}, rng);
    const Agent before = agent;  // learning starts with the third transition
    agent.observe(T{from[2], 2, 0.0, to[2], false, false}, rng);
    // y_j = b_a(s) + γ (1 − t_a(s)) max over the three target networks at s + f_a(s)
    std::array<double, 3> y{};
    for (int j = 0; j < 3; ++j) {
      const CarState& s = from[static_cast<std::size_t>(drawn[static_cast<std::size_t>(j)])];
      const int a = stored_action[static_cast<std::size_t>(drawn[static_cast<std::size_t>(j)])];
      Eigen::Matrix<double, 2, Eigen::Dynamic> next(2, 1);
      next.col(0) = before.predicted_next(s, a);
      double best = -1e300;
      for (int b = 0; b < 3; ++b) {
        typename Agent::Scalar1::Workspace ws;
        best = std::max(best, before.target_network(b).forward(next, ws)(0, 0));
      }
      y[static_cast<std::size_t>(j)] =
          outputs(before.reward_network(a), s)(0) + g * (1 - sigmoid(outputs(before.termination_network(a), s)(0))) * best;
    }
    std::array<bool, 3> present{};
    for (int d : drawn) present[static_cast<std::size_t>(stored_action[static_cast<std::size_t>(d)])] = true;
    for (int b = 0; b < 3; ++b) {
      CAPTURE(b);
      // ½ mean over the batch of (y − q_a(s))², restricted to q_b
      const auto gq = fd_gradient(before.q_network(b), [&](const auto& net) {
        double loss = 0;
        for (int j = 0; j < 3; ++j) {
          const int d = drawn[static_cast<std::size_t>(j)];
          if (stored_action[static_cast<std::size_t>(d)] != b) continue;
          loss += 0.5 * std::pow(y[static_cast<std::size_t>(j)] - outputs(net, from[static_cast<std::size_t>(d)])(0), 2) / 3;
        }
        return loss;
      });
      const auto& grad = agent.q_network(b).gradients();
      CHECK(same_gradient(agent.q_network(b), gq));
      if (present[static_cast<std::size_t>(b)]) {
        CHECK(gq.cwiseAbs().maxCoeff() > 1e-3);
        ++tested;
      } else {
        CHECK(grad.isZero(0.0));
        CHECK(agent.q_network(b).parameters() == before.q_network(b).parameters());
      }
    }
    // Acting: the greedy action is the argmax of the three networks (no ties here), and the
    // value the model expects after a is (1 − t_a) max_b q_b at the predicted next state.
    for (const CarState& s : from) {
      std::array<double, 3> q{};
      for (int b = 0; b < 3; ++b) q[static_cast<std::size_t>(b)] = agent.q_value(s, b);
      const int best = static_cast<int>(std::max_element(q.begin(), q.end()) - q.begin());
      loca::Rng ties(1);
      CHECK(agent.greedy_action(s, ties) == best);
      CHECK(agent.evaluation_policy()(s, ties) == best);
      CHECK(agent.value(s) == doctest::Approx(q[static_cast<std::size_t>(best)]));
      Eigen::Matrix<double, 2, Eigen::Dynamic> next(2, 1);
      next.col(0) = agent.predicted_next(s, 1);
      double after = -1e300;
      for (int b = 0; b < 3; ++b) {
        typename Agent::Scalar1::Workspace ws;
        after = std::max(after, agent.q_network(b).forward(next, ws)(0, 0));
      }
      CHECK(agent.expected_next_value(s, 1) == doctest::Approx((1 - agent.termination_probability(s, 1)) * after));
    }
  }
  CHECK(tested >= 20);  // most of the 12 batches hold two or three actions
}

namespace {
/// `bytes`, a state file edited in place, with its CRC-32 (the last 4 bytes) made to fit again, so
/// that what load_state then finds is the edit itself.
std::string resealed(std::string bytes) {
  const std::uint32_t crc = loca::detail::crc32(std::string_view(bytes).substr(8, bytes.size() - 12));
  for (int i = 0; i < 4; ++i) bytes[bytes.size() - 4 + static_cast<std::size_t>(i)] = static_cast<char>((crc >> (8 * i)) & 0xFF);
  return bytes;
}
}  // namespace

TEST_CASE("an agent state of another version is refused with a message") {
  const Agent agent(loca::Rng(13), 0.99);
  std::stringstream file;
  loca::save_state(file, agent, "agent");
  std::string bytes = file.str();
  // The agent's state follows the header: "LOCASTAT", two uint32, the kind as uint64 + 5 bytes.
  const std::size_t at = 8 + 4 + 4 + 8 + 5;
  bytes[at] = static_cast<char>(bytes[at] + 1);
  std::stringstream changed(resealed(bytes));
  Agent other(loca::Rng(14), 0.99);
  CHECK_THROWS_WITH_AS(loca::load_state(changed, other, "agent"), doctest::Contains("state version 2 or 3"), loca::Error);
  std::stringstream intact(file.str());
  loca::load_state(intact, other, "agent");
  CHECK(same_values(other, agent));
  // A version-2 state (before --inputs; its last byte, the inputs, absent) loads as normalised.
  std::string v2 = file.str();
  REQUIRE(static_cast<unsigned char>(v2[at]) == Agent::state_version);
  v2[at] = 2;
  REQUIRE(v2[v2.size() - 5] == static_cast<char>(loca::StateInputs::normalised));
  v2.erase(v2.size() - 5, 1);
  std::stringstream old(resealed(v2));
  Agent raw(loca::Rng(14), 0.99, loca::NonlinearDynaParams{.inputs = loca::StateInputs::raw});
  loca::load_state(old, raw, "agent");
  CHECK(raw.params().inputs == loca::StateInputs::normalised);
  CHECK(same_values(raw, agent));
  CHECK(raw.value({-0.5, 0.01}) == agent.value({-0.5, 0.01}));
}

TEST_CASE("raw state inputs: the networks see (x, v) as they are, as in the paper's code") {
  // learning_buffer and batch 1: the model's mini-batch is the one transition.
  const loca::NonlinearDynaParams p{.learning_buffer = 1, .planning_buffer = 1, .sampling = loca::BufferSampling::uniform,
                                    .batch = 1, .model_steps = 1, .planning_steps = 0, .inputs = loca::StateInputs::raw};
  Agent agent(loca::Rng(41), 0.99, p);
  const Agent normalised(loca::Rng(41), 0.99);  // the same weights, normalised inputs
  const CarState s{-0.4, 0.02}, s2{-0.38, 0.021};
  CHECK(agent.encode(s) == Eigen::Vector2d(-0.4, 0.02));
  CHECK(normalised.encode(s) == Agent::normalise(s));
  CHECK(agent.decode(agent.encode(s)).x == s.x);
  CHECK(agent.decode(agent.encode(s)).v == s.v);
  CHECK(normalised.decode(normalised.encode(s)).x == doctest::Approx(s.x).epsilon(1e-14).scale(0));
  CHECK(normalised.decode(normalised.encode(s)).v == doctest::Approx(s.v).epsilon(1e-14).scale(0));
  // Acting and inspection read the networks at (x, v).
  for (int a = 0; a < 3; ++a) {
    CHECK(agent.q_value(s, a) == outputs_at(agent.q_network(a), agent.encode(s))(0));
    CHECK(agent.reward_model(s, a) == outputs_at(agent.reward_network(a), agent.encode(s))(0));
    CHECK(agent.q_value(s, a) != normalised.q_value(s, a));
  }
  // One model step follows the gradient of the loss in raw coordinates.
  const Agent before = agent;
  const int a = 1;
  loca::Rng rng(42);
  agent.observe(T{s, a, 0.0, s2, false, false}, rng);
  const Eigen::Vector2d x(s.x, s.v), target(s2.x, s2.v);
  const auto gd = fd_gradient(before.dynamics_network(a), [&](const auto& net) {
    return 0.5 * (target - (x + outputs_at(net, x))).squaredNorm();
  });
  CHECK(same_gradient(agent.dynamics_network(a), gd));
  CHECK(check_first_adam_step(before.dynamics_network(a), agent.dynamics_network(a), gd, p.beta) > 100);
  CHECK((agent.predicted_next(s, a) - (x + outputs_at(agent.dynamics_network(a), x))).norm() < 1e-15);
  // The model error stays in normalised units: the same number whatever the agent's inputs.
  double dyn = 0;
  const CarState centre{-0.35, 0.0};  // the one state of the n = 1 lattice
  for (int b = 0; b < 3; ++b)
    dyn += (Agent::normalise(agent.decode(agent.predicted_next(centre, b))) -
            Agent::normalise(loca::MountainCarLoCA::dynamics(centre, b).first))
               .squaredNorm();
  CHECK(driver::nonlinear_model_error(agent, loca::Task::A, 1).dynamics_rms == doctest::Approx(std::sqrt(dyn / 3)));
  // Saved and loaded with the rest of the agent.
  std::stringstream file;
  loca::save_state(file, agent, "agent");
  Agent other(loca::Rng(43), 0.99);
  loca::load_state(file, other, "agent");
  CHECK(other.params().inputs == loca::StateInputs::raw);
  CHECK(other.value(s) == agent.value(s));
  CHECK(other.predicted_next(s, a) == agent.predicted_next(s, a));
}

TEST_CASE("per-action value networks: targets refreshed together; save and resume continue exactly") {
  loca::NonlinearDynaParams p;
  p.q_network = loca::QNetwork::per_action;
  p.batch = 4;
  p.target_update = 10;
  p.learning_buffer = p.planning_buffer = 100;
  {
    Agent agent(loca::Rng(7), 0.99, p);
    loca::MountainCarLoCA env;
    loca::Rng rng(8);
    auto s = env.reset(loca::Start::phase1, rng);
    for (int t = 1; t <= 25; ++t) {
      const int a = agent.act(s, rng);
      const auto r = env.step(a, rng);
      agent.observe(T{s, a, r.reward, r.observation, r.terminated, r.truncated}, rng);
      s = (r.terminated || r.truncated) ? env.reset(loca::Start::phase1, rng) : r.observation;
      for (int b = 0; b < 3; ++b) {
        CAPTURE(t);
        CAPTURE(b);
        const bool same = agent.target_network(b).parameters() == agent.q_network(b).parameters();
        // Before the first copy a q_b may not have moved yet: with a planning buffer of a few
        // states, its action can be missing from every batch (a zero gradient moves nothing).
        if (t < p.batch || t % 10 == 0) CHECK(same);
        else if (t > 10) CHECK(!same);
      }
    }
  }
  loca::Schedule sched = loca::mountaincar_schedule(300);
  sched.eval_interval = 100;
  sched.eval_episodes = 2;
  const Agent agent(loca::Rng(11), 0.99, p);
  loca::Experiment whole(loca::MountainCarLoCA(), agent, sched, 1, 0);
  whole.run();
  loca::Experiment first(loca::MountainCarLoCA(), agent, sched, 1, 0);
  first.run(333);
  std::stringstream file;
  loca::save_state(file, first, "nonlinear");
  // Loading takes the file's layout: an agent built with the shared network becomes per-action.
  loca::NonlinearDynaParams shared = p;
  shared.q_network = loca::QNetwork::shared;
  loca::Experiment second(loca::MountainCarLoCA(), Agent(loca::Rng(99), 0.99, shared), sched, 5, 5);
  loca::load_state(file, second, "nonlinear");
  CHECK(second.agent().params().q_network == loca::QNetwork::per_action);
  second.run();
  for (int b = 0; b < 3; ++b) CHECK(second.agent().q_network(b).parameters() == whole.agent().q_network(b).parameters());
  REQUIRE(second.evaluations().size() == whole.evaluations().size());
  for (std::size_t i = 0; i < whole.evaluations().size(); ++i)
    CHECK(second.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
  // The shared layout is another agent: other values after the same training.
  loca::Experiment other(loca::MountainCarLoCA(), Agent(loca::Rng(11), 0.99, shared), sched, 1, 0);
  other.run();
  CHECK(other.agent().value({-0.5, 0.0}) != whole.agent().value({-0.5, 0.0}));
}
