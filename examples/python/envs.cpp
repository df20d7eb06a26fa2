// The environments for Python: GridWorldLoCA, MountainCarLoCA and ReacherLoCA (state or pixels),
// one at a time (Gymnasium's Env API) or N at a time (its VectorEnv API).
#include "envs.hpp"

namespace loca_python {
namespace {
using namespace pybind11::literals;

constexpr const char* reset_doc = R"(reset(seed=None, options=None) -> (observation, info)

Starts an episode from the start distribution `start`. seed: restarts the generator as
loca.Rng.stream(seed, 0, "environment"), the environment stream of run 0 of an experiment
with that seed. options: {"task": "A"|"B", "start": "phase1"|"phase2"|"phase3"|"evaluation"|
"top_terminal"} sets env.task and env.start (they stay set) before the reset.)";

constexpr const char* step_doc = R"(step(action) -> (observation, reward, terminated, truncated, info)

terminated: a terminal (T1 or T2) was entered; truncated: the episode was cut by its step cap
(not a terminal). info["terminal"] names the terminal ("none", "T1", "T2"; not for the reacher).)";

/// (q1, q2, qd1, qd2), (x, v) or the state id.
py::object state_tuple(const Grid& env) { return py::int_(env.state()); }
py::object state_tuple(const Car& env) { return py::make_tuple(env.state().x, env.state().v); }
py::object state_tuple(const Reacher& env) {
  const auto s = env.state();
  return py::make_tuple(s.q1, s.q2, s.qd1, s.qd2);
}

/// A fresh 64 x 64 x 3 frame of the reacher's current state.
py::array render(const ReacherKind& kind, const Reacher& env) {
  auto frame = empty_array<std::uint8_t>({image_size, image_size, 3});
  if (kind.renderer) {
    kind.renderer->render(env.state(), frame.mutable_data());
  } else {
    const Renderer r;
    r.render(env.state(), frame.mutable_data());
  }
  return frame;
}

template <class K>
py::class_<GymEnv<K>> bind_env(py::module_& m, const char* doc) {
  using E = GymEnv<K>;
  py::class_<E> c(m, K::name, doc);
  c.def("reset", &E::reset, "seed"_a = py::none(), "options"_a = py::none(), reset_doc)
      .def("step", &E::step, "action"_a, step_doc)
      .def_property_readonly("observation_space", &E::observation_space)
      .def_property_readonly("action_space", &E::action_space)
      .def_property("task", &E::task, &E::set_task, "The task, \"A\" or \"B\" (Section 2.1 of the paper).")
      .def_property("start", &E::start, &E::set_start,
                    "The start distribution of the next reset: phase1, phase2, phase3, evaluation or top_terminal.")
      .def_property("rng", &E::rng, &E::set_rng, "The loca.Rng the environment draws from (shared, not copied).")
      .def_property_readonly("state", [](const E& e) { return state_tuple(e.env()); }, "The environment's state.")
      .def_property_readonly("steps_in_episode", [](const E& e) { return e.env().steps_in_episode(); })
      .def_property_readonly("discount", [](const E& e) { return e.env().discount(); })
      .def_property_readonly("running", &E::running, "Whether an episode is running (step may be called).")
      .def_property_readonly("unwrapped", [](py::object self) { return self; })
      .def("close", [](const E&) {});
  return c;
}

template <class K>
py::class_<VecEnv<K>> bind_vec(py::module_& m, const std::string& name, const char* doc) {
  using V = VecEnv<K>;
  py::class_<V> c(m, name.c_str(), doc);
  c.def("reset", &V::reset, "seed"_a = py::none(), "options"_a = py::none(),
        "reset(seed=None, options=None) -> (observations, info): resets all N environments; with a seed, environment i "
        "draws from loca.Rng.stream(seed, i, \"environment\").")
      .def("step", &V::step, "actions"_a,
           "step(actions) -> (observations, rewards, terminated, truncated, info), arrays of N rows; info[\"terminal\"] "
           "(grid and car): 0 none, 1 T1, 2 T2. An environment whose episode ended is reset at the next call.")
      .def_property_readonly("num_envs", &V::num_envs)
      .def_property_readonly("single_observation_space", [](const V& v) { return v.kind().observation_space(); })
      .def_property_readonly("single_action_space", [](const V& v) { return v.kind().action_space(); })
      .def_property_readonly("observation_space",
                             [](const V& v) { return space("batch")(v.kind().observation_space(), v.num_envs()); })
      .def_property_readonly("action_space",
                             [](const V& v) { return space("batch")(v.kind().action_space(), v.num_envs()); })
      .def_property("task", &V::task, &V::set_task)
      .def_property("start", &V::start, &V::set_start)
      .def_property_readonly("autoreset_mode", [](const V&) { return "next_step"; })
      .def_property_readonly("unwrapped", [](py::object self) { return self; })
      .def("close", [](const V&) {});
  return c;
}

}  // namespace

