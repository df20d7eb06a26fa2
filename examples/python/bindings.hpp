// The Python module's shared parts: names of the protocol's enumerations, the generator as Python
// sees it, and the conversions between observations or actions and Python objects.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "loca.hpp"

namespace loca_python {
namespace py = pybind11;

// -- environments -------------------------------------------------------------------------------

struct PixelConfig : loca::ReacherDefaults {
  static constexpr auto observation = loca::ReacherObservation::pixels;
};
using Grid = loca::GridWorldLoCA;
using Car = loca::MountainCarLoCA;
using Reacher = loca::ReacherLoCA<>;
using PixelReacher = loca::ReacherLoCA<PixelConfig>;
using Renderer = PixelReacher::Renderer;
constexpr int image_size = PixelConfig::image_size;

// -- names --------------------------------------------------------------------------------------

/// The start distributions under the names Python uses (the header names Task, not Start).
inline constexpr std::pair<loca::Start, const char*> start_names[] = {{loca::Start::phase1, "phase1"},
                                                                     {loca::Start::phase2, "phase2"},
                                                                     {loca::Start::phase3, "phase3"},
                                                                     {loca::Start::evaluation, "evaluation"},
                                                                     {loca::Start::top_terminal, "top_terminal"}};
inline const char* start_name(loca::Start s) {
  for (const auto& [value, name] : start_names)
    if (value == s) return name;
  return "?";
}
inline loca::Start parse_start(std::string_view text) {
  std::string all;
  for (const auto& [value, name] : start_names) {
    if (text == name) return value;
    if (!all.empty()) all += '|';
    all += name;
  }
  throw loca::Error("start must be one of " + all + ", got '" + std::string(text) + "'");
}
inline loca::Task parse_task(std::string_view text) { return loca::parse_name<loca::Task>(text, "task"); }

// -- the generator ------------------------------------------------------------------------------

/// loca.Rng: a generator of its own, or one lent by an experiment (the stream the protocol hands
/// an agent), which draws from the experiment's own generator as long as the experiment lives.
class PyRng {
 public:
  explicit PyRng(loca::Rng rng = loca::Rng(0)) : own_(rng) {}
  PyRng(loca::Rng* lent, std::weak_ptr<const void> owner) : lent_(lent), owner_(std::move(owner)) {}

  loca::Rng& get() {
    if (lent_ == nullptr) return own_;
    if (owner_.expired())
      throw loca::Error("loca.Rng: this generator was lent by an experiment that no longer exists");
    return *lent_;
  }
  const loca::Rng& get() const { return const_cast<PyRng*>(this)->get(); }
  bool lent() const { return lent_ != nullptr; }

 private:
  loca::Rng own_;
  loca::Rng* lent_ = nullptr;
  std::weak_ptr<const void> owner_;
};

/// The Python objects of the generators an experiment lends, made once per generator.
class LentRngs {
 public:
  explicit LentRngs(std::weak_ptr<const void> owner) : owner_(std::move(owner)) {}
  /// Hands `rng` to Python as `obj` (a generator the caller passed in).
  void add(loca::Rng* rng, py::object obj) { lent_.emplace_back(rng, std::move(obj)); }
  py::object get(loca::Rng& rng) {
    for (const auto& [ptr, obj] : lent_)
      if (ptr == &rng) return obj;
    lent_.emplace_back(&rng, py::cast(PyRng(&rng, owner_)));
    return lent_.back().second;
  }

