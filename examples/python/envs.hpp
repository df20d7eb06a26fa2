// The environments as the Python classes hold them. A "kind" says, for one environment class,
// what its observation looks like as a NumPy array and how to write it from the environment's
// state; GymEnv (one environment, Gymnasium's Env API) and VecEnv (N of them stepped in one call,
// Gymnasium's VectorEnv API) are written once over the kinds.
#pragma once

#include <cstring>

#include "bindings.hpp"

namespace loca_python {

/// The classes of the package's spaces module (Python), made when first asked for.
inline py::object space(const char* name) { return py::module_::import("loca.spaces").attr(name); }

struct GridKind {
  using Env = Grid;
  static constexpr const char* name = "GridWorldLoCA";
  static constexpr bool has_terminals = true;
  py::dtype dtype() const { return py::dtype::of<std::int64_t>(); }
  std::vector<py::ssize_t> shape() const { return {}; }
  void write(const Env& env, void* out) const { *static_cast<std::int64_t*>(out) = env.state(); }
  py::object observation_space() const { return space("Discrete")(Env::states); }
  py::object action_space() const { return space("Discrete")(Env::actions); }
  static constexpr int actions = Env::actions;
};

struct CarKind {
  using Env = Car;
  static constexpr const char* name = "MountainCarLoCA";
  static constexpr bool has_terminals = true;
  py::dtype dtype() const { return py::dtype::of<double>(); }
  std::vector<py::ssize_t> shape() const { return {2}; }
  void write(const Env& env, void* out) const {
    double* o = static_cast<double*>(out);
    o[0] = env.state().x;
    o[1] = env.state().v;
  }
  py::object observation_space() const {
    return space("Box")(std::vector<double>{Env::x_min, Env::v_min}, std::vector<double>{Env::x_max, Env::v_max},
                        py::none(), py::dtype::of<double>());
  }
  py::object action_space() const { return space("Discrete")(Env::actions); }
  static constexpr int actions = Env::actions;
};

/// The reacher from its state vector or from 64 x 64 x 3 pixels: the dynamics are the same, so
/// both step a state-vector ReacherLoCA and the pixels are rendered from its joints straight into
/// the observation's array, as ReacherLoCA<pixels>::observe renders them into its frame.
struct ReacherKind {
  using Env = Reacher;
  static constexpr const char* name = "ReacherLoCA";
  static constexpr bool has_terminals = false;
  bool pixels = false;
  std::shared_ptr<const Renderer> renderer;  // pixels only; immutable, shared by copies

  explicit ReacherKind(std::string_view observation = "state") {
    if (observation == "pixels") {
      pixels = true;
      renderer = std::make_shared<const Renderer>();
    } else if (observation != "state") {
      throw loca::Error("ReacherLoCA: observation must be one of state|pixels, got '" + std::string(observation) + "'");
    }
  }
  py::dtype dtype() const { return pixels ? py::dtype::of<std::uint8_t>() : py::dtype::of<double>(); }
  std::vector<py::ssize_t> shape() const {
    return pixels ? std::vector<py::ssize_t>{image_size, image_size, 3} : std::vector<py::ssize_t>{8};
  }
  void write(const Env& env, void* out) const {
    if (pixels) {
      renderer->render(env.state(), static_cast<std::uint8_t*>(out));
    } else {
      const Reacher::StateVector o = env.observe();
      std::memcpy(out, o.data(), sizeof(double) * 8);
    }
  }
  py::object observation_space() const {
    if (pixels) return space("Box")(0, 255, py::make_tuple(image_size, image_size, 3), py::dtype::of<std::uint8_t>());
    const double inf = std::numeric_limits<double>::infinity();
    return space("Box")(-inf, inf, py::make_tuple(8), py::dtype::of<double>());
  }
  py::object action_space() const { return space("Box")(-1.0, 1.0, py::make_tuple(2), py::dtype::of<double>()); }
};

/// `shape` with `n` in front.
inline std::vector<py::ssize_t> batched(py::ssize_t n, std::vector<py::ssize_t> shape) {
  shape.insert(shape.begin(), n);
  return shape;
}
inline py::dict options_dict(py::handle options, const std::string& who) {
  if (options.is_none()) return py::dict();
  if (!py::isinstance<py::dict>(options)) throw loca::Error(who + ": options must be a dict or None, got " + repr_of(options));
  const auto d = py::reinterpret_borrow<py::dict>(options);
  for (const auto& [key, value] : d) {
    const std::string k = py::str(key);
    if (k != "task" && k != "start") throw loca::Error(who + ": unknown option '" + k + "' (the options are task and start)");
  }
  return d;
}
inline std::string text_of(py::handle value, const char* what) {
  if (!py::isinstance<py::str>(value))
    throw loca::Error(std::string(what) + " must be a string, got " + repr_of(value));
  return value.cast<std::string>();
}
/// reset's options, all read before any is applied (a bad one changes nothing).
struct ResetOptions {
  std::optional<loca::Task> task;
  std::optional<loca::Start> start;
  ResetOptions(py::handle options, const std::string& who) {
    const py::dict d = options_dict(options, who);
    if (d.contains("task")) task = parse_task(text_of(d["task"], "task"));
    if (d.contains("start")) start = parse_start(text_of(d["start"], "start"));
  }
};

/// One environment with Gymnasium's API.
template <class K>
class GymEnv {
 public:
  using Env = typename K::Env;