void bind_envs(py::module_& m) {
  bind_env<GridKind>(m, R"(GridWorldLoCA(stochasticity=0.25): the paper's 4 x 25 grid (Section 3, Table A.1).

Observation: the state id (row * 25 + column, an int); actions 0 up, 1 right, 2 down, 3 left.
Discount 0.97; training episodes are cut after 100 steps, evaluation episodes after 40.)")
      .def(py::init([](double p) { return GymEnv<GridKind>(Grid(p), GridKind{}); }), "stochasticity"_a = 0.25)
      .def_property_readonly("stochasticity", [](const GymEnv<GridKind>& e) { return e.env().stochasticity(); })
      .def_property_readonly("render_mode", [](py::object) { return py::none(); })
      .def("__repr__", [](const GymEnv<GridKind>& e) {
        return "loca.GridWorldLoCA(stochasticity=" + loca::detail::shortest(e.env().stochasticity()) + ")";
      });

  const auto car = [](double p, const std::string& region) {
    return Car(p, loca::parse_name<loca::EvalRegion>(region, "MountainCarLoCA: eval_region"));
  };
  bind_env<CarKind>(m, R"(MountainCarLoCA(stochasticity=0.0, eval_region="paper") (Section 5, Appendix C.1).

Observation: float64 [x, v]; actions 0 push left, 1 none, 2 push right. Discount 0.99; episodes
are cut after 500 steps. eval_region "paper" ([-0.2, -0.1] x [-0.01, 0.01]) or "full".)")
      .def(py::init([car](double p, const std::string& region) { return GymEnv<CarKind>(car(p, region), CarKind{}); }),
           "stochasticity"_a = 0.0, "eval_region"_a = "paper")
      .def_property_readonly("stochasticity", [](const GymEnv<CarKind>& e) { return e.env().stochasticity(); })
      .def_property_readonly("eval_region", [](const GymEnv<CarKind>& e) { return loca::to_string(e.env().eval_region()); })
      .def_property_readonly("render_mode", [](py::object) { return py::none(); })
      .def("__repr__", [](const GymEnv<CarKind>& e) {
        return "loca.MountainCarLoCA(stochasticity=" + loca::detail::shortest(e.env().stochasticity()) +
               ", eval_region='" + loca::to_string(e.env().eval_region()) + "')";
      });

  bind_env<ReacherKind>(m, R"(ReacherLoCA(observation="state") (Section 4, Appendix B): the dm_control reacher
with T1 (up-right) and T2 (down-left) and the one-way zone around T1.

observation "state": float64 (q1, q2, q1', q2', T1 - finger, T2 - finger), shape (8,);
"pixels": uint8 (64, 64, 3), rendered into a fresh array. Action: float64 (2,) in [-1, 1]
(larger values are clipped by the motors). 500 decisions (1000 physics steps) per episode,
undiscounted; no step is terminated, the last is truncated.)")
      .def(py::init([](const std::string& observation) { return GymEnv<ReacherKind>(Reacher(), ReacherKind(observation)); }),
           "observation"_a = "state")
      .def_property_readonly("observation",
                             [](const GymEnv<ReacherKind>& e) { return e.kind().pixels ? "pixels" : "state"; })
      .def_property_readonly("render_mode", [](py::object) { return "rgb_array"; })
      .def("render", [](const GymEnv<ReacherKind>& e) { return render(e.kind(), e.env()); },
           "The current frame, uint8 (64, 64, 3), whatever the observation.")
      .def("__repr__", [](const GymEnv<ReacherKind>& e) {
        return std::string("loca.ReacherLoCA(observation='") + (e.kind().pixels ? "pixels" : "state") + "')";
      });

  bind_vec<GridKind>(m, "VectorGridWorldLoCA", "vector.GridWorldLoCA(num_envs, stochasticity=0.25)")
      .def(py::init([](int n, double p) { return VecEnv<GridKind>(n, Grid(p), GridKind{}); }), "num_envs"_a,
           "stochasticity"_a = 0.25);
  bind_vec<CarKind>(m, "VectorMountainCarLoCA", "vector.MountainCarLoCA(num_envs, stochasticity=0.0, eval_region='paper')")
      .def(py::init([car](int n, double p, const std::string& region) {
             return VecEnv<CarKind>(n, car(p, region), CarKind{});
           }),
           "num_envs"_a, "stochasticity"_a = 0.0, "eval_region"_a = "paper");
  bind_vec<ReacherKind>(m, "VectorReacherLoCA", "vector.ReacherLoCA(num_envs, observation='state')")
      .def(py::init([](int n, const std::string& observation) {
             return VecEnv<ReacherKind>(n, Reacher(), ReacherKind(observation));
           }),
           "num_envs"_a, "observation"_a = "state");
}

}  // namespace loca_python