 private:
  std::weak_ptr<const void> owner_;
  std::vector<std::pair<const loca::Rng*, py::object>> lent_;
};

// -- observations and actions -------------------------------------------------------------------

/// A fresh, uninitialised NumPy array of `shape`.
template <class T>
py::array_t<T> empty_array(std::vector<py::ssize_t> shape) {
  return py::array_t<T>(std::move(shape));
}

inline py::object to_python(int state) { return py::int_(state); }
inline py::object to_python(const loca::CarState& s) {
  auto a = empty_array<double>({2});
  a.mutable_at(0) = s.x;
  a.mutable_at(1) = s.v;
  return a;
}
inline py::object to_python(const Reacher::StateVector& s) {
  auto a = empty_array<double>({8});
  std::copy(s.data(), s.data() + 8, a.mutable_data());
  return a;
}
inline py::object to_python(const PixelReacher::Frame& f) {
  auto a = empty_array<std::uint8_t>({image_size, image_size, 3});
  std::copy(f.begin(), f.end(), a.mutable_data());
  return a;
}
inline py::object action_to_python(int a) { return py::int_(a); }
inline py::object action_to_python(const Eigen::Vector2d& u) {
  auto a = empty_array<double>({2});
  a.mutable_at(0) = u(0);
  a.mutable_at(1) = u(1);
  return a;
}

/// str(shape) of an array as NumPy prints it: (2,), (3, 4), ().
inline std::string shape_text(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) {
    if (i > 0) s += ", ";
    s += std::to_string(a.shape(i));
  }
  return s + (a.ndim() == 1 ? ",)" : ")");
}
inline std::string repr_of(py::handle h) { return py::repr(h).cast<std::string>(); }

/// A Python int as an unsigned 64-bit number, with a clear error outside [0, 2**64).
inline std::uint64_t to_u64(py::handle x, const std::string& what) {
  const py::object index =
      py::reinterpret_steal<py::object>(PyIndex_Check(x.ptr()) ? PyNumber_Index(x.ptr()) : nullptr);
  if (!index) {
    PyErr_Clear();
    throw loca::Error(what + " must be an integer, got " + repr_of(x));
  }
  const unsigned long long v = PyLong_AsUnsignedLongLong(index.ptr());
  if (PyErr_Occurred()) {
    PyErr_Clear();
    throw loca::Error(what + " must lie in [0, 2**64), got " + repr_of(x));
  }
  return v;
}
/// None, or a seed as to_u64 reads it.
inline std::optional<std::uint64_t> optional_seed(py::handle x, const std::string& what) {
  if (x.is_none()) return std::nullopt;
  return to_u64(x, what);
}

/// A discrete action from Python: an int, a NumPy integer or a 0-d integer array. Values outside
/// the int range become -1, which the environment refuses with its own message.
inline int discrete_action(py::handle a, const char* who) {
  const py::object index =
      py::reinterpret_steal<py::object>(PyIndex_Check(a.ptr()) ? PyNumber_Index(a.ptr()) : nullptr);
  if (!index) {  // not an integer, or an array of more than one
    PyErr_Clear();
    throw loca::Error(std::string(who) + ": the action must be an integer, got " + repr_of(a));
  }
  int overflow = 0;
  const long long v = PyLong_AsLongLongAndOverflow(index.ptr(), &overflow);
  return overflow != 0 || v < std::numeric_limits<int>::min() || v > std::numeric_limits<int>::max()
             ? -1
             : static_cast<int>(v);
}

/// The reacher's action from Python: anything NumPy turns into two float64 numbers of shape (2,).
/// Finiteness is the environment's check.
inline Eigen::Vector2d reacher_action(py::handle a, const char* who) {
  const auto arr = py::array_t<double, py::array::c_style | py::array::forcecast>::ensure(a);
  if (!arr) throw loca::Error(std::string(who) + ": the action must be an array of 2 numbers, got " + repr_of(a));
  if (arr.ndim() != 1 || arr.shape(0) != 2)
    throw loca::Error(std::string(who) + ": the action must have shape (2,), got shape " + shape_text(arr));
  return {arr.at(0), arr.at(1)};
}

template <class Env>
typename Env::Action action_from_python(py::handle a, const char* who) {
  if constexpr (std::is_same_v<typename Env::Action, int>) {
    return discrete_action(a, who);
  } else {
    return reacher_action(a, who);
  }
}

// -- parts of the module, defined in their own files -----------------------------------------------
void bind_envs(py::module_& m);
void bind_protocol(py::module_& m);
void bind_testing(py::module_& m);

}  // namespace loca_python
