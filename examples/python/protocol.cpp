// The protocol for Python: phases and schedules, loca.Experiment over a Python agent, the
// optimal returns, the summaries with their verdict and LoCA regret.
#include <cmath>

#include "protocol.hpp"

namespace loca_python {
namespace {
using namespace pybind11::literals;

OptimalOptions optimal_options(int oracle_episodes, py::handle oracle_seed, int grid) {
  if (oracle_episodes < 1) throw loca::Error("oracle_episodes must be at least 1, got " + std::to_string(oracle_episodes));
  // 4001 x 4001 nodes take about 1.3 GB.
  if (grid < 3 || grid > 4001) throw loca::Error("grid must lie in [3, 4001], got " + std::to_string(grid));
  return {oracle_episodes, to_u64(oracle_seed, "oracle_seed"), grid};
}

/// The curve of an experiment: NumPy arrays phase, step, mean_return, top_terminal_fraction.
py::dict curve(const std::vector<loca::Evaluation>& evals) {
  const auto n = static_cast<py::ssize_t>(evals.size());
  py::array_t<std::int64_t> phase(n), step(n);
  py::array_t<double> mean_return(n), top(n);
  for (py::ssize_t i = 0; i < n; ++i) {
    const auto& e = evals[static_cast<std::size_t>(i)];
    phase.mutable_at(i) = e.phase;
    step.mutable_at(i) = e.step;
    mean_return.mutable_at(i) = e.mean_return;
    top.mutable_at(i) = e.top_terminal_fraction;
  }
  return py::dict("phase"_a = phase, "step"_a = step, "mean_return"_a = mean_return, "top_terminal_fraction"_a = top);
}

bool same_schedule(const loca::Schedule& a, const loca::Schedule& b) {
  if (a.phases.size() != b.phases.size()) return false;
  for (std::size_t i = 0; i < a.phases.size(); ++i)
    if (a.phases[i].task != b.phases[i].task || a.phases[i].start != b.phases[i].start ||
        a.phases[i].steps != b.phases[i].steps)
      return false;
  return a.eval_interval == b.eval_interval && a.eval_episodes == b.eval_episodes &&
         a.top_terminal_episodes == b.top_terminal_episodes && a.evaluate_at_start == b.evaluate_at_start;
}

/// loca::summarize over experiments of one environment and schedule, as a dict.
py::dict summarize(const std::vector<const ExperimentBase*>& runs, py::handle optimal, int window, double near_optimal,
                   const OptimalOptions& o, const std::string& method) {
  if (runs.empty()) throw loca::Error("loca.summarize: no experiments given");
  if (window < 1) throw loca::Error("loca.summarize: window must be at least 1, got " + std::to_string(window));
  if (!(near_optimal > 0.0 && near_optimal <= 2.0))
    throw loca::Error("loca.summarize: near_optimal must lie in (0, 2], got " + loca::detail::shortest(near_optimal));
  const ExperimentBase& first = *runs.front();
  for (const ExperimentBase* r : runs) {
    if (r->domain() != first.domain() || !same_schedule(r->schedule(), first.schedule()))
      throw loca::Error("loca.summarize: the experiments differ in environment or schedule (" + first.domain() + " and " +
                        r->domain() + ")");
    if (!r->done()) throw loca::Error("loca.summarize: an experiment is not done (run it to the end first)");
  }
  std::pair<double, double> best;
  if (optimal.is_none()) {
    best = first.optimal(o);  // without the GIL
  } else {
    const auto pair = optimal.cast<std::vector<double>>();
    if (pair.size() != 2 || !(pair[0] > 0.0) || !(pair[1] > 0.0) || !std::isfinite(pair[0]) || !std::isfinite(pair[1]))
      throw loca::Error("loca.summarize: optimal must be two positive numbers (task A, task B), got " + repr_of(optimal));
    best = {pair[0], pair[1]};
  }
  std::vector<loca::RunResult> results(runs.size());
  std::vector<const loca::RunResult*> ptrs;
  for (std::size_t i = 0; i < runs.size(); ++i) {
    results[i].method = method;
    results[i].run = static_cast<int>(runs[i]->run_index);
    results[i].evaluations = runs[i]->evaluations();
    ptrs.push_back(&results[i]);
  }
  const loca::SummaryOptions options{near_optimal, window};
  const loca::MethodSummary m = loca::summarize(
      method, ptrs, first.schedule(), [&](loca::Task t) { return t == loca::Task::A ? best.first : best.second; }, options);
  return py::dict("method"_a = m.method, "runs"_a = m.runs, "phase_end"_a = m.phase_end, "phase_stderr"_a = m.phase_stderr,
                  "fraction"_a = m.fraction, "verdict"_a = m.verdict, "loca_regret"_a = m.loca_regret,
                  "loca_regret_stderr"_a = m.loca_regret_stderr, "optimal"_a = py::make_tuple(best.first, best.second));
}

std::unique_ptr<ExperimentBase> make_experiment(py::object env, py::object agent, py::handle schedule_arg,
                                                py::handle seed_arg, py::handle run_arg) {
  const std::uint64_t seed = to_u64(seed_arg, "loca.Experiment: seed"), run = to_u64(run_arg, "loca.Experiment: run");
  auto e = with_env(env, "loca.Experiment", [&](const auto& cenv) -> std::unique_ptr<ExperimentBase> {
    using Env = std::remove_cvref_t<decltype(cenv)>;
    loca::Schedule schedule;
    if (!schedule_arg.is_none()) {
      if (!py::isinstance<loca::Schedule>(schedule_arg))
        throw loca::Error("loca.Experiment: schedule must be a loca.Schedule or None, got " + repr_of(schedule_arg));
      schedule = schedule_arg.cast<loca::Schedule>();
    } else if constexpr (std::is_same_v<Env, Grid>) {
      schedule = loca::gridworld_schedule();
    } else if constexpr (std::is_same_v<Env, Car>) {
      schedule = loca::mountaincar_schedule();
    } else {
      schedule = loca::planet_cpu_schedule();
    }
    return std::make_unique<ExperimentOf<Env>>(cenv, agent, std::move(schedule), seed, run);
  });
  e->env = std::move(env);
  e->agent = std::move(agent);
  e->seed = seed;
  e->run_index = run;
  return e;
}

std::vector<const ExperimentBase*> experiment_list(py::handle experiments) {
  std::vector<const ExperimentBase*> out;
  if (py::isinstance<ExperimentBase>(experiments)) return {&experiments.cast<const ExperimentBase&>()};
  for (const auto e : py::iter(experiments)) {
    if (!py::isinstance<ExperimentBase>(e)) throw loca::Error("loca.summarize: not a loca.Experiment: " + repr_of(e));
    out.push_back(&e.cast<const ExperimentBase&>());
  }
  return out;
}

std::string phase_repr(const loca::Phase& p) {
  return std::string("loca.Phase('") + loca::to_string(p.task) + "', '" + start_name(p.start) + "', " +
         std::to_string(p.steps) + ")";
}
py::tuple phase_tuple(const loca::Phase& p) { return py::make_tuple(loca::to_string(p.task), start_name(p.start), p.steps); }

}  // namespace

void bind_protocol(py::module_& m) {
  py::class_<loca::Phase>(m, "Phase", "Phase(task, start, steps): a phase of the protocol (its task and start distribution).")
      .def(py::init([](const std::string& task, const std::string& start, std::int64_t steps) {
             return loca::Phase{parse_task(task), parse_start(start), steps};
           }),
           "task"_a, "start"_a, "steps"_a)
      .def_property(
          "task", [](const loca::Phase& p) { return loca::to_string(p.task); },
          [](loca::Phase& p, const std::string& t) { p.task = parse_task(t); })
      .def_property(
          "start", [](const loca::Phase& p) { return start_name(p.start); },
          [](loca::Phase& p, const std::string& s) { p.start = parse_start(s); })
      .def_readwrite("steps", &loca::Phase::steps)
      .def("__eq__", [](const loca::Phase& a, const loca::Phase& b) { return phase_tuple(a).equal(phase_tuple(b)); })
      .def("__repr__", &phase_repr);

  py::class_<loca::Schedule>(m, "Schedule", R"(The protocol's schedule (loca::Schedule): phases, and evaluations of
eval_episodes episodes every eval_interval training steps, at the end of every phase and (with
evaluate_at_start) before training; top_terminal_episodes > 0 also measures the top-terminal
fraction behind the LoCA regret. `phases` is a copy: assign a list to change it.)")
      .def(py::init([](std::vector<loca::Phase> phases, std::int64_t eval_interval, int eval_episodes,
                       int top_terminal_episodes, bool evaluate_at_start) {
             loca::Schedule s;
             s.phases = std::move(phases);
             s.eval_interval = eval_interval;
             s.eval_episodes = eval_episodes;
             s.top_terminal_episodes = top_terminal_episodes;
             s.evaluate_at_start = evaluate_at_start;
             s.validate();
             return s;
           }),
           "phases"_a, "eval_interval"_a = 500, "eval_episodes"_a = 100, "top_terminal_episodes"_a = 0,
           "evaluate_at_start"_a = true)
      .def_readwrite("phases", &loca::Schedule::phases)
      .def_readwrite("eval_interval", &loca::Schedule::eval_interval)
      .def_readwrite("eval_episodes", &loca::Schedule::eval_episodes)
      .def_readwrite("top_terminal_episodes", &loca::Schedule::top_terminal_episodes)
      .def_readwrite("evaluate_at_start", &loca::Schedule::evaluate_at_start)
      .def("total_steps", &loca::Schedule::total_steps)
      .def("phase_end", &loca::Schedule::phase_end, "i"_a, "Training steps at the end of phase i (0-based).")
      // Checked first: attributes may have been set to values the constructor refuses (an
      // eval_interval of 0 would divide by zero).
      .def(
          "evaluation_points",
          [](const loca::Schedule& s) {
            s.validate();
            return s.evaluation_points();
          },
          "The (phase, step) of every evaluation, in order (phases 1-based).")
      .def("evaluation_count",
           [](const loca::Schedule& s) {
             s.validate();
             return s.evaluation_count();
           })
      .def("validate", &loca::Schedule::validate)
      .def("copy", [](const loca::Schedule& s) { return s; })
      .def("__repr__", [](const loca::Schedule& s) {
        std::string r = "loca.Schedule([";
        for (std::size_t i = 0; i < s.phases.size(); ++i) {
          if (i > 0) r += ", ";
          r += phase_repr(s.phases[i]);
        }
        return r + "], eval_interval=" + std::to_string(s.eval_interval) + ", eval_episodes=" +
               std::to_string(s.eval_episodes) + ", top_terminal_episodes=" + std::to_string(s.top_terminal_episodes) +
               ", evaluate_at_start=" + (s.evaluate_at_start ? "True" : "False") + ")";
      });

  m.def("loca_phases", &loca::loca_phases, "steps1"_a, "steps2"_a, "steps3"_a,
        "The three LoCA phases: task A from phase1, task B from phase2 (the T1-zone), task B from phase3 (none when "
        "steps3 is 0).");
  m.def("gridworld_schedule", &loca::gridworld_schedule, "Table A.1: 100,000 / 50,000 / 50,000 steps.");
  m.def("mountaincar_schedule", &loca::mountaincar_schedule, "phase_steps"_a = 2000000,
        "Table C.2: two phases of phase_steps, 10 evaluation episodes every 10,000 steps.");
  m.def("nonlinear_dyna_schedule", &loca::nonlinear_dyna_schedule, "Table C.5: phases of 1,500,000 steps.");
  m.def("planet_schedule", &loca::planet_schedule, "The paper's PlaNet schedule in decisions (Table B.1).");
  m.def("planet_cpu_schedule", &loca::planet_cpu_schedule, "The CPU configuration's PlaNet schedule in decisions.");
  m.def("planet_pixel_schedule", &loca::planet_pixel_schedule,
        "The pixel configuration's PlaNet schedule (a longer phase 1 than the CPU one's).");
  m.def("dreamerv2_schedule", &loca::dreamerv2_schedule, "The paper's DreamerV2 schedule in decisions (Table B.1).");
  m.def("dreamerv2_cpu_schedule", &loca::dreamerv2_cpu_schedule, "The CPU configuration's DreamerV2 schedule.");
  m.def("dreamerv2_pixel_schedule", &loca::dreamerv2_pixel_schedule,
        "The pixel configuration's DreamerV2 schedule (a longer phase 1 than the CPU one's).");

  py::class_<ExperimentBase>(m, "Experiment", R"(Experiment(env, agent, schedule=None, seed=1, run=0): the LoCA protocol
(loca::Experiment, Section 2.3 of the paper) driving a Python agent.

The agent is any object with
    act(observation, rng) -> action
    observe(observation, action, reward, next_observation, terminated, truncated, rng)
    evaluation_policy() -> policy, a callable policy(observation, rng) -> action (frozen
        greedy policy; may have begin_episode(observation, rng))
and optionally begin_episode(observation, rng) and begin_phase(phase, rng). rng is the
loca.Rng of the run's agent stream (the evaluation stream for the policy): draw from it, and a
seed gives the same run as the same agent in C++. The agent is never told that a phase changed.
schedule None: the environment's study schedule (gridworld_schedule, mountaincar_schedule,
planet_cpu_schedule).)")
      .def(py::init(&make_experiment), "env"_a, "agent"_a, "schedule"_a = py::none(), "seed"_a = 1, "run"_a = 0)
      .def("step", &ExperimentBase::step, "One training step (and the evaluations and phase switch it brings).")
      .def(
          "run",
          [](ExperimentBase& e, py::handle max_steps) {
            return e.run(max_steps.is_none() ? std::numeric_limits<std::int64_t>::max() : max_steps.cast<std::int64_t>());
          },
          "max_steps"_a = py::none(), "Steps until done, or max_steps more training steps; returns the steps taken.")
      .def_property_readonly("done", &ExperimentBase::done)
      .def_property_readonly("steps", &ExperimentBase::steps)
      .def_property_readonly("total_steps", &ExperimentBase::total_steps)
      .def_property_readonly("phase", &ExperimentBase::phase, "The phase being trained (1-based).")
      .def_property_readonly("schedule", &ExperimentBase::schedule)
      .def_readonly("env", &ExperimentBase::env)
      .def_readonly("agent", &ExperimentBase::agent)
      .def_readonly("seed", &ExperimentBase::seed)
      .def_readonly("run_index", &ExperimentBase::run_index)
      .def(
          "curve", [](const ExperimentBase& e) { return curve(e.evaluations()); },
          "The evaluations so far: a dict of NumPy arrays phase, step, mean_return, top_terminal_fraction (NaN where not "
          "measured).")
      .def(
          "streams",
          [](const ExperimentBase& e) {
            const loca::RunStreams s = e.streams();
            return py::dict("environment"_a = PyRng(s.environment), "agent"_a = PyRng(s.agent),
                            "evaluation"_a = PyRng(s.evaluation));
          },
          "Copies of the run's three generators in their present state.")
      .def(
          "summary",
          [](const ExperimentBase& e, py::handle optimal, int window, double near_optimal, int oracle_episodes,
             py::handle oracle_seed, int grid, const std::string& method) {
            return summarize({&e}, optimal, window, near_optimal, optimal_options(oracle_episodes, oracle_seed, grid), method);
          },
          "optimal"_a = py::none(), "window"_a = 5, "near_optimal"_a = 0.9, "oracle_episodes"_a = 1000, "oracle_seed"_a = 1,
          "grid"_a = 1001, "method"_a = "python", "loca.summarize([self], ...).");