  GymEnv(Env env, K kind) : env_(std::move(env)), kind_(std::move(kind)) { set_rng(py::cast(PyRng(fresh_rng(0)))); }

  /// What reset(seed=s) restarts the generator with: the environment stream of run 0 of seed s,
  /// which is the stream loca::Experiment(env, agent, schedule, s, 0) steps its environment with.
  static loca::Rng fresh_rng(std::uint64_t seed) { return loca::Rng::stream(seed, 0, loca::Stream::environment); }

  py::tuple reset(py::handle seed_arg, py::handle options) {
    const std::optional<std::uint64_t> seed = optional_seed(seed_arg, std::string(K::name) + ".reset: seed");
    const ResetOptions opts(options, std::string(K::name) + ".reset");
    if (opts.task) env_.set_task(*opts.task);
    if (opts.start) start_ = *opts.start;
    if (seed) set_rng(py::cast(PyRng(fresh_rng(*seed))));
    env_.reset(start_, rng_->get());
    running_ = true;
    return py::make_tuple(observation(), py::dict());
  }

  py::tuple step(py::handle action) {
    if (!running_)
      throw loca::Error(std::string(K::name) + ".step: no episode is running: call reset() first, and again after an "
                        "episode ends");
    const auto a = action_from_python<Env>(action, step_name());
    const auto r = env_.step(a, rng_->get());  // the environment checks the action's value
    running_ = !r.terminated && !r.truncated;
    py::dict info;
    if constexpr (K::has_terminals) info["terminal"] = loca::to_string(r.terminal);
    return py::make_tuple(observation(), r.reward, r.terminated, r.truncated, std::move(info));
  }

  /// The observation of the current state as a fresh Python object (a NumPy array, or an int for
  /// the grid).
  py::object observation() const {
    if constexpr (std::is_same_v<K, GridKind>) {
      return py::int_(env_.state());
    } else {
      py::array a(kind_.dtype(), kind_.shape());
      kind_.write(env_, a.mutable_data());
      return a;
    }
  }

  std::string task() const { return loca::to_string(env_.task()); }
  void set_task(const std::string& t) { env_.set_task(parse_task(t)); }
  std::string start() const { return start_name(start_); }
  void set_start(const std::string& s) { start_ = parse_start(s); }
  py::object rng() const { return rng_object_; }
  void set_rng(py::object r) {
    if (!py::isinstance<PyRng>(r)) throw loca::Error(std::string(K::name) + ".rng must be a loca.Rng, got " + repr_of(r));
    rng_ = &r.cast<PyRng&>();
    rng_object_ = std::move(r);
  }
  py::object observation_space() {
    if (!observation_space_) observation_space_ = kind_.observation_space();
    return observation_space_;
  }
  py::object action_space() {
    if (!action_space_) action_space_ = kind_.action_space();
    return action_space_;
  }
  bool running() const { return running_; }
  const Env& env() const { return env_; }
  Env& env() { return env_; }
  const K& kind() const { return kind_; }

