// The protocol for agents written in Python: PyAgent is a loca::Agent that forwards to a Python
// object, so that loca::Experiment itself runs the protocol (a Python agent gets what a C++
// agent gets, in the same order, from the same generators).
#pragma once

#include "envs.hpp"

namespace loca_python {

inline py::object required_method(py::handle obj, const char* name, const char* who) {
  if (!py::hasattr(obj, name))
    throw loca::Error(std::string(who) + ": the agent has no method '" + name +
                      "' (an agent needs act(observation, rng), observe(observation, action, reward, next_observation, "
                      "terminated, truncated, rng) and evaluation_policy())");
  return obj.attr(name);
}
inline py::object optional_method(py::handle obj, const char* name) {
  return py::hasattr(obj, name) ? py::object(obj.attr(name)) : py::object();
}

/// A Python object `o` built from the observation at one address, kept until that observation may
/// change: begin_episode, act and observe see the same observation, converted once.
template <class Obs>
class ObservationCache {
 public:
  py::object get(const Obs& o) {
    if (&o != at_ || !obj_) {
      obj_ = to_python(o);
      at_ = &o;
    }
    return obj_;
  }
  /// get(o), after which the observation at that address is expected to change.
  py::object take(const Obs& o) {
    py::object r = get(o);
    obj_ = py::object();
    at_ = nullptr;
    return r;
  }

 private:
  const Obs* at_ = nullptr;
  py::object obj_;
};

/// The policy an evaluation runs: policy(observation, rng) -> action, and policy.begin_episode
/// (observation, rng) at each reset when the Python policy has it.
template <class Env>
class PyPolicy {
 public:
  using Obs = typename Env::Observation;
  using Action = typename Env::Action;

  PyPolicy(py::object policy, std::shared_ptr<LentRngs> rngs) : rngs_(std::move(rngs)), call_(std::move(policy)) {
    if (!PyCallable_Check(call_.ptr()))
      throw loca::Error("the evaluation policy must be callable as policy(observation, rng) -> action, got " + repr_of(call_));
    begin_ = optional_method(call_, "begin_episode");
  }
  void begin_episode(const Obs& o, loca::Rng& rng) {
    if (begin_) begin_(cache_.get(o), rngs_->get(rng));
  }
  Action operator()(const Obs& o, loca::Rng& rng) {
    return action_from_python<Env>(call_(cache_.take(o), rngs_->get(rng)), "evaluation policy");
  }

 private:
  std::shared_ptr<LentRngs> rngs_;
  py::object call_, begin_;
  ObservationCache<Obs> cache_;
};

/// loca::Agent over a Python object with act, observe and evaluation_policy (begin_episode and
/// begin_phase when it has them).
template <class Env>
class PyAgent {
 public:
  using Obs = typename Env::Observation;
  using Action = typename Env::Action;

  PyAgent(py::handle agent, std::shared_ptr<LentRngs> rngs)
      : rngs_(std::move(rngs)),
        act_(required_method(agent, "act", "loca.Experiment")),
        observe_(required_method(agent, "observe", "loca.Experiment")),
        evaluation_policy_(required_method(agent, "evaluation_policy", "loca.Experiment")),
        begin_episode_(optional_method(agent, "begin_episode")),
        begin_phase_(optional_method(agent, "begin_phase")) {}

  void begin_episode(const Obs& o, loca::Rng& rng) {
    if (begin_episode_) begin_episode_(cache_.get(o), rngs_->get(rng));
  }
  Action act(const Obs& o, loca::Rng& rng) { return action_from_python<Env>(act_(cache_.get(o), rngs_->get(rng)), "agent.act"); }
  void observe(const loca::Transition<Obs, Action>& t, loca::Rng& rng) {
    observe_(cache_.take(t.observation), action_to_python(t.action), t.reward, to_python(t.next_observation), t.terminated,
             t.truncated, rngs_->get(rng));
  }
  void begin_phase(int phase, loca::Rng& rng) {
    if (begin_phase_) begin_phase_(phase, rngs_->get(rng));
  }
  PyPolicy<Env> evaluation_policy() const { return PyPolicy<Env>(evaluation_policy_(), rngs_); }

