// loca.testing: C++ twins of Python agents, run through loca::Experiment in C++, for the tests
// that a Python agent gets the same curve; the pixel frame of ReacherLoCA<pixels>; the C++ rate
// of the Python environments' steps (the same work without the Python boundary).
#include <chrono>

#include "protocol.hpp"

namespace loca_python {
namespace {
using namespace pybind11::literals;

/// Tabular Q-learning, epsilon-greedy with optimistic initial values: the teaching example's
/// agent (examples/teaching_example.cpp), transcribed; examples/python/agents.py has its Python
/// twin.
class QLearning {
 public:
  QLearning(int states, int actions, double discount)
      : states_(states), actions_(actions), gamma_(discount), q_(static_cast<std::size_t>(states * actions), 4.0) {}

  void begin_episode(int, loca::Rng&) {}
  int act(int s, loca::Rng& rng) {
    if (rng.uniform() < epsilon_) return rng.integer(actions_);
    return greedy(s, rng);
  }
  void observe(const loca::Transition<int, int>& t, loca::Rng&) {
    double target = t.reward;
    if (!t.terminated) target += gamma_ * q(t.next_observation, argmax(t.next_observation));
    double& v = q_[index(t.observation, t.action)];
    v += alpha_ * (target - v);
  }
  loca::TabularGreedyPolicy evaluation_policy() const {
    return loca::TabularGreedyPolicy(states_, actions_, [this](int s, int a) { return q(s, a); });
  }

 private:
  std::size_t index(int s, int a) const { return static_cast<std::size_t>(s * actions_ + a); }
  double q(int s, int a) const { return q_[index(s, a)]; }
  int argmax(int s) const {
    int best = 0;
    for (int a = 1; a < actions_; ++a) best = q(s, a) > q(s, best) ? a : best;
    return best;
  }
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

/// Uniformly random actions, in training and in evaluation (agents.py's RandomAgent); it keeps
/// the observations of its first `record` act calls.
template <class Env>
class RandomAgent {
 public:
  using Obs = typename Env::Observation;
  using Action = typename Env::Action;
  struct Policy {
    Action operator()(const Obs&, loca::Rng& rng) const { return draw(rng); }
  };

  explicit RandomAgent(std::size_t record) : record_(record) {}
  void begin_episode(const Obs&, loca::Rng&) {}
  Action act(const Obs& o, loca::Rng& rng) {
    if (seen_.size() < record_) seen_.push_back(o);
    return draw(rng);
  }
  void observe(const loca::Transition<Obs, Action>&, loca::Rng&) {}
  Policy evaluation_policy() const { return {}; }
  const std::vector<Obs>& seen() const { return seen_; }

  static Action draw(loca::Rng& rng) {
    if constexpr (std::is_same_v<Action, int>) {
      return rng.integer(std::is_same_v<Env, Grid> ? Grid::actions : Car::actions);
    } else {
      const double u1 = rng.uniform(-1.0, 1.0);
      return Eigen::Vector2d(u1, rng.uniform(-1.0, 1.0));
    }
  }