 private:
  static const char* step_name() {
    static const std::string n = std::string(K::name) + ".step";
    return n.c_str();
  }

  Env env_;
  K kind_;
  loca::Start start_ = loca::Start::phase1;
  bool running_ = false;
  py::object rng_object_;  // the loca.Rng the environment draws from
  PyRng* rng_ = nullptr;   // its C++ object, alive as long as rng_object_
  py::object observation_space_, action_space_;
};

/// Marks an object busy while its C++ loop runs without the GIL: a second thread calling it
/// meanwhile gets an error instead of racing it.
class BusyGuard {
 public:
  BusyGuard(bool& busy, const std::string& who) : busy_(busy) {
    if (busy_) throw loca::Error(who + ": called while another thread is stepping these environments");
    busy_ = true;
  }
  ~BusyGuard() { busy_ = false; }
  BusyGuard(const BusyGuard&) = delete;
  BusyGuard& operator=(const BusyGuard&) = delete;

 private:
  bool& busy_;
};

/// N environments stepped in one call, with Gymnasium's VectorEnv API and its "next step"
/// autoreset: the call after the one in which environment i's episode ended resets it (its action
/// is ignored, its reward 0). The C++ loop runs without the GIL.
template <class K>
class VecEnv {
 public:
  using Env = typename K::Env;
  using Action = typename Env::Action;

  VecEnv(int n, const Env& prototype, K kind) : kind_(std::move(kind)) {
    if (n < 1) throw loca::Error(std::string("vector.") + K::name + ": num_envs must be at least 1, got " + std::to_string(n));
    envs_.assign(static_cast<std::size_t>(n), prototype);
    seed(0);
    ended_.assign(static_cast<std::size_t>(n), 1);
  }

  int num_envs() const { return static_cast<int>(envs_.size()); }

  /// Environment i draws from the environment stream of run i of `seed`.
  void seed(std::uint64_t s) {
    rngs_.clear();
    for (std::size_t i = 0; i < envs_.size(); ++i) rngs_.push_back(loca::Rng::stream(s, i, loca::Stream::environment));
  }

  py::tuple reset(py::handle seed_arg, py::handle options) {
    const BusyGuard guard(busy_, name() + ".reset");
    const std::optional<std::uint64_t> s = optional_seed(seed_arg, name() + ".reset: seed");
    const ResetOptions opts(options, name() + ".reset");
    if (opts.task)
      for (auto& e : envs_) e.set_task(*opts.task);
    if (opts.start) start_ = *opts.start;
    if (s) seed(*s);
    py::array obs(kind_.dtype(), batched(num_envs(), kind_.shape()));
    auto* out = static_cast<char*>(obs.mutable_data());
    const auto stride = static_cast<std::size_t>(obs.itemsize() * (obs.size() / num_envs()));
    {
      py::gil_scoped_release unlocked;
      for (std::size_t i = 0; i < envs_.size(); ++i) {
        envs_[i].reset(start_, rngs_[i]);
        kind_.write(envs_[i], out + i * stride);
        ended_[i] = 0;
      }
    }
    started_ = true;
    return py::make_tuple(std::move(obs), py::dict());
  }