 private:
  std::shared_ptr<LentRngs> rngs_;
  py::object act_, observe_, evaluation_policy_, begin_episode_, begin_phase_;
  ObservationCache<Obs> cache_;
};

static_assert(loca::Agent<PyAgent<Grid>, Grid> && loca::Agent<PyAgent<Car>, Car> &&
              loca::Agent<PyAgent<Reacher>, Reacher> && loca::Agent<PyAgent<PixelReacher>, PixelReacher>);

/// The C++ environment a Python environment object holds, passed to f; an error for anything else.
template <class F>
auto with_env(py::handle env, const char* who, F&& f) {
  if (py::isinstance<GymEnv<GridKind>>(env)) return f(env.cast<const GymEnv<GridKind>&>().env());
  if (py::isinstance<GymEnv<CarKind>>(env)) return f(env.cast<const GymEnv<CarKind>&>().env());
  if (py::isinstance<GymEnv<ReacherKind>>(env)) {
    const auto& e = env.cast<const GymEnv<ReacherKind>&>();
    if (e.kind().pixels) return f(PixelReacher(e.env().model()));
    return f(e.env());
  }
  throw loca::Error(std::string(who) + ": env must be a loca.GridWorldLoCA, loca.MountainCarLoCA or loca.ReacherLoCA, got " +
                    repr_of(env));
}

/// How the optimal returns behind "fraction of optimal" are computed (the C++ studies' values).
struct OptimalOptions {
  int oracle_episodes = 1000;    ///< reacher: evaluation starts of the oracle (ReacherStudy)
  std::uint64_t oracle_seed = 1;  ///< reacher: the oracle's seed (run_reacher_study)
  int grid = 1001;               ///< mountain car: nodes per side of the DP grid (MountainCarStudy)
};

/// The optimal returns of tasks A and B: exact for the grid, dynamic programming for the car, the
/// planner's (a lower bound) for the reacher.
inline std::pair<double, double> optimal_of(const Grid& env, const OptimalOptions&) {
  return {loca::optimal_return(env, loca::Task::A), loca::optimal_return(env, loca::Task::B)};
}
inline std::pair<double, double> optimal_of(const Car& env, const OptimalOptions& o) {
  return {loca::mountaincar_optimal_return(env.stochasticity(), loca::Task::A, env.eval_region(), o.grid),
          loca::mountaincar_optimal_return(env.stochasticity(), loca::Task::B, env.eval_region(), o.grid)};
}
template <class C>
std::pair<double, double> optimal_of(const loca::ReacherLoCA<C>&, const OptimalOptions& o) {
  return {loca::reacher::oracle_return(loca::Task::A, o.oracle_episodes, o.oracle_seed).mean,
          loca::reacher::oracle_return(loca::Task::B, o.oracle_episodes, o.oracle_seed).mean};
}

/// What identifies an environment's optimum (runs of different ones are not summarised together).
inline std::string describe(const Grid& env) {
  return "GridWorldLoCA(stochasticity=" + loca::detail::shortest(env.stochasticity()) + ")";
}
inline std::string describe(const Car& env) {
  return "MountainCarLoCA(stochasticity=" + loca::detail::shortest(env.stochasticity()) + ", eval_region=" +
         loca::to_string(env.eval_region()) + ")";
}
template <class C>
std::string describe(const loca::ReacherLoCA<C>&) {
  return "ReacherLoCA";
}

/// What the Python class loca.Experiment sees of loca::Experiment<Env, PyAgent<Env>>.
class ExperimentBase {
 public:
  virtual ~ExperimentBase() = default;
  virtual void step() = 0;
  virtual std::int64_t run(std::int64_t max_steps) = 0;
  virtual bool done() const = 0;
  virtual std::int64_t steps() const = 0;
  virtual std::int64_t total_steps() const = 0;
  virtual int phase() const = 0;
  virtual const loca::Schedule& schedule() const = 0;
  virtual const std::vector<loca::Evaluation>& evaluations() const = 0;
  virtual loca::RunStreams streams() const = 0;
  virtual std::pair<double, double> optimal(const OptimalOptions& o) const = 0;
  virtual std::string domain() const = 0;

  py::object env, agent;
  std::uint64_t seed = 0, run_index = 0;
};

template <class Env>
class ExperimentOf final : public ExperimentBase {
 public:
  ExperimentOf(Env env, py::handle agent, loca::Schedule schedule, std::uint64_t seed, std::uint64_t run)
      : guard_(std::make_shared<int>(0)),
        rngs_(std::make_shared<LentRngs>(guard_)),
        exp_(std::move(env), PyAgent<Env>(agent, rngs_), std::move(schedule), seed, run) {}

  void step() override {
    guarded([&] { exp_.step(); });
  }
  std::int64_t run(std::int64_t max_steps) override {
    std::int64_t n = 0;
    guarded([&] { n = exp_.run(max_steps); });
    return n;
  }
  bool done() const override { return exp_.done(); }
  std::int64_t steps() const override { return exp_.steps(); }
  std::int64_t total_steps() const override { return exp_.total_steps(); }
  int phase() const override { return exp_.phase(); }
  const loca::Schedule& schedule() const override { return exp_.schedule(); }
  const std::vector<loca::Evaluation>& evaluations() const override { return exp_.evaluations(); }
  loca::RunStreams streams() const override { return exp_.streams(); }
  std::pair<double, double> optimal(const OptimalOptions& o) const override {
    const Env copy = exp_.env();
    py::gil_scoped_release unlocked;
    return optimal_of(copy, o);
  }
  std::string domain() const override { return describe(exp_.env()); }

 private:
  /// Runs f; an exception from the agent (or a bad action) leaves the protocol between two of its
  /// calls, so the experiment refuses to go on rather than continue from a half-made step. A step
  /// asked for while one is under way (by the agent, or by another thread while the agent's Python
  /// code runs) is refused too.
  template <class F>
  void guarded(F&& f) {
    if (!failure_.empty())
      throw loca::Error("loca.Experiment: an earlier step failed (" + failure_ + "); the experiment cannot continue");
    if (busy_) throw loca::Error("loca.Experiment: a step was asked for while the experiment is stepping");
    busy_ = true;
    try {
      f();
    } catch (std::exception& e) {  // py::error_already_set included
      const std::string what = e.what();
      failure_ = what.substr(0, what.find('\n'));
      busy_ = false;
      throw;
    }
    busy_ = false;
  }

  std::shared_ptr<int> guard_;  // lent generators draw only while it lives
  std::shared_ptr<LentRngs> rngs_;
  loca::Experiment<Env, PyAgent<Env>> exp_;
  std::string failure_;
  bool busy_ = false;  // read and written with the GIL held
};

}  // namespace loca_python
