// loca._loca: the C++ half of the Python package `loca` (examples/python/loca/ is the other).
// This file: the error type, the generator, the PNG writer; envs.cpp, protocol.cpp and
// testing.cpp hold the rest.
#include <fstream>

#include "bindings.hpp"

namespace loca_python {
namespace {

/// The generator's state through its io(): the three fields, by reference.
struct RngState {
  std::array<std::uint64_t, 4>* s = nullptr;
  bool* has_spare = nullptr;
  double* spare = nullptr;
  void operator()(std::array<std::uint64_t, 4>& a, bool& b, double& d) {
    s = &a;
    has_spare = &b;
    spare = &d;
  }
};
RngState state_of(loca::Rng& rng) {
  RngState st;
  rng.io(st);
  return st;
}

/// The shape a `size` argument asks for: an int or a tuple of ints, as NumPy takes it.
std::vector<py::ssize_t> size_shape(py::handle size) {
  std::vector<py::ssize_t> shape;
  if (PyIndex_Check(size.ptr())) {
    shape.push_back(size.cast<py::ssize_t>());
  } else {
    for (const auto d : size.cast<py::sequence>()) shape.push_back(d.cast<py::ssize_t>());
  }
  for (const auto d : shape)
    if (d < 0) throw loca::Error("loca.Rng: size must not be negative, got " + repr_of(size));
  return shape;
}

/// A draw, or an array of `size` draws made in C order.
template <class T, class F>
py::object draws(py::handle size, F&& draw) {
  if (size.is_none()) return py::cast(draw());
  auto a = empty_array<T>(size_shape(size));
  T* p = a.mutable_data();
  for (py::ssize_t i = 0; i < a.size(); ++i) p[i] = draw();
  return a;
}

void bind_rng(py::module_& m) {
  using namespace pybind11::literals;
  py::class_<PyRng>(m, "Rng", R"(The library's generator (xoshiro256** seeded by splitmix64).

Every random draw of the environments and of the protocol comes from one, and an agent should
draw from the one handed to it: then a seed gives the same run in Python and in C++. Rng(seed)
is the generator of loca::Rng(seed); Rng.stream(seed, run, purpose) that of loca::Rng::stream.)")
      .def(py::init([](py::handle seed) { return PyRng(loca::Rng(to_u64(seed, "loca.Rng: seed"))); }), "seed"_a = 0)
      .def_static(
          "stream",
          [](py::handle seed, py::handle run, std::string_view purpose) {
            static constexpr std::pair<loca::Stream, const char*> names[] = {
                {loca::Stream::environment, "environment"},
                {loca::Stream::agent, "agent"},
                {loca::Stream::evaluation, "evaluation"},
                {loca::Stream::initialisation, "initialisation"},
                {loca::Stream::user, "user"}};
            for (const auto& [value, name] : names)
              if (purpose == name)
                return PyRng(loca::Rng::stream(to_u64(seed, "loca.Rng.stream: seed"), to_u64(run, "loca.Rng.stream: run"),
                                               value));
            throw loca::Error("loca.Rng.stream: purpose must be one of environment|agent|evaluation|initialisation|user, "
                              "got '" + std::string(purpose) + "'");
          },
          "seed"_a, "run"_a = 0, "purpose"_a = "environment",
          "The stream `purpose` of run `run` of an experiment seeded with `seed` (loca::Rng::stream).")
      .def("next", [](PyRng& r) { return r.get().next(); }, "The next raw 64-bit output.")
      .def(
          "uniform",
          [](PyRng& r, double lo, double hi, py::handle size) {
            loca::Rng& g = r.get();
            return draws<double>(size, [&] { return g.uniform(lo, hi); });
          },
          "lo"_a = 0.0, "hi"_a = 1.0, "size"_a = py::none(), "A double in [lo, hi) (53 random bits), or an array of them.")
      .def(
          "integer",
          [](PyRng& r, py::handle n, py::handle size) {
            const std::uint64_t k = to_u64(n, "loca.Rng.integer: n");
            if (k == 0) throw loca::Error("loca.Rng.integer: n must be positive, got 0");
            loca::Rng& g = r.get();
            if (k <= static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max()))
              return draws<std::int64_t>(size, [&] { return static_cast<std::int64_t>(g.integer(k)); });
            return draws<std::uint64_t>(size, [&] { return g.integer(k); });
          },
          "n"_a, "size"_a = py::none(), "An integer in [0, n), unbiased, or an array of them.")
      .def(
          "bernoulli", [](PyRng& r, double p) { return r.get().bernoulli(p); }, "p"_a, "uniform() < p.")
      .def(
          "normal",
          [](PyRng& r, double mean, double stddev, py::handle size) {
            loca::Rng& g = r.get();
            return draws<double>(size, [&] { return g.normal(mean, stddev); });
          },
          "mean"_a = 0.0, "stddev"_a = 1.0, "size"_a = py::none(),
          "A normal draw (Marsaglia's polar method), or an array of them.")
      .def(
          "categorical",
          [](PyRng& r, const std::vector<double>& w) {
            double total = 0.0;
            for (const double x : w) {
              if (!(x >= 0.0) || !std::isfinite(x))
                throw loca::Error("loca.Rng.categorical: weights must be finite and non-negative, got " +
                                  loca::detail::shortest(x));
              total += x;
            }
            if (!(total > 0.0)) throw loca::Error("loca.Rng.categorical: weights must have a positive sum");
            return r.get().categorical(w);
          },
          "weights"_a, "An index drawn with probability weights[i] / sum(weights).")
      .def("copy", [](const PyRng& r) { return PyRng(r.get()); }, "An independent generator in the same state.")
      .def("__copy__", [](const PyRng& r) { return PyRng(r.get()); })
      .def("__deepcopy__", [](const PyRng& r, py::handle) { return PyRng(r.get()); })
      .def("__eq__", [](const PyRng& a, const PyRng& b) { return a.get() == b.get(); })
      .def_property_readonly("lent", &PyRng::lent, "True for a generator an experiment lends (its own stream).")
      .def("__repr__", [](const PyRng& r) { return r.lent() ? "loca.Rng(<lent by an experiment>)" : "loca.Rng(<state>)"; })
      .def(py::pickle(
          [](const PyRng& r) {
            loca::Rng g = r.get();
            const RngState st = state_of(g);
            return py::make_tuple((*st.s)[0], (*st.s)[1], (*st.s)[2], (*st.s)[3], *st.has_spare, *st.spare);
          },
          [](const py::tuple& t) {
            if (t.size() != 6) throw loca::Error("loca.Rng: a pickled state has 6 fields");
            loca::Rng g;
            const RngState st = state_of(g);
            for (std::size_t i = 0; i < 4; ++i) (*st.s)[i] = t[i].cast<std::uint64_t>();
            *st.has_spare = t[4].cast<bool>();
            *st.spare = t[5].cast<double>();
            return PyRng(g);
          }));
}

void write_png(const std::string& path, py::handle frame) {
  const py::array given = py::array::ensure(frame);
  if (!given || !given.dtype().is(py::dtype::of<std::uint8_t>()) || given.ndim() != 3 || given.shape(2) != 3 ||
      given.shape(0) < 1 || given.shape(1) < 1)
    throw loca::Error("loca.write_png: the frame must be a uint8 array of shape (height, width, 3), got " +
                      (given ? given.dtype().attr("name").cast<std::string>() + " of shape " + shape_text(given)
                             : repr_of(frame)));
  const auto a = py::array_t<std::uint8_t, py::array::c_style>::ensure(given);  // a copy only if not C-ordered
  std::ofstream f(path, std::ios::binary);
  if (!f) throw loca::Error("loca.write_png: cannot open '" + path + "' for writing");
  loca::image::write_png(f, {a.data(), static_cast<int>(a.shape(1)), static_cast<int>(a.shape(0)), 3 * a.shape(1)});
}

}  // namespace
}  // namespace loca_python

PYBIND11_MODULE(_loca, m) {
  using namespace loca_python;
  m.doc() = "loca.hpp's environments and LoCA protocol for Python (see the package loca).";
  m.attr("__version__") = LOCA_VERSION_STRING;
  // loca::Error, the library's every report of bad input, as loca.Error (a ValueError).
  py::register_exception<loca::Error>(m, "Error", PyExc_ValueError);
  bind_rng(m);
  m.def("write_png", &write_png, py::arg("path"), py::arg("frame"),
        "Writes an RGB uint8 frame of shape (height, width, 3) as an (uncompressed) PNG file.");
  bind_envs(m);
  bind_protocol(m);
  bind_testing(m);
}