  py::tuple step(py::handle actions) {
    if (!started_) throw loca::Error(name() + ".step: call reset() first");
    const BusyGuard guard(busy_, name() + ".step");
    const std::vector<Action> a = read_actions(actions);
    const auto n = static_cast<py::ssize_t>(envs_.size());
    py::array obs(kind_.dtype(), batched(n, kind_.shape()));
    py::array_t<double> reward(n);
    py::array_t<bool> terminated(n), truncated(n);
    py::array_t<std::int8_t> terminal(n);
    auto* out = static_cast<char*>(obs.mutable_data());
    const auto stride = static_cast<std::size_t>(obs.itemsize() * (obs.size() / n));
    double* rw = reward.mutable_data();
    bool *te = terminated.mutable_data(), *tr = truncated.mutable_data();
    std::int8_t* tm = terminal.mutable_data();
    {
      py::gil_scoped_release unlocked;
      for (std::size_t i = 0; i < envs_.size(); ++i) {
        Env& env = envs_[i];
        if (ended_[i]) {
          env.reset(start_, rngs_[i]);
          ended_[i] = 0;
          rw[i] = 0.0;
          te[i] = tr[i] = false;
          tm[i] = 0;
        } else {
          const auto r = env.step(a[i], rngs_[i]);
          rw[i] = r.reward;
          te[i] = r.terminated;
          tr[i] = r.truncated;
          tm[i] = static_cast<std::int8_t>(r.terminal);
          ended_[i] = r.terminated || r.truncated;
        }
        kind_.write(env, out + i * stride);
      }
    }
    py::dict info;
    if constexpr (K::has_terminals) info["terminal"] = std::move(terminal);
    return py::make_tuple(std::move(obs), std::move(reward), std::move(terminated), std::move(truncated), std::move(info));
  }

  std::string task() const { return loca::to_string(envs_.front().task()); }
  void set_task(const std::string& t) {
    const loca::Task task = parse_task(t);
    const BusyGuard guard(busy_, name() + ".task");
    for (auto& e : envs_) e.set_task(task);
  }
  std::string start() const { return start_name(start_); }
  void set_start(const std::string& s) {
    const loca::Start start = parse_start(s);
    const BusyGuard guard(busy_, name() + ".start");
    start_ = start;
  }
  const K& kind() const { return kind_; }
  std::string name() const { return std::string("vector.") + K::name; }

 private:
  /// All N actions, checked before any environment steps (a bad batch changes nothing).
  std::vector<Action> read_actions(py::handle actions) const {
    const std::string who = name() + ".step";
    const py::array given = py::array::ensure(actions);
    if (!given) throw loca::Error(who + ": the actions must be an array, got " + repr_of(actions));
    const auto n = static_cast<py::ssize_t>(envs_.size());
    std::vector<Action> out(envs_.size());
    if constexpr (std::is_same_v<Action, int>) {
      const char kind = given.dtype().kind();
      if (kind != 'i' && kind != 'u' && kind != 'b')
        throw loca::Error(who + ": the actions must be integers, got dtype " + given.dtype().attr("name").cast<std::string>());
      if (given.ndim() != 1 || given.shape(0) != n)
        throw loca::Error(who + ": the actions must have shape (" + std::to_string(n) + ",), got shape " + shape_text(given));
      const auto a = py::array_t<std::int64_t, py::array::c_style | py::array::forcecast>::ensure(given);
      for (py::ssize_t i = 0; i < n; ++i) {
        const std::int64_t v = a.at(i);
        if (v < 0 || v >= K::actions)
          throw loca::Error(who + ": actions[" + std::to_string(i) + "] must lie in [0, " + std::to_string(K::actions) +
                            "), got " + std::to_string(v));
        out[static_cast<std::size_t>(i)] = static_cast<int>(v);
      }
    } else {
      const auto a = py::array_t<double, py::array::c_style | py::array::forcecast>::ensure(given);
      if (!a || a.ndim() != 2 || a.shape(0) != n || a.shape(1) != 2)
        throw loca::Error(who + ": the actions must have shape (" + std::to_string(n) + ", 2), got shape " +
                          shape_text(given));
      for (py::ssize_t i = 0; i < n; ++i) {
        if (!std::isfinite(a.at(i, 0)) || !std::isfinite(a.at(i, 1)))
          throw loca::Error(who + ": actions[" + std::to_string(i) + "] must be finite");
        out[static_cast<std::size_t>(i)] = Eigen::Vector2d(a.at(i, 0), a.at(i, 1));
      }
    }
    return out;
  }

  K kind_;
  std::vector<Env> envs_;
  std::vector<loca::Rng> rngs_;
  std::vector<char> ended_;  // 1: reset at the next step
  loca::Start start_ = loca::Start::phase1;
  bool started_ = false;
  bool busy_ = false;  // set and cleared with the GIL held
};

}  // namespace loca_python