  m.def(
      "summarize",
      [](py::handle experiments, py::handle optimal, int window, double near_optimal, int oracle_episodes,
         py::handle oracle_seed, int grid, const std::string& method) {
        return summarize(experiment_list(experiments), optimal, window, near_optimal,
                         optimal_options(oracle_episodes, oracle_seed, grid), method);
      },
      "experiments"_a, "optimal"_a = py::none(), "window"_a = 5, "near_optimal"_a = 0.9, "oracle_episodes"_a = 1000,
      "oracle_seed"_a = 1, "grid"_a = 1001, "method"_a = "python",
      R"(The runs' summary (loca::summarize): per phase the mean over runs of the mean of its last `window`
evaluations (phase_end, phase_stderr), as a fraction of the task's optimal return (fraction),
the verdict (adaptive, non-adaptive, no assessment; near-optimal means fraction >= near_optimal)
and the LoCA regret (with top_terminal_episodes > 0). optimal: (task A, task B), or None for
loca.optimal_returns(env, oracle_episodes, oracle_seed, grid).)");

  m.def(
      "optimal_returns",
      [](py::handle env, int oracle_episodes, py::handle oracle_seed, int grid) {
        const OptimalOptions o = optimal_options(oracle_episodes, oracle_seed, grid);
        return with_env(env, "loca.optimal_returns", [&](const auto& cenv) {
          const auto copy = cenv;
          py::gil_scoped_release unlocked;
          return optimal_of(copy, o);
        });
      },
      "env"_a, "oracle_episodes"_a = 1000, "oracle_seed"_a = 1, "grid"_a = 1001,
      R"((task A, task B): the optimal evaluation returns behind "fraction of optimal", as the C++ studies
compute them: value iteration for the grid (exact), dynamic programming on a grid x grid
lattice for the car (loca::mountaincar_optimal_return), the planner's mean return over
oracle_episodes evaluation starts for the reacher (loca::reacher::oracle_return, a lower bound).)");

  m.def(
      "evaluate_policy",
      [](py::handle env, py::object policy, py::object rng, const std::string& start, int episodes) {
        if (episodes < 1) throw loca::Error("loca.evaluate_policy: episodes must be at least 1");
        if (!py::isinstance<PyRng>(rng)) throw loca::Error("loca.evaluate_policy: rng must be a loca.Rng, got " + repr_of(rng));
        const loca::Start s = parse_start(start);
        return with_env(env, "loca.evaluate_policy", [&](const auto& cenv) {
          auto e = cenv;
          using Env = std::remove_cvref_t<decltype(cenv)>;
          loca::Rng& r = rng.cast<PyRng&>().get();
          auto rngs = std::make_shared<LentRngs>(std::weak_ptr<const void>());
          rngs->add(&r, rng);
          PyPolicy<Env> p(policy, rngs);
          return loca::evaluate_policy(e, p, s, episodes, r);
        });
      },
      "env"_a, "policy"_a, "rng"_a, "start"_a = "evaluation", "episodes"_a = 100,
      "The mean discounted return of policy(observation, rng) over `episodes` episodes from `start` in env's task "
      "(loca::evaluate_policy), drawing from rng.");
}

}  // namespace loca_python