 private:
  std::size_t record_;
  std::vector<Obs> seen_;
};

py::dict curve_of(const std::vector<loca::Evaluation>& evals) {
  py::list phase, step, mean_return, top;
  for (const auto& e : evals) {
    phase.append(e.phase);
    step.append(e.step);
    mean_return.append(e.mean_return);
    top.append(e.top_terminal_fraction);
  }
  const auto np = py::module_::import("numpy");
  return py::dict("phase"_a = np.attr("array")(phase, "dtype"_a = "int64"), "step"_a = np.attr("array")(step, "dtype"_a = "int64"),
                  "mean_return"_a = np.attr("array")(mean_return, "dtype"_a = "float64"),
                  "top_terminal_fraction"_a = np.attr("array")(top, "dtype"_a = "float64"));
}

py::dict summary_of(const loca::MethodSummary& m) {
  return py::dict("phase_end"_a = m.phase_end, "phase_stderr"_a = m.phase_stderr, "fraction"_a = m.fraction,
                  "verdict"_a = m.verdict, "loca_regret"_a = m.loca_regret, "loca_regret_stderr"_a = m.loca_regret_stderr);
}

/// The twin QLearning through loca::Experiment on GridWorldLoCA: its curve and summary.
py::dict qlearning(const loca::Schedule& schedule, std::uint64_t seed, std::uint64_t run, double stochasticity) {
  std::vector<loca::Evaluation> evals;
  loca::MethodSummary m;
  {
    py::gil_scoped_release unlocked;
    const Grid env(stochasticity);
    loca::Experiment exp(env, QLearning(env.num_states(), env.num_actions(), env.discount()), schedule, seed, run);
    exp.run();
    evals = exp.evaluations();
    loca::RunResult r;
    r.evaluations = evals;
    const double a = loca::optimal_return(env, loca::Task::A), b = loca::optimal_return(env, loca::Task::B);
    m = loca::summarize("q-learning", {&r}, schedule, [&](loca::Task t) { return t == loca::Task::A ? a : b; });
  }
  return py::dict("curve"_a = curve_of(evals), "summary"_a = summary_of(m));
}

/// The twin RandomAgent through loca::Experiment on env's environment: its curve and the first
/// observations it was given.
py::dict random_agent(py::handle env, const loca::Schedule& schedule, std::uint64_t seed, std::uint64_t run,
                      std::size_t record) {
  return with_env(env, "loca.testing.random_agent", [&](const auto& cenv) {
    using Env = std::remove_cvref_t<decltype(cenv)>;
    loca::Experiment exp(cenv, RandomAgent<Env>(record), schedule, seed, run);
    {
      py::gil_scoped_release unlocked;
      exp.run();
    }
    py::list seen;
    for (const auto& o : exp.agent().seen()) seen.append(to_python(o));
    return py::dict("curve"_a = curve_of(exp.evaluations()), "observations"_a = seen);
  });
}

/// ReacherLoCA<pixels>'s observation at joint angles (q1, q2).
py::object pixel_frame(double q1, double q2) {
  PixelReacher env;
  return to_python(env.reset_to({q1, q2, 0.0, 0.0}));
}

/// The Python environment's steps per second in C++: what its step does (the environment's step
/// and writing the observation into an array, a reset when an episode ends) without Python, with
/// random actions drawn beforehand.
template <class K>
double steps_per_second(const GymEnv<K>& py_env, std::int64_t steps) {
  using Env = typename K::Env;
  Env env = py_env.env();
  const K& kind = py_env.kind();
  loca::Rng rng(1), act_rng(2);
  std::vector<typename Env::Action> actions(4096);
  for (auto& a : actions) a = RandomAgent<Env>::draw(act_rng);
  std::vector<std::uint8_t> obs(static_cast<std::size_t>(64 * 64 * 3 * 8));
  py::gil_scoped_release unlocked;
  const auto t0 = std::chrono::steady_clock::now();
  env.reset(loca::Start::phase1, rng);
  for (std::int64_t t = 0; t < steps; ++t) {
    const auto r = env.step(actions[static_cast<std::size_t>(t) % actions.size()], rng);
    kind.write(env, obs.data());
    if (r.terminated || r.truncated) {
      env.reset(loca::Start::phase1, rng);
      kind.write(env, obs.data());
    }
  }
  return static_cast<double>(steps) / std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

void bind_testing(py::module_& m) {
  m.def("_testing_qlearning", &qlearning, "schedule"_a, "seed"_a = 1, "run"_a = 0, "stochasticity"_a = 0.25);
  m.def("_testing_random_agent", &random_agent, "env"_a, "schedule"_a, "seed"_a = 1, "run"_a = 0, "record"_a = 10);
  m.def("_testing_pixel_frame", &pixel_frame, "q1"_a, "q2"_a);
  m.def(
      "_testing_steps_per_second",
      [](py::handle env, std::int64_t steps) {
        if (steps < 1) throw loca::Error("steps must be at least 1");
        if (py::isinstance<GymEnv<GridKind>>(env)) return steps_per_second(env.cast<const GymEnv<GridKind>&>(), steps);
        if (py::isinstance<GymEnv<CarKind>>(env)) return steps_per_second(env.cast<const GymEnv<CarKind>&>(), steps);
        if (py::isinstance<GymEnv<ReacherKind>>(env)) return steps_per_second(env.cast<const GymEnv<ReacherKind>&>(), steps);
        throw loca::Error("steps_per_second: env must be one of the package's environments, got " + repr_of(env));
      },
      "env"_a, "steps"_a);
}

}  // namespace loca_python
