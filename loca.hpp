// loca.hpp 0.1.0 - the LoCA adaptivity benchmark in one header - MIT license - https://github.com/loca-hpp/loca.hpp
//
// loca.hpp measures whether a reinforcement-learning method adapts to a *local change* in its
// environment: the LoCA setup of Wan, Rahimi-Kalahroudi, Rajendran, Momennejad, Chandar and
// van Seijen, "Towards Evaluating Adaptivity of Model-Based Reinforcement Learning Methods"
// (ICML 2022). Environments, agents, the protocol and the plots live in this one file; the only
// dependency is Eigen 3.4 or newer.
//
// ---------------------------------------------------------------------------------------------
// HOW TO USE
// ---------------------------------------------------------------------------------------------
//     #include "loca.hpp"          // after Eigen is on the include path; nothing to define
//
// The library is header-only and has no "implementation" macro: every function is inline or a
// template, so any number of translation units may include it (tests/test_odr_*.cpp check it).
// Compile as C++20 (g++ 12, clang++ 14 or newer) and link with the platform's threads
// library (-pthread). With CMake:  find_package(loca) ... target_link_libraries(app loca::loca)
//
// ---------------------------------------------------------------------------------------------
// CONFIGURATION MACROS
// ---------------------------------------------------------------------------------------------
//   LOCA_ASSERT(cond, msg)  define globally (the same in every translation unit). Checks of
//                           internal invariants. Default: throws loca::Error with file, line and
//                           msg. Errors in user input are always reported by exceptions, whatever
//                           this macro says.
//   LOCA_NO_VERSION_CHECK   define where you include. Silences the warning given when two
//                           different versions of loca.hpp are included in one translation unit.
//
// Everything else is configured in C++: compile-time structure through "defaults" structs that a
// user inherits from and shadows (see GridWorldDefaults), run-time hyperparameters through plain
// parameter structs whose member initialisers are the paper's values.
//
// ---------------------------------------------------------------------------------------------
// TABLE OF CONTENTS            (grep -n '^// == ' loca.hpp prints it with line numbers)
// ---------------------------------------------------------------------------------------------
//   loca: version and configuration      version macros, LOCA_ASSERT, loca::Error
//   loca::Rng                            portable generator, streams, the library's distributions
//   loca::Archive                        versioned binary save/load of whole experiment states
//   loca: core interfaces                Task, Start, Terminal, StepResult, the Environment, Agent
//                                        and Policy concepts
//   loca::GridWorld                      GridWorldLoCA: the 4x25 grid, its exact model
//   loca::value_iteration                optimal values and the optimal evaluation return
//   loca::tabular                        mb-1-r, mb-1-c, mb-2-r (TabularModelBased) and Sarsa(lambda)
//   loca::Experiment                     the LoCA protocol as an object the caller steps
//   loca::stats                          per-phase summaries, the verdict, LoCA regret
//   loca::run_parallel                   R independent runs on T threads, progress line
//   loca::io                             CSV, JSON and SVG output
//   loca::study                          StudyResult: several methods x runs, table, JSON, plot
//   loca::gridworld_study                the Figure-2 reproduction used by `loca gridworld`
//
// ---------------------------------------------------------------------------------------------
// EXAMPLE: one method through the protocol
// ---------------------------------------------------------------------------------------------
//     loca::GridWorldLoCA env;                                  // SPEC defaults, p = 0.25
//     loca::MB1R agent(env.num_states(), env.num_actions(), env.discount());
//     loca::Experiment exp(env, agent, loca::gridworld_schedule(), /*seed*/ 1, /*run*/ 0);
//     while (!exp.done()) exp.step();
//     for (const auto& e : exp.evaluations()) std::printf("%lld %f\n", (long long)e.step, e.mean_return);
//
// Reproducibility: every random draw comes from a loca::Rng passed explicitly; the distributions
// are the library's own, so a seed gives the same numbers with every standard library. Run r of an
// experiment with seed s draws from three independent streams (environment, agent, evaluation)
// derived from (s, r) alone, so results do not depend on the number of threads. Bit-for-bit equality
// is promised for one build; a different compiler or -march may change the last bits of floating
// point results through vectorisation or fused multiply-add.
//
// Choices made where the paper and SPEC are silent are marked "Choice:" in the comments below.

#if defined(LOCA_VERSION_MAJOR) && !defined(LOCA_NO_VERSION_CHECK)
#if LOCA_VERSION_MAJOR != 0 || LOCA_VERSION_MINOR != 1 || LOCA_VERSION_PATCH != 0
#warning "loca.hpp: a different version of loca.hpp was included first; define LOCA_NO_VERSION_CHECK to silence"
#endif
#endif

#ifndef LOCA_HPP
#define LOCA_HPP

// == loca: version and configuration ==========================================================

#define LOCA_VERSION_MAJOR 0
#define LOCA_VERSION_MINOR 1
#define LOCA_VERSION_PATCH 0
#define LOCA_VERSION_ENCODE(major, minor, patch) ((major) * 10000 + (minor) * 100 + (patch))
#define LOCA_VERSION LOCA_VERSION_ENCODE(LOCA_VERSION_MAJOR, LOCA_VERSION_MINOR, LOCA_VERSION_PATCH)
#define LOCA_VERSION_STRING "0.1.0"

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <atomic>
#include <bit>
#include <charconv>
#include <chrono>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <iomanip>
#include <istream>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <numeric>
#include <optional>
#include <ostream>
#include <span>
#include <sstream>
#include <stdexcept>
#include <string>
#include <string_view>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>

#if !EIGEN_VERSION_AT_LEAST(3, 4, 0)
#error "loca.hpp needs Eigen 3.4 or newer (Debian: apt-get install libeigen3-dev)"
#endif

namespace loca {

/// Every error the library reports: bad parameters, bad files, violated invariants.
class Error : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

namespace detail {
[[noreturn]] inline void assertion_failed(const char* file, int line, const char* cond, const char* msg) {
  std::ostringstream os;
  os << "loca.hpp: internal check failed at " << file << ':' << line << ": " << cond << " (" << msg << ')';
  throw Error(os.str());
}

/// Throws loca::Error with a message when `ok` is false. Used for user input (parameters, files).
inline void require(bool ok, const std::string& message) {
  if (!ok) throw Error(message);
}
}  // namespace detail

}  // namespace loca

#ifndef LOCA_ASSERT
#define LOCA_ASSERT(cond, msg) \
  ((cond) ? static_cast<void>(0) : ::loca::detail::assertion_failed(__FILE__, __LINE__, #cond, msg))
#endif

namespace loca {

// == loca::Rng ================================================================================
//
// xoshiro256** (Blackman and Vigna, 2018) seeded through splitmix64. Streams are derived by
// hashing (seed, run, purpose) with splitmix64, so stream k of run r never depends on how many
// draws another stream made. All distributions are implemented here (the standard library's
// distributions differ between vendors):
//   uniform()           double in [0, 1) with 53 random bits
//   uniform(a, b)       double in [a, b)
//   integer(n)          integer in [0, n), unbiased (Lemire's multiply-and-reject)
//   bernoulli(p)        uniform() < p
//   normal()            standard normal, Marsaglia's polar method (the spare value is part of
//                       the state and saved with it)
//   categorical(w)      index i with probability w[i] / sum(w); weights need not be normalised

/// What a stream of a run is used for. Values are part of the seed derivation: never reorder.
enum class Stream : std::uint64_t { environment = 1, agent = 2, evaluation = 3, user = 100 };

class Rng {
 public:
  Rng() : Rng(0) {}
  explicit Rng(std::uint64_t seed) { reseed(seed); }

  /// The stream `purpose` of run `run` of an experiment seeded with `seed`.
  static Rng stream(std::uint64_t seed, std::uint64_t run, Stream purpose) {
    std::uint64_t h = seed;
    h = splitmix(h) ^ (run * 0x9E3779B97F4A7C15ULL + 0x632BE59BD9B4E019ULL);
    h = splitmix(h) ^ (static_cast<std::uint64_t>(purpose) * 0xD1B54A32D192ED03ULL);
    return Rng(splitmix(h));
  }

  void reseed(std::uint64_t seed) {
    std::uint64_t x = seed;
    for (auto& w : s_) {  // the splitmix64 sequence from `seed`
      w = splitmix(x);
      x += 0x9E3779B97F4A7C15ULL;
    }
    has_spare_ = false;
    spare_ = 0.0;
  }

  /// The next raw 64-bit output.
  std::uint64_t next() {
    const std::uint64_t result = std::rotl(s_[1] * 5, 7) * 9;
    const std::uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = std::rotl(s_[3], 45);
    return result;
  }

  double uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }
  double uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }
  bool bernoulli(double p) { return uniform() < p; }

  /// Uniform integer in [0, n); n must be positive.
  std::uint64_t integer(std::uint64_t n) {
    LOCA_ASSERT(n > 0, "Rng::integer needs n > 0");
    // Lemire (2019): the high word of a 64x64-bit product, rejecting the few low words that
    // would bias the result.
    std::uint64_t hi, lo;
    mul128(next(), n, hi, lo);
    if (lo < n) {
      const std::uint64_t threshold = (0 - n) % n;
      while (lo < threshold) mul128(next(), n, hi, lo);
    }
    return hi;
  }
  int integer(int n) {
    LOCA_ASSERT(n > 0, "Rng::integer needs n > 0");
    return static_cast<int>(integer(static_cast<std::uint64_t>(n)));
  }

  double normal() {
    if (has_spare_) {
      has_spare_ = false;
      return spare_;
    }
    double u, v, s;
    do {
      u = 2.0 * uniform() - 1.0;
      v = 2.0 * uniform() - 1.0;
      s = u * u + v * v;
    } while (s >= 1.0 || s == 0.0);
    const double f = std::sqrt(-2.0 * std::log(s) / s);
    spare_ = v * f;
    has_spare_ = true;
    return u * f;
  }
  double normal(double mean, double stddev) { return mean + stddev * normal(); }

  /// Index drawn with probability proportional to weights[i] (non-negative, positive sum).
  template <class Range>
  std::size_t categorical(const Range& weights) {
    double total = 0.0;
    std::size_t n = 0;
    for (double w : weights) {
      LOCA_ASSERT(w >= 0.0, "categorical weights must be non-negative");
      total += w;
      ++n;
    }
    LOCA_ASSERT(n > 0 && total > 0.0, "categorical weights must have a positive sum");
    const double x = uniform() * total;
    double acc = 0.0;
    std::size_t i = 0, last_positive = 0;
    for (double w : weights) {
      if (w > 0.0) last_positive = i;
      acc += w;
      if (x < acc) return i;
      ++i;
    }
    return last_positive;  // only reached through rounding when x is within an ulp of total
  }

  friend bool operator==(const Rng& a, const Rng& b) {
    return a.s_ == b.s_ && a.has_spare_ == b.has_spare_ && (!a.has_spare_ || a.spare_ == b.spare_);
  }

  template <class Ar>
  void io(Ar& ar) {
    ar(s_, has_spare_, spare_);
  }

 private:
  static void mul128(std::uint64_t a, std::uint64_t b, std::uint64_t& hi, std::uint64_t& lo) {
    const std::uint64_t a0 = a & 0xFFFFFFFFULL, a1 = a >> 32, b0 = b & 0xFFFFFFFFULL, b1 = b >> 32;
    const std::uint64_t p00 = a0 * b0, p01 = a0 * b1, p10 = a1 * b0, p11 = a1 * b1;
    const std::uint64_t mid = (p00 >> 32) + (p01 & 0xFFFFFFFFULL) + (p10 & 0xFFFFFFFFULL);
    lo = (mid << 32) | (p00 & 0xFFFFFFFFULL);
    hi = p11 + (p01 >> 32) + (p10 >> 32) + (mid >> 32);
  }
  static std::uint64_t splitmix(std::uint64_t x) {
    x += 0x9E3779B97F4A7C15ULL;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ULL;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBULL;
    return x ^ (x >> 31);
  }

  std::array<std::uint64_t, 4> s_{};
  bool has_spare_ = false;
  double spare_ = 0.0;
};

/// The three independent streams of one run.
struct RunStreams {
  Rng environment, agent, evaluation;
  static RunStreams derive(std::uint64_t seed, std::uint64_t run) {
    return {Rng::stream(seed, run, Stream::environment), Rng::stream(seed, run, Stream::agent),
            Rng::stream(seed, run, Stream::evaluation)};
  }
  template <class Ar>
  void io(Ar& ar) {
    ar(environment, agent, evaluation);
  }
};

// == loca::Archive ============================================================================
//
// Save and resume. A class takes part by a member `template <class Ar> void io(Ar& ar)` that
// lists its state: `ar(a_, b_, c_);`. The same function saves (ArchiveWriter) and loads
// (ArchiveReader). Supported members: arithmetic types, enums, std::string, std::array,
// std::vector, std::optional, std::pair, Eigen matrices and anything with an io member.
//
// File format (version 1): the 8 bytes "LOCASTAT", a little-endian uint32 format version, a
// uint32 LOCA_VERSION, a length-prefixed string naming the saved type (checked on load), then
// the members in io order; integers and doubles little-endian, containers as a uint64 size
// followed by their elements.

inline constexpr std::uint32_t archive_format_version = 1;

class ArchiveWriter {
 public:
  explicit ArchiveWriter(std::ostream& os) : os_(os) {}

  template <class... T>
  void operator()(T&... values) {
    (put(values), ...);
  }

 private:
  template <class T>
  void put(T& v) {
    using U = std::remove_cv_t<T>;
    if constexpr (std::is_same_v<U, bool>) {
      put_raw(static_cast<std::uint8_t>(v ? 1 : 0));
    } else if constexpr (std::is_arithmetic_v<U>) {
      put_raw(v);
    } else if constexpr (std::is_enum_v<U>) {
      put_raw(static_cast<std::underlying_type_t<U>>(v));
    } else if constexpr (std::is_same_v<U, std::string>) {
      put_size(v.size());
      os_.write(v.data(), static_cast<std::streamsize>(v.size()));
    } else if constexpr (requires { v.io(*this); }) {
      v.io(*this);
    } else if constexpr (requires { typename U::Scalar; v.rows(); v.cols(); v.data(); }) {
      std::uint64_t r = static_cast<std::uint64_t>(v.rows()), c = static_cast<std::uint64_t>(v.cols());
      put_raw(r);
      put_raw(c);
      for (Eigen::Index i = 0; i < v.size(); ++i) put(v.data()[i]);
    } else if constexpr (requires { v.first; v.second; }) {
      put(v.first);
      put(v.second);
    } else if constexpr (requires { v.has_value(); *v; }) {
      put_raw(static_cast<std::uint8_t>(v.has_value() ? 1 : 0));
      if (v.has_value()) put(*v);
    } else if constexpr (requires { v.size(); v.begin(); v.end(); }) {
      put_size(v.size());
      for (auto& e : v) put(e);
    } else {
      static_assert(sizeof(T) == 0, "loca::ArchiveWriter: this type has no io() member and is not supported");
    }
  }
  void put_size(std::size_t n) { put_raw(static_cast<std::uint64_t>(n)); }
  template <class T>
  void put_raw(T v) {
    unsigned char bytes[sizeof(T)];
    std::memcpy(bytes, &v, sizeof(T));
    if constexpr (std::endian::native == std::endian::big) std::reverse(bytes, bytes + sizeof(T));
    os_.write(reinterpret_cast<const char*>(bytes), sizeof(T));
  }

  std::ostream& os_;
};

class ArchiveReader {
 public:
  explicit ArchiveReader(std::istream& is) : is_(is) {}

  template <class... T>
  void operator()(T&... values) {
    (get(values), ...);
  }

 private:
  template <class T>
  void get(T& v) {
    using U = std::remove_cv_t<T>;
    if constexpr (std::is_same_v<U, bool>) {
      v = get_raw<std::uint8_t>() != 0;
    } else if constexpr (std::is_arithmetic_v<U>) {
      v = get_raw<U>();
    } else if constexpr (std::is_enum_v<U>) {
      v = static_cast<U>(get_raw<std::underlying_type_t<U>>());
    } else if constexpr (std::is_same_v<U, std::string>) {
      v.resize(get_size());
      is_.read(v.data(), static_cast<std::streamsize>(v.size()));
      check();
    } else if constexpr (requires { v.io(*this); }) {
      v.io(*this);
    } else if constexpr (requires { typename U::Scalar; v.rows(); v.cols(); v.data(); }) {
      const auto r = get_raw<std::uint64_t>(), c = get_raw<std::uint64_t>();
      detail::require(r < (1ULL << 40) && c < (1ULL << 40), "loca::ArchiveReader: corrupt matrix size");
      if constexpr (U::RowsAtCompileTime == Eigen::Dynamic || U::ColsAtCompileTime == Eigen::Dynamic) {
        v.resize(static_cast<Eigen::Index>(r), static_cast<Eigen::Index>(c));
      } else {
        detail::require(static_cast<Eigen::Index>(r) == v.rows() && static_cast<Eigen::Index>(c) == v.cols(),
                        "loca::ArchiveReader: matrix size differs from the saved one");
      }
      for (Eigen::Index i = 0; i < v.size(); ++i) get(v.data()[i]);
    } else if constexpr (requires { v.first; v.second; }) {
      get(v.first);
      get(v.second);
    } else if constexpr (requires { v.has_value(); v.emplace(); }) {
      if (get_raw<std::uint8_t>() != 0) {
        get(v.emplace());
      } else {
        v.reset();
      }
    } else if constexpr (requires { v.resize(std::size_t{}); v.begin(); }) {
      v.resize(get_size());
      for (auto& e : v) get(e);
    } else if constexpr (requires { v.size(); v.begin(); }) {  // std::array
      detail::require(get_size() == v.size(), "loca::ArchiveReader: array size differs from the saved one");
      for (auto& e : v) get(e);
    } else {
      static_assert(sizeof(T) == 0, "loca::ArchiveReader: this type has no io() member and is not supported");
    }
  }
  std::size_t get_size() {
    const auto n = get_raw<std::uint64_t>();
    detail::require(n < (1ULL << 40), "loca::ArchiveReader: corrupt container size");
    return static_cast<std::size_t>(n);
  }
  template <class T>
  T get_raw() {
    unsigned char bytes[sizeof(T)];
    is_.read(reinterpret_cast<char*>(bytes), sizeof(T));
    check();
    if constexpr (std::endian::native == std::endian::big) std::reverse(bytes, bytes + sizeof(T));
    T v;
    std::memcpy(&v, bytes, sizeof(T));
    return v;
  }
  void check() { detail::require(static_cast<bool>(is_), "loca::ArchiveReader: the state file ended early"); }

  std::istream& is_;
};

/// Writes the whole state of `object` (anything with an io member) with a header naming `kind`.
template <class T>
void save_state(std::ostream& os, const T& object, const std::string& kind) {
  os.write("LOCASTAT", 8);
  ArchiveWriter ar(os);
  std::uint32_t format = archive_format_version, version = LOCA_VERSION;
  std::string k = kind;
  ar(format, version, k);
  const_cast<T&>(object).io(ar);  // the writer only reads the members
  detail::require(static_cast<bool>(os), "loca::save_state: writing failed");
}

/// Restores a state written by save_state; throws loca::Error on a foreign, truncated or
/// mismatched file (another kind of object, another format version).
template <class T>
void load_state(std::istream& is, T& object, const std::string& kind) {
  char magic[8] = {};
  is.read(magic, 8);
  detail::require(static_cast<bool>(is) && std::memcmp(magic, "LOCASTAT", 8) == 0,
                  "loca::load_state: not a loca.hpp state file");
  ArchiveReader ar(is);
  std::uint32_t format = 0, version = 0;
  std::string k;
  ar(format, version, k);
  detail::require(format == archive_format_version, "loca::load_state: state file format " + std::to_string(format) +
                                                        " is not the supported format " +
                                                        std::to_string(archive_format_version));
  detail::require(k == kind, "loca::load_state: the file holds a '" + k + "', not a '" + kind + "'");
  object.io(ar);
}

// == loca: core interfaces ====================================================================
//
// An environment holds its current state and the current task. reset(start, rng) draws an
// initial state from one of the LoCA initial-state distributions and starts an episode;
// step(action, rng) advances it. A step reports `terminated` (a terminal T1 or T2 was entered:
// the return ends there) apart from `truncated` (the episode was cut by the step cap: not a
// terminal, and models must not learn that it is).

enum class Task : std::uint8_t { A = 0, B = 1 };

/// The initial-state distributions of the protocol.
enum class Start : std::uint8_t {
  phase1 = 0,        ///< training, phase 1 (whole state space)
  phase2 = 1,        ///< training, phase 2 (inside the T1-zone)
  phase3 = 2,        ///< training, phase 3 (whole state space)
  evaluation = 3,    ///< evaluation of the improved protocol
  top_terminal = 4,  ///< the small region between T1 and T2 of the original LoCA metric
};

enum class Terminal : std::uint8_t { none = 0, T1 = 1, T2 = 2 };

inline const char* to_string(Task t) { return t == Task::A ? "A" : "B"; }
inline const char* to_string(Terminal t) {
  return t == Terminal::T1 ? "T1" : t == Terminal::T2 ? "T2" : "none";
}

/// Rewards of the LoCA tasks (Section 2.1 of the paper): only on entering a terminal.
inline constexpr double terminal_reward(Task task, Terminal terminal) {
  return terminal == Terminal::T1 ? (task == Task::A ? 4.0 : 1.0) : terminal == Terminal::T2 ? 2.0 : 0.0;
}
/// The terminal with the higher reward in `task` (T1 in task A, T2 in task B).
inline constexpr Terminal top_terminal(Task task) { return task == Task::A ? Terminal::T1 : Terminal::T2; }

template <class Observation>
struct StepResult {
  Observation observation;
  double reward = 0.0;
  bool terminated = false;
  bool truncated = false;
  Terminal terminal = Terminal::none;
};

template <class E>
concept Environment = std::copy_constructible<E> && requires(E& env, const E& cenv, Rng& rng,
                                                             const typename E::Action& action,
                                                             const typename E::State& state) {
  typename E::Observation;
  typename E::Action;
  typename E::State;
  { env.reset(Start::phase1, rng) } -> std::same_as<typename E::Observation>;
  { env.step(action, rng) } -> std::same_as<StepResult<typename E::Observation>>;
  { env.set_task(Task::A) };
  { cenv.task() } -> std::same_as<Task>;
  { cenv.discount() } -> std::convertible_to<double>;
  { cenv.state() } -> std::convertible_to<typename E::State>;
  { cenv.in_t1_zone(state) } -> std::same_as<bool>;
};

/// One transition as an agent sees it. `truncated` is set when the episode is cut after this
/// step (by the step cap or by the end of a phase) without reaching a terminal.
template <class Observation, class Action>
struct Transition {
  const Observation& observation;
  Action action;
  double reward;
  const Observation& next_observation;
  bool terminated;
  bool truncated;
};

/// A frozen greedy policy used by evaluation: policy(observation, rng) -> action.
template <class P, class E>
concept Policy = requires(const P& policy, const typename E::Observation& o, Rng& rng) {
  { policy(o, rng) } -> std::same_as<typename E::Action>;
};

/// What the protocol needs of an agent. begin_episode is called at every reset; act before every
/// environment step (planning happens there); observe after it (learning). evaluation_policy()
/// is const: evaluating never changes the agent.
template <class A, class E>
concept Agent = requires(A& agent, const A& cagent, const typename E::Observation& o, Rng& rng,
                         const Transition<typename E::Observation, typename E::Action>& t) {
  { agent.begin_episode(o, rng) };
  { agent.act(o, rng) } -> std::same_as<typename E::Action>;
  { agent.observe(t, rng) };
  { cagent.evaluation_policy() } -> Policy<E>;
};

// == loca::GridWorld ==========================================================================
//
// GridWorldLoCA (Section 3 and Appendix A of the paper; SPEC Section 2). A grid of `rows` x
// `cols` cells, state id = row * cols + col, row 0 at the top. Actions 0 up, 1 right, 2 down,
// 3 left; up and down at an edge stay in place. T2 lies past the left edge (left in column 0),
// T1 past the right edge (right in the last column). The T1-zone is the last column: left there
// leaves the agent where it is. With probability `stochasticity` the chosen action is replaced by
// one drawn uniformly from all four (possibly the same one).
//
// Compile-time structure comes from a defaults struct; override by inheriting:
//     struct Wide : loca::GridWorldDefaults { static constexpr int cols = 31; };
//     loca::GridWorld<Wide> env;
// The stochasticity default may also be overridden at run time (constructor argument).

struct GridWorldDefaults {
  static constexpr int rows = 4;
  static constexpr int cols = 25;
  static constexpr double stochasticity = 0.25;
  static constexpr double discount = 0.97;
  static constexpr int train_step_cap = 100;         ///< training episodes are cut after this many steps
  static constexpr int eval_step_cap = 40;           ///< evaluation episodes are cut after this many steps
  static constexpr int top_terminal_step_cap = 40;   ///< cut-off of the top-terminal fraction
  static constexpr int top_terminal_first_col = 10;  ///< start region of the top-terminal fraction
  static constexpr int top_terminal_last_col = 14;
};

template <class Config = GridWorldDefaults>
class GridWorld {
  static_assert(Config::rows >= 1, "GridWorld: Config::rows must be at least 1");
  static_assert(Config::cols >= 2, "GridWorld: Config::cols must be at least 2 (the T1-zone is the last column)");
  static_assert(Config::stochasticity >= 0.0 && Config::stochasticity <= 1.0,
                "GridWorld: Config::stochasticity must lie in [0, 1]");
  static_assert(Config::discount > 0.0 && Config::discount <= 1.0, "GridWorld: Config::discount must lie in (0, 1]");
  static_assert(Config::train_step_cap > 0 && Config::eval_step_cap > 0 && Config::top_terminal_step_cap > 0,
                "GridWorld: the step caps must be positive");
  static_assert(0 <= Config::top_terminal_first_col && Config::top_terminal_first_col <= Config::top_terminal_last_col &&
                    Config::top_terminal_last_col < Config::cols,
                "GridWorld: the top-terminal start columns must lie inside the grid");

 public:
  using Observation = int;  ///< the state id
  using State = int;
  using Action = int;
  using config = Config;
  static constexpr int rows = Config::rows, cols = Config::cols;
  static constexpr int states = rows * cols, actions = 4;
  enum : int { up = 0, right = 1, down = 2, left = 3 };

  explicit GridWorld(double stochasticity = Config::stochasticity) : stochasticity_(stochasticity) {
    detail::require(stochasticity >= 0.0 && stochasticity <= 1.0,
                    "GridWorld: stochasticity must lie in [0, 1], got " + std::to_string(stochasticity));
  }

  static constexpr int num_states() { return states; }
  static constexpr int num_actions() { return actions; }
  static constexpr double discount() { return Config::discount; }
  double stochasticity() const { return stochasticity_; }
  Task task() const { return task_; }
  void set_task(Task t) { task_ = t; }
  State state() const { return state_; }
  int steps_in_episode() const { return steps_; }
  static constexpr int row_of(State s) { return s / cols; }
  static constexpr int col_of(State s) { return s % cols; }
  static constexpr bool in_t1_zone(State s) { return col_of(s) == cols - 1; }

  /// The step cap of episodes that start from `start`.
  static constexpr int step_cap(Start start) {
    return start == Start::evaluation ? Config::eval_step_cap
           : start == Start::top_terminal ? Config::top_terminal_step_cap
                                          : Config::train_step_cap;
  }

  /// Whether `s` has positive probability under the initial-state distribution `start`.
  static constexpr bool in_start_region(Start start, State s) {
    switch (start) {
      case Start::phase2: return in_t1_zone(s);
      case Start::top_terminal:
        return Config::top_terminal_first_col <= col_of(s) && col_of(s) <= Config::top_terminal_last_col;
      default: return 0 <= s && s < states;
    }
  }

  Observation reset(Start start, Rng& rng) {
    switch (start) {
      case Start::phase2: state_ = rng.integer(rows) * cols + (cols - 1); break;
      case Start::top_terminal: {
        const int width = Config::top_terminal_last_col - Config::top_terminal_first_col + 1;
        const int k = rng.integer(rows * width);
        state_ = (k / width) * cols + Config::top_terminal_first_col + k % width;
        break;
      }
      default: state_ = rng.integer(states); break;
    }
    cap_ = step_cap(start);
    steps_ = 0;
    return state_;
  }

  /// Puts the environment in state `s` with a fresh step count (tests, exact evaluation).
  void reset_to(State s, Start start = Start::phase1) {
    detail::require(0 <= s && s < states, "GridWorld::reset_to: state out of range");
    state_ = s;
    cap_ = step_cap(start);
    steps_ = 0;
  }

  StepResult<Observation> step(Action action, Rng& rng) {
    detail::require(0 <= action && action < actions, "GridWorld::step: action must be 0, 1, 2 or 3");
    LOCA_ASSERT(steps_ < cap_, "GridWorld::step called after the episode ended; call reset");
    if (stochasticity_ > 0.0 && rng.uniform() < stochasticity_) action = rng.integer(actions);
    const auto [next, terminal] = move(state_, action);
    StepResult<Observation> r;
    ++steps_;
    r.terminal = terminal;
    r.terminated = terminal != Terminal::none;
    r.reward = terminal_reward(task_, terminal);
    if (!r.terminated) state_ = next;
    r.observation = state_;
    r.truncated = !r.terminated && steps_ >= cap_;
    if (r.terminated || r.truncated) cap_ = steps_;  // a further step without reset is an error
    return r;
  }

  /// The deterministic effect of executing `action` in `s`: next state (or -1) and terminal.
  static constexpr std::pair<State, Terminal> move(State s, Action action) {
    const int r = row_of(s), c = col_of(s);
    switch (action) {
      case up: return {r > 0 ? s - cols : s, Terminal::none};
      case down: return {r < rows - 1 ? s + cols : s, Terminal::none};
      case right: return c == cols - 1 ? std::pair{-1, Terminal::T1} : std::pair{s + 1, Terminal::none};
      default:
        if (c == 0) return {-1, Terminal::T2};
        if (c == cols - 1) return {s, Terminal::none};  // the one-way T1-zone
        return {s - 1, Terminal::none};
    }
  }

  // -- the exact model ------------------------------------------------------------------------

  /// Calls f(probability, next_state_or_minus_1, terminal) for every outcome of (s, a); outcomes
  /// that coincide are reported separately (their probabilities add up).
  template <class F>
  void for_each_outcome(State s, Action a, F&& f) const {
    for (int b = 0; b < actions; ++b) {
      const double p = (b == a ? 1.0 - stochasticity_ : 0.0) + stochasticity_ / actions;
      if (p == 0.0) continue;
      const auto [next, terminal] = move(s, b);
      f(p, next, terminal);
    }
  }

  /// P(s'|s, a) as a dense states x states matrix (rows sum to 1 minus the terminal probability).
  Eigen::MatrixXd transition_matrix(Action a) const {
    Eigen::MatrixXd P = Eigen::MatrixXd::Zero(states, states);
    for (int s = 0; s < states; ++s)
      for_each_outcome(s, a, [&](double p, int next, Terminal) {
        if (next >= 0) P(s, next) += p;
      });
    return P;
  }

  /// R(s, a): the expected reward of (s, a) in `task`.
  Eigen::VectorXd expected_reward(Action a, Task task) const {
    Eigen::VectorXd R = Eigen::VectorXd::Zero(states);
    for (int s = 0; s < states; ++s)
      for_each_outcome(s, a, [&](double p, int, Terminal t) { R(s) += p * terminal_reward(task, t); });
    return R;
  }

  /// Probability of the initial state `s` under `start`.
  static double start_probability(Start start, State s) {
    int n = 0;
    for (int k = 0; k < states; ++k) n += in_start_region(start, k) ? 1 : 0;
    return in_start_region(start, s) ? 1.0 / n : 0.0;
  }

  template <class Ar>
  void io(Ar& ar) {
    ar(stochasticity_, task_, state_, steps_, cap_);
  }

 private:
  double stochasticity_;
  Task task_ = Task::A;
  State state_ = 0;
  int steps_ = 0;
  int cap_ = 0;  // no episode until reset
};

using GridWorldLoCA = GridWorld<>;

// == loca::value_iteration ====================================================================
//
// For environments with an exact finite model (GridWorld's transition_matrix and
// expected_reward). The optimal evaluation return of the protocol is computed in three steps:
// value iteration to V* (sup-norm change below 1e-13), the greedy policy of V* (ties, within
// 1e-12, split uniformly as the evaluation's random tie-breaking does), and the expected
// discounted return of that policy over `eval_step_cap` steps (episodes not terminated by the cut
// contribute what they have collected, which is 0 here), averaged over the evaluation
// initial-state distribution. SPEC Section 2 gives the values this reproduces.

template <class E>
concept TabularModel = requires(const E& env, int a, Task t) {
  { env.num_states() } -> std::convertible_to<int>;
  { env.num_actions() } -> std::convertible_to<int>;
  { env.transition_matrix(a) } -> std::convertible_to<Eigen::MatrixXd>;
  { env.expected_reward(a, t) } -> std::convertible_to<Eigen::VectorXd>;
};

struct OptimalSolution {
  Eigen::VectorXd value;            ///< V*(s)
  Eigen::MatrixXd q;                ///< Q*(s, a), states x actions
  Eigen::MatrixXd policy;           ///< greedy policy of V*, states x actions, rows sum to 1
  Eigen::VectorXd capped_return;    ///< expected return of `policy` from s within the step cap
  double evaluation_return = 0.0;   ///< mean of capped_return over the evaluation start states
  int iterations = 0;
};

template <TabularModel E>
OptimalSolution solve_optimal(const E& env, Task task, int step_cap, Start start = Start::evaluation) {
  const int n = env.num_states(), m = env.num_actions();
  const double gamma = env.discount();
  std::vector<Eigen::MatrixXd> P(m);
  std::vector<Eigen::VectorXd> R(m);
  for (int a = 0; a < m; ++a) {
    P[a] = env.transition_matrix(a);
    R[a] = env.expected_reward(a, task);
  }
  OptimalSolution sol;
  sol.value = Eigen::VectorXd::Zero(n);
  sol.q.resize(n, m);
  for (int it = 1; it <= 100000; ++it) {
    for (int a = 0; a < m; ++a) sol.q.col(a).noalias() = R[a] + gamma * P[a] * sol.value;
    double change = 0.0;
    for (int s = 0; s < n; ++s) {
      double best = sol.q(s, 0);
      for (int a = 1; a < m; ++a) best = std::max(best, sol.q(s, a));
      change = std::max(change, std::abs(best - sol.value(s)));
      sol.value(s) = best;
    }
    sol.iterations = it;
    if (change < 1e-13) break;
  }
  for (int a = 0; a < m; ++a) sol.q.col(a).noalias() = R[a] + gamma * P[a] * sol.value;
  sol.policy = Eigen::MatrixXd::Zero(n, m);
  for (int s = 0; s < n; ++s) {
    double best = sol.q(s, 0);
    for (int a = 1; a < m; ++a) best = std::max(best, sol.q(s, a));
    for (int a = 0; a < m; ++a) sol.policy(s, a) = sol.q(s, a) >= best - 1e-12 ? 1.0 : 0.0;
    sol.policy.row(s) /= sol.policy.row(s).sum();
  }
  Eigen::MatrixXd Ppi = Eigen::MatrixXd::Zero(n, n);
  Eigen::VectorXd Rpi = Eigen::VectorXd::Zero(n);
  for (int a = 0; a < m; ++a) {
    Ppi += sol.policy.col(a).asDiagonal() * P[a];
    Rpi += sol.policy.col(a).cwiseProduct(R[a]);
  }
  sol.capped_return = Eigen::VectorXd::Zero(n);
  for (int k = 0; k < step_cap; ++k) sol.capped_return = Rpi + gamma * Ppi * sol.capped_return;
  double total = 0.0;
  for (int s = 0; s < n; ++s) total += env.start_probability(start, s) * sol.capped_return(s);
  sol.evaluation_return = total;
  return sol;
}

/// The optimal return of `task` under the evaluation protocol of GridWorld.
template <class Config>
double optimal_return(const GridWorld<Config>& env, Task task) {
  return solve_optimal(env, task, Config::eval_step_cap, Start::evaluation).evaluation_return;
}

// == loca::MountainCar ========================================================================
//
// MountainCarLoCA (Section 6 and Appendix C of the paper; SPEC Section 3). State (x, v) in
// [-1.2, 0.5] x [-0.07, 0.07]; actions 0 push left, 1 no push, 2 push right. A step: with
// probability p the action is replaced by a uniformly drawn one; then, inside the T1-zone
// (x >= 0.4 and v >= 0), the action is forced to 2 (so the zone is one-way: the car can only
// leave it through T1);
//     v' = clip(v + 0.001 (a − 1) − 0.0025 cos(3x), −0.07, 0.07),  x' = clip(x + v', −1.2, 0.5),
//     v' = 0 when x' = −1.2 and v' < 0.
// T1: x' >= 0.5 and v' >= 0. T2: (x' + 0.52)² + 100 v'² <= 0.07². Episodes are cut after 500
// steps (training and evaluation), top-terminal episodes after 400. Initial states: phases 1
// and 3 uniform over the whole box, phase 2 uniform over [0.4, 0.5] x [0, 0.07], evaluation
// uniform over the paper's region [−0.2, −0.1] x [−0.01, 0.01] (EvalRegion::paper, default) or the
// whole box (EvalRegion::full); the top-terminal region is the paper's region. Every initial state
// inside the disc (x + 0.5234)² + 100 v² < 0.07² is rejected and redrawn.

struct MountainCarDefaults {
  static constexpr double stochasticity = 0.0;
  static constexpr double discount = 0.99;
  static constexpr int step_cap = 500;               ///< training and evaluation episodes
  static constexpr int top_terminal_step_cap = 400;  ///< the original LoCA metric's cut-off
};

/// Where evaluation episodes start in MountainCarLoCA.
enum class EvalRegion : std::uint8_t { paper, full };
inline const char* to_string(EvalRegion r) { return r == EvalRegion::paper ? "paper" : "full"; }

struct CarState {
  double x = 0.0, v = 0.0;
  friend bool operator==(const CarState&, const CarState&) = default;
  template <class Ar>
  void io(Ar& ar) {
    ar(x, v);
  }
};

/// An axis-aligned box of (x, v) states.
struct CarBox {
  double x0, x1, v0, v1;
};

template <class Config = MountainCarDefaults>
class MountainCar {
  static_assert(Config::discount > 0.0 && Config::discount <= 1.0, "MountainCar: Config::discount must lie in (0, 1]");
  static_assert(Config::stochasticity >= 0.0 && Config::stochasticity <= 1.0,
                "MountainCar: Config::stochasticity must lie in [0, 1]");
  static_assert(Config::step_cap > 0 && Config::top_terminal_step_cap > 0, "MountainCar: the step caps must be positive");

 public:
  using Observation = CarState;
  using State = CarState;
  using Action = int;
  using config = Config;
  static constexpr int actions = 3;
  static constexpr double x_min = -1.2, x_max = 0.5, v_min = -0.07, v_max = 0.07;
  static constexpr double force = 0.001, gravity = 0.0025;
  static constexpr CarBox full_box{x_min, x_max, v_min, v_max};
  static constexpr CarBox zone_box{0.4, 0.5, 0.0, 0.07};
  static constexpr CarBox paper_eval_box{-0.2, -0.1, -0.01, 0.01};

  explicit MountainCar(double stochasticity = Config::stochasticity, EvalRegion eval_region = EvalRegion::paper)
      : stochasticity_(stochasticity), eval_region_(eval_region) {
    detail::require(stochasticity >= 0.0 && stochasticity <= 1.0,
                    "MountainCar: stochasticity must lie in [0, 1], got " + std::to_string(stochasticity));
  }

  static constexpr int num_actions() { return actions; }
  static constexpr double discount() { return Config::discount; }
  double stochasticity() const { return stochasticity_; }
  EvalRegion eval_region() const { return eval_region_; }
  Task task() const { return task_; }
  void set_task(Task t) { task_ = t; }
  State state() const { return state_; }
  int steps_in_episode() const { return steps_; }

  static constexpr bool in_t1_zone(const State& s) { return s.x >= 0.4 && s.v >= 0.0; }
  static constexpr bool in_t1(const State& s) { return s.x >= 0.5 && s.v >= 0.0; }
  static constexpr bool in_t2(const State& s) {
    return (s.x + 0.52) * (s.x + 0.52) + 100.0 * s.v * s.v <= 0.07 * 0.07;
  }
  /// The rejection rule of the initial-state distributions (a slightly shifted T2 disc).
  static constexpr bool rejected_start(const State& s) {
    return (s.x + 0.5234) * (s.x + 0.5234) + 100.0 * s.v * s.v < 0.07 * 0.07;
  }
  static constexpr int step_cap(Start start) {
    return start == Start::top_terminal ? Config::top_terminal_step_cap : Config::step_cap;
  }
  /// The box an initial-state distribution draws from (before rejection).
  CarBox start_box(Start start) const {
    switch (start) {
      case Start::phase2: return zone_box;
      case Start::evaluation: return eval_region_ == EvalRegion::paper ? paper_eval_box : full_box;
      case Start::top_terminal: return paper_eval_box;
      default: return full_box;
    }
  }

  /// The deterministic step from s with the executed action (after any random replacement);
  /// applies the T1-zone forcing. Returns the next state and the terminal entered.
  static std::pair<State, Terminal> dynamics(const State& s, Action executed) {
    if (in_t1_zone(s)) executed = 2;
    State n;
    n.v = std::clamp(s.v + force * (executed - 1) - gravity * std::cos(3.0 * s.x), v_min, v_max);
    n.x = std::clamp(s.x + n.v, x_min, x_max);
    if (n.x == x_min && n.v < 0.0) n.v = 0.0;
    return {n, in_t1(n) ? Terminal::T1 : in_t2(n) ? Terminal::T2 : Terminal::none};
  }

  Observation reset(Start start, Rng& rng) {
    const CarBox b = start_box(start);
    do {
      state_.x = rng.uniform(b.x0, b.x1);
      state_.v = rng.uniform(b.v0, b.v1);
    } while (rejected_start(state_));
    cap_ = step_cap(start);
    steps_ = 0;
    return state_;
  }

  /// Puts the car in state s with a fresh step count (tests, heatmaps).
  void reset_to(const State& s, Start start = Start::phase1) {
    detail::require(s.x >= x_min && s.x <= x_max && s.v >= v_min && s.v <= v_max,
                    "MountainCar::reset_to: state outside [-1.2, 0.5] x [-0.07, 0.07]");
    state_ = s;
    cap_ = step_cap(start);
    steps_ = 0;
  }

  StepResult<Observation> step(Action action, Rng& rng) {
    detail::require(0 <= action && action < actions, "MountainCar::step: action must be 0, 1 or 2");
    LOCA_ASSERT(steps_ < cap_, "MountainCar::step called after the episode ended; call reset");
    if (stochasticity_ > 0.0 && rng.uniform() < stochasticity_) action = rng.integer(actions);
    const auto [next, terminal] = dynamics(state_, action);
    StepResult<Observation> r;
    ++steps_;
    state_ = next;
    r.observation = next;
    r.terminal = terminal;
    r.terminated = terminal != Terminal::none;
    r.reward = terminal_reward(task_, terminal);
    r.truncated = !r.terminated && steps_ >= cap_;
    if (r.terminated || r.truncated) cap_ = steps_;
    return r;
  }

  template <class Ar>
  void io(Ar& ar) {
    ar(stochasticity_, eval_region_, task_, state_, steps_, cap_);
  }

 private:
  double stochasticity_;
  EvalRegion eval_region_;
  Task task_ = Task::A;
  State state_{};
  int steps_ = 0, cap_ = 0;
};

using MountainCarLoCA = MountainCar<>;

// -- the optimal baseline ---------------------------------------------------------------------
//
// The optimal discounted return of a task under the evaluation protocol, from the true dynamics
// (the paper instead plots a long-trained Sarsa(λ)). Dynamic programming on an nx x nv grid of
// nodes spanning the box: `horizon` (= the 500-step cut) backups from V = 0,
//     V_k(s) = max_a Σ_b P(b | a) [ r(s, b) + γ (1 − z(s, b)) V_{k−1}(s'(s, b)) ],
// with V_{k−1} read at s' by bilinear interpolation; P(b | a) = (1 − p) [b = a] + p / 3. V_500 is
// the optimal value of an episode with 500 steps left, so episodes that would need longer count
// as 0, as in evaluation. The optimal evaluation return is the mean of V_500 over the evaluation
// region (midpoint quadrature on a 64 x 64 grid, rejected starts excluded).
// Accuracy: the interpolation error, measured by comparing grids of 401, 801 and 1601 nodes per
// side and against exhaustive search over action sequences (tests/test_mountaincar.cpp), is below
// 0.3 % of the value at the default 1201 x 1201 grid; `greedy_return` gives a lower bound by
// running the DP-greedy policy on the true dynamics.

class MountainCarValueGrid {
 public:
  MountainCarValueGrid(double stochasticity, Task task, int nx = 1201, int nv = 1201, int horizon = 500,
                       double discount = MountainCarDefaults::discount)
      : p_(stochasticity), task_(task), nx_(nx), nv_(nv), gamma_(discount) {
    detail::require(nx >= 3 && nv >= 3, "MountainCarValueGrid: the grid needs at least 3 nodes per side");
    detail::require(horizon >= 1, "MountainCarValueGrid: horizon must be positive");
    detail::require(stochasticity >= 0.0 && stochasticity <= 1.0, "MountainCarValueGrid: stochasticity must lie in [0, 1]");
    dx_ = (MountainCarLoCA::x_max - MountainCarLoCA::x_min) / (nx_ - 1);
    dv_ = (MountainCarLoCA::v_max - MountainCarLoCA::v_min) / (nv_ - 1);
    // Precompute each node's three successors (one per executed action).
    const std::size_t n = static_cast<std::size_t>(nx_) * static_cast<std::size_t>(nv_);
    succ_.resize(n * 3);
    for (int i = 0; i < nx_; ++i)
      for (int j = 0; j < nv_; ++j)
        for (int b = 0; b < 3; ++b) {
          const auto [next, terminal] = MountainCarLoCA::dynamics(node(i, j), b);
          Successor& s = succ_[(index(i, j)) * 3 + static_cast<std::size_t>(b)];
          s.reward = static_cast<float>(terminal_reward(task_, terminal));
          s.terminal = terminal != Terminal::none;
          locate(next, s.cell, s.w);
        }
    std::vector<float> prev(n, 0.0f);
    value_.assign(n, 0.0f);
    for (int k = 0; k < horizon; ++k) {
      for (std::size_t c = 0; c < n; ++c) value_[c] = backup(prev, c);
      value_.swap(prev);
    }
    value_.swap(prev);
  }

  /// V_horizon at s (bilinear interpolation between nodes).
  double value(const CarState& s) const { return interpolate(value_, s); }

  /// Q(s, a) of one more step with the true dynamics followed by the interpolated value.
  double action_value(const CarState& s, int a) const {
    double q = 0.0;
    for (int b = 0; b < 3; ++b) {
      const double pb = (b == a ? 1.0 - p_ : 0.0) + p_ / 3.0;
      if (pb == 0.0) continue;
      const auto [next, terminal] = MountainCarLoCA::dynamics(s, b);
      q += pb * (terminal_reward(task_, terminal) + (terminal != Terminal::none ? 0.0 : gamma_ * value(next)));
    }
    return q;
  }
  int greedy_action(const CarState& s) const {
    int best = 0;
    double bq = action_value(s, 0);
    for (int a = 1; a < 3; ++a) {
      const double q = action_value(s, a);
      if (q > bq) bq = q, best = a;
    }
    return best;
  }

  /// Mean of V over the uniform distribution on `box` without the rejected starts (midpoint
  /// quadrature with q x q points).
  double mean_value(const CarBox& box, int q = 64) const {
    double total = 0.0;
    int count = 0;
    for (int i = 0; i < q; ++i)
      for (int j = 0; j < q; ++j) {
        const CarState s{box.x0 + (i + 0.5) * (box.x1 - box.x0) / q, box.v0 + (j + 0.5) * (box.v1 - box.v0) / q};
        if (MountainCarLoCA::rejected_start(s)) continue;
        total += value(s);
        ++count;
      }
    return total / count;
  }

  int nx() const { return nx_; }
  int nv() const { return nv_; }

 private:
  struct Successor {
    std::uint32_t cell;  // node index of the lower-left corner
    float w[4];          // bilinear weights of (i,j), (i+1,j), (i,j+1), (i+1,j+1)
    float reward;
    bool terminal;
  };
  std::size_t index(int i, int j) const { return static_cast<std::size_t>(i) * static_cast<std::size_t>(nv_) + static_cast<std::size_t>(j); }
  CarState node(int i, int j) const {
    return {i == nx_ - 1 ? MountainCarLoCA::x_max : MountainCarLoCA::x_min + i * dx_,
            j == nv_ - 1 ? MountainCarLoCA::v_max : MountainCarLoCA::v_min + j * dv_};
  }
  void locate(const CarState& s, std::uint32_t& cell, float* w) const {
    const double fx = std::clamp((s.x - MountainCarLoCA::x_min) / dx_, 0.0, nx_ - 1.0);
    const double fv = std::clamp((s.v - MountainCarLoCA::v_min) / dv_, 0.0, nv_ - 1.0);
    const int i = std::min(static_cast<int>(fx), nx_ - 2), j = std::min(static_cast<int>(fv), nv_ - 2);
    const double tx = fx - i, tv = fv - j;
    cell = static_cast<std::uint32_t>(index(i, j));
    w[0] = static_cast<float>((1 - tx) * (1 - tv));
    w[1] = static_cast<float>(tx * (1 - tv));
    w[2] = static_cast<float>((1 - tx) * tv);
    w[3] = static_cast<float>(tx * tv);
  }
  double interpolate(const std::vector<float>& V, const CarState& s) const {
    std::uint32_t c;
    float w[4];
    locate(s, c, w);
    const std::size_t nv = static_cast<std::size_t>(nv_);
    return w[0] * V[c] + w[1] * V[c + nv] + w[2] * V[c + 1] + w[3] * V[c + nv + 1];
  }
  float backup(const std::vector<float>& V, std::size_t c) const {
    const std::size_t nv = static_cast<std::size_t>(nv_);
    float q[3];
    for (int b = 0; b < 3; ++b) {
      const Successor& s = succ_[c * 3 + static_cast<std::size_t>(b)];
      q[b] = s.reward;
      if (!s.terminal)
        q[b] += static_cast<float>(gamma_) *
                (s.w[0] * V[s.cell] + s.w[1] * V[s.cell + nv] + s.w[2] * V[s.cell + 1] + s.w[3] * V[s.cell + nv + 1]);
    }
    const float mix = static_cast<float>(p_ / 3.0) * (q[0] + q[1] + q[2]), keep = static_cast<float>(1.0 - p_);
    return std::max({keep * q[0] + mix, keep * q[1] + mix, keep * q[2] + mix});
  }

  double p_;
  Task task_;
  int nx_, nv_;
  double gamma_, dx_ = 0, dv_ = 0;
  std::vector<Successor> succ_;
  std::vector<float> value_;
};

/// The optimal evaluation return of `task` in MountainCarLoCA with stochasticity p.
inline double mountaincar_optimal_return(double stochasticity, Task task, EvalRegion region = EvalRegion::paper,
                                         int grid = 1201) {
  const MountainCarValueGrid g(stochasticity, task, grid, grid);
  return g.mean_value(region == EvalRegion::paper ? MountainCarLoCA::paper_eval_box : MountainCarLoCA::full_box);
}

/// The return of the DP-greedy policy on the true dynamics: mean and standard error over
/// `episodes` evaluation episodes (a lower bound on the optimum, up to sampling error).
inline std::pair<double, double> mountaincar_greedy_return(const MountainCarValueGrid& g, double stochasticity,
                                                           Task task, EvalRegion region, int episodes, Rng& rng) {
  MountainCarLoCA env(stochasticity, region);
  env.set_task(task);
  std::vector<double> returns;
  for (int e = 0; e < episodes; ++e) {
    auto s = env.reset(Start::evaluation, rng);
    double ret = 0.0, disc = 1.0;
    for (;;) {
      const auto r = env.step(g.greedy_action(s), rng);
      ret += disc * r.reward;
      disc *= env.discount();
      if (r.terminated || r.truncated) break;
      s = r.observation;
    }
    returns.push_back(ret);
  }
  double m = 0.0;
  for (double r : returns) m += r;
  m /= static_cast<double>(returns.size());
  double ss = 0.0;
  for (double r : returns) ss += (r - m) * (r - m);
  return {m, returns.size() > 1 ? std::sqrt(ss / static_cast<double>(returns.size() - 1) / static_cast<double>(returns.size())) : 0.0};
}

// == loca::tabular ============================================================================
//
// The tabular methods of Section 3 (SPEC Section 2), for any environment whose observation is a
// state id in [0, states) and whose actions are [0, actions).
//
// TabularModelBased<Config> learns an n-step model (n = Config::horizon) and does one
// state-value update per step before acting:
//     r̂(s,a) += α (G − r̂(s,a))                G = R_t + γ R_{t+1} + ... + γ^{n-1} R_{t+n-1}
//     p̂(·|s,a) += α (onehot(S_{t+n}) − p̂(·|s,a))    (zero vector when the episode terminated)
//     V(s) = max_a [ r̂(s,a) + γ^n Σ_s' p̂(s'|s,a) V(s') ]
// The state updated is drawn uniformly (PlanningState::random) or is the current state
// (PlanningState::current). Acting is ε-greedy on q(s,·) = r̂(s,·) + γ^n p̂(·|s,·)·V with ties
// broken uniformly at random. When an episode terminates, the pending n-step updates are made with
// the truncated return and the zero vector; when it is cut, the pending (incomplete) updates are
// dropped. Named configurations: MB1R (1-step, random), MB1C (1-step, current), MB2R (2-step,
// random).
//
// p̂ rows are stored sparsely (the next states seen so far from (s,a) and their weights), so a
// planning update costs O(actions x successors) instead of O(actions x states). The update is the
// SPEC formula applied to every stored entry; entries never seen are exactly 0.

enum class PlanningState : std::uint8_t { random, current };

struct TabularModelDefaults {
  using Scalar = double;
  static constexpr int horizon = 1;
  static constexpr PlanningState planning = PlanningState::random;
};
struct MB1RConfig : TabularModelDefaults {};
struct MB1CConfig : TabularModelDefaults {
  static constexpr PlanningState planning = PlanningState::current;
};
struct MB2RConfig : TabularModelDefaults {
  static constexpr int horizon = 2;
};

/// Run-time hyperparameters of the tabular model-based methods (paper values, Appendix A.2).
struct TabularModelParams {
  double alpha = 0.2;            ///< model step size
  double epsilon = 0.1;          ///< exploration of the ε-greedy behaviour policy
  double initial_value = 8.0;    ///< V at the start (optimistic)
  double initial_reward = 8.0;   ///< r̂ at the start (optimistic)
  void validate() const {
    detail::require(alpha > 0.0 && alpha <= 1.0, "TabularModelParams: alpha must lie in (0, 1]");
    detail::require(epsilon >= 0.0 && epsilon <= 1.0, "TabularModelParams: epsilon must lie in [0, 1]");
    detail::require(std::isfinite(initial_value) && std::isfinite(initial_reward),
                    "TabularModelParams: initial values must be finite");
  }
};

/// A frozen greedy policy over a table of action values; ties are broken uniformly at random.
class TabularGreedyPolicy {
 public:
  TabularGreedyPolicy() = default;
  /// `value(s, a)` is any callable giving the action value of (s, a).
  template <class F>
  TabularGreedyPolicy(int states, int actions, F&& value) {
    offsets_.reserve(static_cast<std::size_t>(states) + 1);
    offsets_.push_back(0);
    std::vector<double> q(static_cast<std::size_t>(actions));
    for (int s = 0; s < states; ++s) {
      for (int a = 0; a < actions; ++a) q[static_cast<std::size_t>(a)] = static_cast<double>(value(s, a));
      const double best = *std::max_element(q.begin(), q.end());
      for (int a = 0; a < actions; ++a)
        if (q[static_cast<std::size_t>(a)] == best) best_.push_back(a);
      offsets_.push_back(static_cast<int>(best_.size()));
    }
  }
  int operator()(int s, Rng& rng) const {
    const int lo = offsets_[static_cast<std::size_t>(s)], n = offsets_[static_cast<std::size_t>(s) + 1] - lo;
    return best_[static_cast<std::size_t>(lo + (n == 1 ? 0 : rng.integer(n)))];
  }
  /// The greedy actions of state s.
  std::span<const int> greedy_actions(int s) const {
    const int lo = offsets_[static_cast<std::size_t>(s)], hi = offsets_[static_cast<std::size_t>(s) + 1];
    return {best_.data() + lo, static_cast<std::size_t>(hi - lo)};
  }

 private:
  std::vector<int> offsets_, best_;
};

namespace detail {
/// ε-greedy over q(0..n-1) with uniform tie-breaking; q is a callable.
template <class Q>
int epsilon_greedy(int n, double epsilon, Rng& rng, Q&& q) {
  if (epsilon > 0.0 && rng.uniform() < epsilon) return rng.integer(n);
  std::array<int, 64> ties{};
  double best = -std::numeric_limits<double>::infinity();
  int count = 0;
  for (int a = 0; a < n; ++a) {
    const double v = static_cast<double>(q(a));
    if (v > best) {
      best = v;
      count = 0;
    }
    if (v == best) ties[static_cast<std::size_t>(count++)] = a;
  }
  return ties[static_cast<std::size_t>(count == 1 ? 0 : rng.integer(count))];
}
inline void check_table_sizes(int states, int actions, const char* who) {
  detail::require(states > 0, std::string(who) + ": the number of states must be positive");
  detail::require(actions > 0 && actions <= 64, std::string(who) + ": the number of actions must lie in [1, 64]");
}
}  // namespace detail

template <class Config = TabularModelDefaults>
class TabularModelBased {
  static_assert(Config::horizon >= 1 && Config::horizon <= 16,
                "TabularModelBased: Config::horizon (the model's number of steps) must lie in [1, 16]");
  static_assert(Config::planning == PlanningState::random || Config::planning == PlanningState::current,
                "TabularModelBased: Config::planning must be PlanningState::random or PlanningState::current");
  static_assert(std::is_floating_point_v<typename Config::Scalar>,
                "TabularModelBased: Config::Scalar must be a floating-point type");

 public:
  using Scalar = typename Config::Scalar;
  static constexpr int horizon = Config::horizon;
  static constexpr PlanningState planning = Config::planning;
  struct Entry {
    int next;
    Scalar weight;
    template <class Ar>
    void io(Ar& ar) {
      ar(next, weight);
    }
  };

  TabularModelBased(int states, int actions, double discount, TabularModelParams params = {})
      : states_(states), actions_(actions), gamma_(discount), params_(params) {
    detail::check_table_sizes(states, actions, "TabularModelBased");
    detail::require(discount > 0.0 && discount <= 1.0, "TabularModelBased: discount must lie in (0, 1]");
    params_.validate();
    gamma_n_ = std::pow(gamma_, horizon);
    v_ = Eigen::Matrix<Scalar, Eigen::Dynamic, 1>::Constant(states, static_cast<Scalar>(params_.initial_value));
    r_ = Eigen::Matrix<Scalar, Eigen::Dynamic, 1>::Constant(static_cast<Eigen::Index>(states) * actions,
                                                            static_cast<Scalar>(params_.initial_reward));
    p_.assign(static_cast<std::size_t>(states) * static_cast<std::size_t>(actions), {});
  }

  int num_states() const { return states_; }
  int num_actions() const { return actions_; }
  const TabularModelParams& params() const { return params_; }

  void begin_episode(int, Rng&) { pending_.clear(); }

  /// Planning (one state-value update) followed by ε-greedy action selection in state s.
  int act(int s, Rng& rng) {
    plan(planning == PlanningState::current ? s : rng.integer(states_));
    return detail::epsilon_greedy(actions_, params_.epsilon, rng, [&](int a) { return q(s, a); });
  }

  void observe(const Transition<int, int>& t, Rng&) {
    pending_.push_back({t.observation, t.action, t.reward});
    if (t.terminated) {
      // Flush: every pending update with its truncated return and the zero vector.
      for (std::size_t i = 0; i < pending_.size(); ++i) update_model(pending_, i, -1);
      pending_.clear();
      return;
    }
    if (static_cast<int>(pending_.size()) == horizon) {
      update_model(pending_, 0, t.next_observation);
      pending_.erase(pending_.begin());
    }
    if (t.truncated) pending_.clear();  // incomplete n-step targets at a cut are dropped
  }

  TabularGreedyPolicy evaluation_policy() const {
    return TabularGreedyPolicy(states_, actions_, [this](int s, int a) { return q(s, a); });
  }

  /// The planning update V(s) = max_a q(s, a).
  void plan(int s) {
    Scalar best = q(s, 0);
    for (int a = 1; a < actions_; ++a) best = std::max(best, q(s, a));
    v_(s) = best;
  }

  /// The one-step look-ahead q(s,a) = r̂(s,a) + γ^n Σ p̂(s'|s,a) V(s').
  Scalar q(int s, int a) const {
    const std::size_t k = index(s, a);
    Scalar expected = 0;
    for (const Entry& e : p_[k]) expected += e.weight * v_(e.next);
    return r_(static_cast<Eigen::Index>(k)) + static_cast<Scalar>(gamma_n_) * expected;
  }
  Scalar value(int s) const { return v_(s); }
  Scalar reward_model(int s, int a) const { return r_(static_cast<Eigen::Index>(index(s, a))); }
  Scalar transition_model(int s, int a, int next) const {
    for (const Entry& e : p_[index(s, a)])
      if (e.next == next) return e.weight;
    return 0;
  }
  /// The stored successors of (s, a) and their weights.
  std::span<const Entry> successors(int s, int a) const { return p_[index(s, a)]; }
  /// Number of n-step updates waiting for their target.
  std::size_t pending_updates() const { return pending_.size(); }

  template <class Ar>
  void io(Ar& ar) {
    ar(states_, actions_, gamma_, gamma_n_, params_.alpha, params_.epsilon, params_.initial_value,
       params_.initial_reward, v_, r_, p_, pending_);
  }

 private:
  struct Pending {
    int s, a;
    double reward;
    template <class Ar>
    void io(Ar& ar) {
      ar(s, a, reward);
    }
  };
  std::size_t index(int s, int a) const {
    return static_cast<std::size_t>(s) * static_cast<std::size_t>(actions_) + static_cast<std::size_t>(a);
  }
  /// Updates the model of pending[i] with the discounted rewards from i on and S_{t+n} = next.
  void update_model(const std::vector<Pending>& pending, std::size_t i, int next) {
    double g = 0.0, discount = 1.0;
    for (std::size_t j = i; j < pending.size(); ++j) {
      g += discount * pending[j].reward;
      discount *= gamma_;
    }
    const std::size_t k = index(pending[i].s, pending[i].a);
    const auto alpha = static_cast<Scalar>(params_.alpha);
    auto& rk = r_(static_cast<Eigen::Index>(k));
    rk += alpha * (static_cast<Scalar>(g) - rk);
    bool found = false;
    for (Entry& e : p_[k]) {
      const Scalar target = e.next == next ? Scalar(1) : Scalar(0);
      found = found || e.next == next;
      e.weight += alpha * (target - e.weight);
    }
    if (!found && next >= 0) p_[k].push_back({next, alpha * (Scalar(1) - Scalar(0))});
  }

  int states_, actions_;
  double gamma_, gamma_n_ = 1.0;
  TabularModelParams params_;
  Eigen::Matrix<Scalar, Eigen::Dynamic, 1> v_, r_;
  std::vector<std::vector<Entry>> p_;
  std::vector<Pending> pending_;
};

using MB1R = TabularModelBased<MB1RConfig>;
using MB1C = TabularModelBased<MB1CConfig>;
using MB2R = TabularModelBased<MB2RConfig>;

/// Eligibility traces of Sarsa(λ).
enum class Trace : std::uint8_t { dutch, accumulating, replacing };

inline const char* to_string(Trace t) {
  return t == Trace::dutch ? "dutch" : t == Trace::accumulating ? "accumulating" : "replacing";
}

/// Run-time hyperparameters of tabular Sarsa(λ) (paper values, Appendix A.2).
struct SarsaParams {
  double alpha = 0.03;
  double lambda = 0.95;
  double epsilon = 0.1;
  double initial_value = 8.0;
  Trace trace = Trace::dutch;
  void validate() const {
    detail::require(alpha > 0.0 && alpha <= 1.0, "SarsaParams: alpha must lie in (0, 1]");
    detail::require(lambda >= 0.0 && lambda <= 1.0, "SarsaParams: lambda must lie in [0, 1]");
    detail::require(epsilon >= 0.0 && epsilon <= 1.0, "SarsaParams: epsilon must lie in [0, 1]");
    detail::require(std::isfinite(initial_value), "SarsaParams: initial_value must be finite");
  }
};

/// Tabular Sarsa(λ) with true-online ("dutch"), accumulating or replacing traces. The trace
/// holds the step size. For each transition (S, A, R, S', A') with q_sa = Q(S,A) and
/// q_next = Q(S',A') (0 when S' is terminal):
///   dutch:        δ = R + γ q_next − q_old; e(S,A) += α (1 − e(S,A)); Q += δ e;
///                 Q(S,A) −= α (q_sa − q_old); q_old = q_next
///   accumulating: δ = R + γ q_next − q_sa; e(S,A) += α; Q += δ e
///   replacing:    as accumulating with e(S,A) = α
/// then e *= γλ. At the start of an episode e = 0 and q_old = 0. At a cut the update bootstraps
/// from Q(S',A') (a cut is not a terminal) and the next episode starts with fresh traces.
template <class Scalar = double>
class TabularSarsaLambda {
  static_assert(std::is_floating_point_v<Scalar>, "TabularSarsaLambda: Scalar must be a floating-point type");

 public:
  using Table = Eigen::Array<Scalar, Eigen::Dynamic, Eigen::Dynamic>;  // states x actions

  TabularSarsaLambda(int states, int actions, double discount, SarsaParams params = {})
      : states_(states), actions_(actions), gamma_(discount), params_(params) {
    detail::check_table_sizes(states, actions, "TabularSarsaLambda");
    detail::require(discount > 0.0 && discount <= 1.0, "TabularSarsaLambda: discount must lie in (0, 1]");
    params_.validate();
    q_ = Table::Constant(states, actions, static_cast<Scalar>(params_.initial_value));
    e_ = Table::Zero(states, actions);
  }

  int num_states() const { return states_; }
  int num_actions() const { return actions_; }
  const SarsaParams& params() const { return params_; }

  void begin_episode(int, Rng&) {
    e_.setZero();
    q_old_ = 0;
    next_action_ = -1;
  }

  int act(int s, Rng& rng) {
    if (next_action_ >= 0) return next_action_;
    return choose(s, rng);
  }

  void observe(const Transition<int, int>& t, Rng& rng) {
    const int s = t.observation, a = t.action;
    Scalar q_next = 0;
    next_action_ = -1;
    if (!t.terminated) {
      const int a2 = choose(t.next_observation, rng);
      q_next = q_(t.next_observation, a2);
      if (!t.truncated) next_action_ = a2;
    }
    const auto alpha = static_cast<Scalar>(params_.alpha), gamma = static_cast<Scalar>(gamma_);
    const auto r = static_cast<Scalar>(t.reward);
    const Scalar q_sa = q_(s, a);
    switch (params_.trace) {
      case Trace::dutch: {
        const Scalar delta = r + gamma * q_next - q_old_;
        e_(s, a) += alpha * (Scalar(1) - e_(s, a));
        q_ += delta * e_;
        q_(s, a) -= alpha * (q_sa - q_old_);
        q_old_ = q_next;
        break;
      }
      case Trace::accumulating:
      case Trace::replacing: {
        const Scalar delta = r + gamma * q_next - q_sa;
        if (params_.trace == Trace::accumulating) {
          e_(s, a) += alpha;
        } else {
          e_(s, a) = alpha;
        }
        q_ += delta * e_;
        break;
      }
    }
    e_ *= gamma * static_cast<Scalar>(params_.lambda);
  }

  TabularGreedyPolicy evaluation_policy() const {
    return TabularGreedyPolicy(states_, actions_, [this](int s, int a) { return q_(s, a); });
  }

  Scalar q(int s, int a) const { return q_(s, a); }
  Scalar trace(int s, int a) const { return e_(s, a); }
  const Table& q_table() const { return q_; }

  template <class Ar>
  void io(Ar& ar) {
    ar(states_, actions_, gamma_, params_.alpha, params_.lambda, params_.epsilon, params_.initial_value,
       params_.trace, q_, e_, q_old_, next_action_);
  }

 private:
  int choose(int s, Rng& rng) const {
    return detail::epsilon_greedy(actions_, params_.epsilon, rng, [&](int a) { return q_(s, a); });
  }

  int states_, actions_;
  double gamma_;
  SarsaParams params_;
  Table q_, e_;
  Scalar q_old_ = 0;
  int next_action_ = -1;
};

using SarsaLambda = TabularSarsaLambda<double>;

// == loca::TileCoder ==========================================================================
//
// Sutton's tile coding with asymmetric offsets (SPEC Section 3): `Tilings` tilings of a grid of
// `Tiles` tiles per dimension over a box, one active feature per tiling. Each state variable is
// scaled by (Tiles − 1) / (high − low); the coordinate of variable d in tiling i is
//     floor((floor(Tilings · f_d) + i · (1 + 2d)) / Tilings).
// Instead of hashing the coordinates (Sutton's tiles3, which collides once its table is full),
// features are indexed exactly: the coordinate of variable d in tiling i runs from
// floor(i (1 + 2d) / Tilings) to floor((Tilings (Tiles − 1) + i (1 + 2d)) / Tilings), which is
// always exactly `Tiles` values, so there are Tilings · Tiles^Dims features, laid out tiling after
// tiling, coordinates row-major. Active features come back as an array of indices
// sorted by tiling.

constexpr int detail_tiles_power(int base, int exponent) { return exponent == 0 ? 1 : base * detail_tiles_power(base, exponent - 1); }

template <int Tilings, int Tiles, int Dims = 2>
class TileCoder {
  static_assert(Tilings >= 1 && Tilings <= 64, "TileCoder: the number of tilings must lie in [1, 64]");
  static_assert(Tiles >= 2, "TileCoder: a tiling needs at least 2 tiles per dimension");
  static_assert(Dims >= 1 && Dims <= 8, "TileCoder: the number of state variables must lie in [1, 8]");

 public:
  static constexpr int tilings = Tilings, tiles = Tiles, dims = Dims;
  /// Smallest and largest coordinate of variable d in tiling i.
  static constexpr int min_coordinate(int i, int d) { return (i * (1 + 2 * d)) / Tilings; }
  static constexpr int max_coordinate(int i, int d) { return (Tilings * (Tiles - 1) + i * (1 + 2 * d)) / Tilings; }
  static constexpr int tiling_size(int i) {
    int n = 1;
    for (int d = 0; d < Dims; ++d) n *= max_coordinate(i, d) - min_coordinate(i, d) + 1;
    return n;
  }
  static constexpr int tiling_offset(int i) {
    int n = 0;
    for (int t = 0; t < i; ++t) n += tiling_size(t);
    return n;
  }
  static constexpr int features = tiling_offset(Tilings);
  static_assert(features == Tilings * detail_tiles_power(Tiles, Dims), "TileCoder: internal index layout");
  using Index = std::conditional_t<(features <= 65535), std::uint16_t, std::uint32_t>;
  using Active = std::array<Index, Tilings>;

  TileCoder(const std::array<double, Dims>& low, const std::array<double, Dims>& high) : low_(low) {
    for (int d = 0; d < Dims; ++d) {
      detail::require(high[static_cast<std::size_t>(d)] > low[static_cast<std::size_t>(d)],
                      "TileCoder: every upper bound must exceed its lower bound");
      scale_[static_cast<std::size_t>(d)] = (Tiles - 1) / (high[static_cast<std::size_t>(d)] - low[static_cast<std::size_t>(d)]);
    }
  }

  /// The active features of state s (one per tiling, sorted by tiling).
  Active active(const std::array<double, Dims>& s) const {
    std::array<int, Dims> q{};
    for (std::size_t d = 0; d < static_cast<std::size_t>(Dims); ++d) {
      const double f = std::clamp((s[d] - low_[d]) * scale_[d], 0.0, static_cast<double>(Tiles - 1));
      q[d] = static_cast<int>(std::floor(Tilings * f));
    }
    Active out{};
    for (int i = 0; i < Tilings; ++i) {
      int index = 0;
      for (int d = 0; d < Dims; ++d)
        index = index * (max_coordinate(i, d) - min_coordinate(i, d) + 1) +
                (q[static_cast<std::size_t>(d)] + i * (1 + 2 * d)) / Tilings - min_coordinate(i, d);
      out[static_cast<std::size_t>(i)] = static_cast<Index>(tiling_offset(i) + index);
    }
    return out;
  }
  /// The tile coordinates of state s in tiling i (for tests and plots).
  std::array<int, Dims> coordinates(const std::array<double, Dims>& s, int i) const {
    std::array<int, Dims> c{};
    for (std::size_t d = 0; d < static_cast<std::size_t>(Dims); ++d) {
      const double f = std::clamp((s[d] - low_[d]) * scale_[d], 0.0, static_cast<double>(Tiles - 1));
      c[d] = (static_cast<int>(std::floor(Tilings * f)) + i * (1 + 2 * static_cast<int>(d))) / Tilings;
    }
    return c;
  }

 private:
  std::array<double, Dims> low_{}, scale_{};
};

/// The state variables an agent's tile coder sees.
inline std::array<double, 2> state_vector(const CarState& s) { return {s.x, s.v}; }

/// A tile coder over MountainCarLoCA's state box.
template <int Tilings, int Tiles>
TileCoder<Tilings, Tiles, 2> mountaincar_tile_coder() {
  return TileCoder<Tilings, Tiles, 2>({MountainCarLoCA::x_min, MountainCarLoCA::v_min},
                                      {MountainCarLoCA::x_max, MountainCarLoCA::v_max});
}

// == loca::linear =============================================================================
//
// Linear methods over tile-coded features (Section 6 and Appendix C of the paper). Step sizes
// are given as in the paper, before division by the number of tilings: the effective step sizes
// are α / k and β / k.
//
// LinearSarsaLambda: Q(s, a) = Σ_{j ∈ φ(s)} w(j, a); traces as in the tabular version (the trace
// holds the step size), generalised to several active features: dutch
//     e(φ, A) += α (1 − Σ_{j∈φ} e(j, A)) on the active entries; w += δ e; w(φ, A) −= α (q − q_old)
// with δ = R + γ q' − q_old; accumulating e(φ, A) += α, replacing e(φ, A) = α, δ = R + γ q' − q.
// Choice: dutch (true online) traces by default; the paper does not name the trace it used.
//
// LinearDyna<Coder, SearchControl>: a linear expectation model per action,
//     F_a += β ((1 − Z) φ' − F_a φ) φᵀ,   b_a += β (R − b_aᵀ φ) φ,
// a linear value function θ, action selection ε-greedy on q(φ, a) = b_aᵀ φ + γ θᵀ F_a φ, and
// `planning_steps` planning updates per real step. The search control decides which vectors are
// planned:
//   planning_buffer       adaptive linear Dyna (Algorithm 1 of the paper): x drawn uniformly from
//                         a FIFO buffer of the last `buffer` visited feature vectors;
//                         δ = max_a (b_aᵀx + γ θᵀF_a x) − θᵀx, θ += α δ x. The TD update from real
//                         experience, θ += α (R + γ (1 − Z) θᵀφ' − θᵀφ) φ, is made only when the
//                         action taken was greedy.
//   prioritized_sweeping  linear Dyna (Sutton et al. 2012, Algorithm 4) as modified by the paper:
//                         every real step makes the TD update and puts each active feature on a
//                         priority queue with priority |δ|; a planning step pops the top feature
//                         i and updates 5 predecessors j (features with F_a(i, j) ≠ 0 for some a)
//                         drawn at random, with one-hot vectors:
//                         δ_j = max_a (b_a(j) + γ θᵀ F_a e_j) − θ(j), θ(j) += α δ_j, and queues j
//                         with priority |δ_j|. The queue holds at most 400,000 entries and drops
//                         its oldest 20 % when full.
//   random_one_hot        as prioritized_sweeping, but each planning step updates one uniformly
//                         drawn one-hot feature.
// F is dense (the least-squares model of overlapping tiles has non-zeros almost everywhere, see
// the note in README), stored as one matrix with the columns of the actions of a feature side
// by side, so q(φ, ·) reads k contiguous blocks; updates and action values touch only the
// columns of the active features. Choice: θ, F and b are initialised to zero (Algorithm 1).

/// Run-time hyperparameters of linear Sarsa(λ) (paper's best for p = 0, Table C.3).
struct LinearSarsaParams {
  double alpha = 0.1;    ///< divided by the number of tilings
  double lambda = 0.5;
  double epsilon = 0.1;
  double initial_value = 0.0;
  Trace trace = Trace::dutch;
  void validate() const {
    detail::require(alpha > 0.0 && alpha <= 1.0, "LinearSarsaParams: alpha must lie in (0, 1]");
    detail::require(lambda >= 0.0 && lambda <= 1.0, "LinearSarsaParams: lambda must lie in [0, 1]");
    detail::require(epsilon >= 0.0 && epsilon <= 1.0, "LinearSarsaParams: epsilon must lie in [0, 1]");
    detail::require(std::isfinite(initial_value), "LinearSarsaParams: initial_value must be finite");
  }
};

/// The greedy policy of a linear agent: a const view of the agent (learning is frozen while an
/// evaluation holds it).
template <class Agent>
struct LinearGreedyPolicy {
  const Agent* agent;
  template <class Obs>
  int operator()(const Obs& s, Rng& rng) const {
    return agent->greedy_action(s, rng);
  }
};

namespace detail {
/// Index of the maximum of q[0..n) with uniform random tie-breaking.
template <class T>
int argmax_random_ties(const T* q, int n, Rng& rng) {
  std::array<int, 64> ties{};
  int count = 0;
  T best = q[0];
  for (int a = 0; a < n; ++a) {
    if (q[a] > best) {
      best = q[a];
      count = 0;
    }
    if (q[a] == best) ties[static_cast<std::size_t>(count++)] = a;
  }
  return ties[static_cast<std::size_t>(count == 1 ? 0 : rng.integer(count))];
}
}  // namespace detail

template <class Coder, class Scalar = double>
class LinearSarsaLambda {
  static_assert(std::is_floating_point_v<Scalar>, "LinearSarsaLambda: Scalar must be a floating-point type");

 public:
  static constexpr int k = Coder::tilings, m = Coder::features;
  using Active = typename Coder::Active;

  LinearSarsaLambda(Coder coder, int actions, double discount, LinearSarsaParams params = {})
      : coder_(coder), actions_(actions), gamma_(discount), params_(params) {
    detail::check_table_sizes(m, actions, "LinearSarsaLambda");
    params_.validate();
    alpha_ = params_.alpha / k;
    w_ = Table::Constant(m, actions, static_cast<Scalar>(params_.initial_value / k));
    e_ = Table::Zero(m, actions);
  }
  const LinearSarsaParams& params() const { return params_; }
  int num_actions() const { return actions_; }

  template <class Obs>
  void begin_episode(const Obs&, Rng&) {
    e_.setZero();
    q_old_ = 0;
    next_action_ = -1;
  }
  template <class Obs>
  int act(const Obs& s, Rng& rng) {
    return next_action_ >= 0 ? next_action_ : choose(coder_.active(state_vector(s)), rng);
  }
  template <class Obs>
  void observe(const Transition<Obs, int>& t, Rng& rng) {
    const Active phi = coder_.active(state_vector(t.observation));
    const int a = t.action;
    Scalar q_next = 0;
    next_action_ = -1;
    if (!t.terminated) {
      const Active phi2 = coder_.active(state_vector(t.next_observation));
      const int a2 = choose(phi2, rng);
      q_next = q(phi2, a2);
      if (!t.truncated) next_action_ = a2;
    }
    const auto alpha = static_cast<Scalar>(alpha_), gamma = static_cast<Scalar>(gamma_);
    const Scalar q_sa = q(phi, a), r = static_cast<Scalar>(t.reward);
    switch (params_.trace) {
      case Trace::dutch: {
        const Scalar delta = r + gamma * q_next - q_old_;
        Scalar et = 0;
        for (auto j : phi) et += e_(j, a);
        for (auto j : phi) e_(j, a) += alpha * (Scalar(1) - et);
        w_ += delta * e_;
        for (auto j : phi) w_(j, a) -= alpha * (q_sa - q_old_);
        q_old_ = q_next;
        break;
      }
      case Trace::accumulating:
      case Trace::replacing: {
        const Scalar delta = r + gamma * q_next - q_sa;
        for (auto j : phi) e_(j, a) = (params_.trace == Trace::accumulating ? e_(j, a) : Scalar(0)) + alpha;
        w_ += delta * e_;
        break;
      }
    }
    e_ *= gamma * static_cast<Scalar>(params_.lambda);
  }

  LinearGreedyPolicy<LinearSarsaLambda> evaluation_policy() const { return {this}; }

  Scalar q(const Active& phi, int a) const {
    Scalar s = 0;
    for (auto j : phi) s += w_(j, a);
    return s;
  }
  template <class Obs>
  Scalar q(const Obs& s, int a) const {
    return q(coder_.active(state_vector(s)), a);
  }
  template <class Obs>
  int greedy_action(const Obs& s, Rng& rng) const {
    const Active phi = coder_.active(state_vector(s));
    std::array<Scalar, 64> qs{};
    for (int a = 0; a < actions_; ++a) qs[static_cast<std::size_t>(a)] = q(phi, a);
    return detail::argmax_random_ties(qs.data(), actions_, rng);
  }
  /// max_a Q(s, a) (heatmaps).
  template <class Obs>
  double value(const Obs& s) const {
    const Active phi = coder_.active(state_vector(s));
    Scalar best = q(phi, 0);
    for (int a = 1; a < actions_; ++a) best = std::max(best, q(phi, a));
    return static_cast<double>(best);
  }
  Scalar weight(int j, int a) const { return w_(j, a); }
  Scalar trace(int j, int a) const { return e_(j, a); }
  const Coder& coder() const { return coder_; }

  template <class Ar>
  void io(Ar& ar) {
    ar(actions_, gamma_, alpha_, params_.alpha, params_.lambda, params_.epsilon, params_.initial_value, params_.trace,
       w_, e_, q_old_, next_action_);
  }

 private:
  using Table = Eigen::Array<Scalar, Eigen::Dynamic, Eigen::Dynamic>;
  int choose(const Active& phi, Rng& rng) const {
    return detail::epsilon_greedy(actions_, params_.epsilon, rng, [&](int a) { return q(phi, a); });
  }

  Coder coder_;
  int actions_;
  double gamma_, alpha_ = 0.0;
  LinearSarsaParams params_;
  Table w_, e_;
  Scalar q_old_ = 0;
  int next_action_ = -1;
};

enum class SearchControl : std::uint8_t { planning_buffer, prioritized_sweeping, random_one_hot };
inline const char* to_string(SearchControl c) {
  return c == SearchControl::planning_buffer ? "planning buffer"
         : c == SearchControl::prioritized_sweeping ? "prioritized sweeping" : "random one-hot";
}

/// Run-time hyperparameters of the linear Dyna family (defaults: adaptive linear Dyna's best for
/// p = 0, Table C.3 of the paper).
struct LinearDynaParams {
  double alpha = 0.05;                 ///< value step size, divided by the number of tilings
  double beta = 0.01;                  ///< model step size, divided by the number of tilings
  double epsilon = 0.5;
  int planning_steps = 5;
  std::size_t buffer = 4000000;        ///< planning-buffer capacity (planning_buffer)
  std::size_t queue = 400000;          ///< priority-queue capacity (prioritized_sweeping)
  double queue_drop = 0.2;             ///< fraction of the oldest queue entries dropped when full
  int predecessors = 5;                ///< predecessors updated per planning step (prioritized_sweeping)
  void validate() const {
    detail::require(alpha > 0.0 && alpha <= 1.0, "LinearDynaParams: alpha must lie in (0, 1]");
    detail::require(beta > 0.0 && beta <= 1.0, "LinearDynaParams: beta must lie in (0, 1]");
    detail::require(epsilon >= 0.0 && epsilon <= 1.0, "LinearDynaParams: epsilon must lie in [0, 1]");
    detail::require(planning_steps >= 0, "LinearDynaParams: planning_steps must not be negative");
    detail::require(buffer >= 1, "LinearDynaParams: the planning buffer needs room for one vector");
    detail::require(queue >= 10, "LinearDynaParams: the priority queue needs room for 10 entries");
    detail::require(queue_drop > 0.0 && queue_drop <= 1.0, "LinearDynaParams: queue_drop must lie in (0, 1]");
    detail::require(predecessors >= 1, "LinearDynaParams: predecessors must be at least 1");
  }
};

template <class Coder, SearchControl Control, class Scalar = float>
class LinearDyna {
  static_assert(std::is_floating_point_v<Scalar>, "LinearDyna: Scalar must be a floating-point type");

 public:
  static constexpr int k = Coder::tilings, m = Coder::features;
  static constexpr SearchControl control = Control;
  using Index = typename Coder::Index;
  using Active = typename Coder::Active;
  using Matrix = Eigen::Matrix<Scalar, Eigen::Dynamic, Eigen::Dynamic>;
  using Vector = Eigen::Matrix<Scalar, Eigen::Dynamic, 1>;

  LinearDyna(Coder coder, int actions, double discount, LinearDynaParams params = {})
      : coder_(coder), actions_(actions), gamma_(discount), params_(params) {
    detail::check_table_sizes(m, actions, "LinearDyna");
    detail::require(actions <= 16, "LinearDyna: at most 16 actions");
    params_.validate();
    alpha_ = params_.alpha / k;
    beta_ = params_.beta / k;
    F_ = Matrix::Zero(m, static_cast<Eigen::Index>(m) * actions);
    b_ = Matrix::Zero(m, actions);
    theta_ = Vector::Zero(m);
    p_ = Vector::Zero(m);
    e_ = Vector::Zero(m);
    if constexpr (Control == SearchControl::prioritized_sweeping) {
      words_ = (m + 63) / 64;
      support_.assign(static_cast<std::size_t>(m) * words_, 0);
      predecessors_.assign(static_cast<std::size_t>(m), {});
    }
  }
  const LinearDynaParams& params() const { return params_; }
  int num_actions() const { return actions_; }

  template <class Obs>
  void begin_episode(const Obs&, Rng&) {}

  /// ε-greedy on q(φ, ·); remembers whether the action taken was greedy.
  template <class Obs>
  int act(const Obs& s, Rng& rng) {
    const Active phi = coder_.active(state_vector(s));
    std::array<Scalar, 16> q{};
    action_values(phi, q.data());
    int a;
    if (params_.epsilon > 0.0 && rng.uniform() < params_.epsilon) {
      a = rng.integer(actions_);
    } else {
      a = detail::argmax_random_ties(q.data(), actions_, rng);
    }
    const Scalar best = *std::max_element(q.begin(), q.begin() + actions_);
    last_greedy_ = q[static_cast<std::size_t>(a)] == best;
    return a;
  }

  template <class Obs>
  void observe(const Transition<Obs, int>& t, Rng& rng) {
    const Active phi = coder_.active(state_vector(t.observation));
    const bool z = t.terminated;
    Active phi2{};
    if (!z) phi2 = coder_.active(state_vector(t.next_observation));
    const int a = t.action;
    if constexpr (Control == SearchControl::planning_buffer) push_buffer(phi);
    // 1. TD update from real experience (adaptive: only after a greedy action).
    Scalar delta = static_cast<Scalar>(t.reward) - dot(phi);
    if (!z) delta += static_cast<Scalar>(gamma_) * dot(phi2);
    if (Control != SearchControl::planning_buffer || last_greedy_)
      for (auto j : phi) theta_(j) += static_cast<Scalar>(alpha_) * delta;
    // 2. Model update: F_a += β ((1 − Z) φ' − F_a φ) φᵀ, b_a += β (R − b_aᵀ φ) φ.
    update_model(phi, phi2, z, a, t.reward);
    // 3. Planning.
    if constexpr (Control == SearchControl::planning_buffer) {
      for (int n = 0; n < params_.planning_steps; ++n) plan(buffer_[static_cast<std::size_t>(rng.integer(static_cast<std::uint64_t>(buffer_.size())))]);
    } else if constexpr (Control == SearchControl::prioritized_sweeping) {
      for (auto j : phi) queue_push(j, std::abs(static_cast<float>(delta)));
      for (int n = 0; n < params_.planning_steps && !queue_.empty(); ++n) {
        const Index i = queue_pop();
        auto& pred = predecessors_[i];
        const int count = static_cast<int>(pred.size());
        const int take = std::min(count, params_.predecessors);
        // A partial Fisher–Yates shuffle picks `take` distinct predecessors uniformly.
        for (int c = 0; c < take; ++c) {
          const int pick = c + rng.integer(count - c);
          std::swap(pred[static_cast<std::size_t>(c)], pred[static_cast<std::size_t>(pick)]);
          const Index j = pred[static_cast<std::size_t>(c)];
          queue_push(j, std::abs(static_cast<float>(plan_one_hot(j))));
        }
      }
    } else {
      for (int n = 0; n < params_.planning_steps; ++n) plan_one_hot(static_cast<Index>(rng.integer(m)));
    }
  }

  LinearGreedyPolicy<LinearDyna> evaluation_policy() const { return {this}; }

  template <class Obs>
  int greedy_action(const Obs& s, Rng& rng) const {
    std::array<Scalar, 16> q{};
    action_values(coder_.active(state_vector(s)), q.data());
    return detail::argmax_random_ties(q.data(), actions_, rng);
  }

  /// q(φ, a) = b_aᵀφ + γ θᵀF_aφ for every action, into q[0..actions).
  void action_values(const Active& phi, Scalar* q) const {
    for (int a = 0; a < actions_; ++a) q[a] = 0;
    for (auto j : phi)
      for (int a = 0; a < actions_; ++a) q[a] += b_(j, a) + static_cast<Scalar>(gamma_) * column(j, a).dot(theta_);
  }
  /// One planning update with the feature vector x (k active features).
  void plan(const Active& x) {
    std::array<Scalar, 16> q{};
    action_values(x, q.data());
    const Scalar best = *std::max_element(q.begin(), q.begin() + actions_);
    const Scalar delta = best - dot(x);
    for (auto j : x) theta_(j) += static_cast<Scalar>(alpha_) * delta;
  }
  /// One planning update with the one-hot vector e_j; returns δ_j.
  Scalar plan_one_hot(Index j) {
    Scalar best = -std::numeric_limits<Scalar>::infinity();
    for (int a = 0; a < actions_; ++a)
      best = std::max(best, b_(j, a) + static_cast<Scalar>(gamma_) * column(j, a).dot(theta_));
    const Scalar delta = best - theta_(j);
    theta_(j) += static_cast<Scalar>(alpha_) * delta;
    return delta;
  }

  // -- inspection (tests, heatmaps) --
  template <class Obs>
  double value(const Obs& s) const {
    return static_cast<double>(dot(coder_.active(state_vector(s))));
  }
  /// b_aᵀφ(s).
  template <class Obs>
  double reward_model(const Obs& s, int a) const {
    Scalar r = 0;
    for (auto j : coder_.active(state_vector(s))) r += b_(j, a);
    return static_cast<double>(r);
  }
  /// θᵀF_aφ(s): the value the model expects after a from s.
  template <class Obs>
  double expected_next_value(const Obs& s, int a) const {
    Scalar r = 0;
    for (auto j : coder_.active(state_vector(s))) r += column(j, a).dot(theta_);
    return static_cast<double>(r);
  }
  Scalar model(int i, int j, int a) const { return F_(i, static_cast<Eigen::Index>(j) * actions_ + a); }
  Scalar reward_weight(int j, int a) const { return b_(j, a); }
  Scalar theta(int j) const { return theta_(j); }
  std::size_t buffer_size() const { return buffer_.size(); }
  std::size_t queue_size() const { return queue_.size(); }
  /// The predecessors of feature i found so far (prioritized sweeping only).
  const std::vector<Index>& predecessors(int i) const {
    detail::require(Control == SearchControl::prioritized_sweeping, "LinearDyna::predecessors: only kept by prioritized sweeping");
    return predecessors_[static_cast<std::size_t>(i)];
  }
  bool last_action_greedy() const { return last_greedy_; }
  const Coder& coder() const { return coder_; }

  template <class Ar>
  void io(Ar& ar) {
    ar(actions_, gamma_, alpha_, beta_, params_.alpha, params_.beta, params_.epsilon, params_.planning_steps,
       params_.buffer, params_.queue, params_.queue_drop, params_.predecessors, F_, b_, theta_, buffer_, buffer_head_,
       queue_, queue_seq_, words_, support_, predecessors_, last_greedy_);
  }

 private:
  struct QueueEntry {
    float priority;
    std::uint64_t seq;
    Index feature;
    template <class Ar>
    void io(Ar& ar) {
      ar(priority, seq, feature);
    }
  };
  struct QueueOrder {  // max-heap on priority; among equal priorities the older entry first
    bool operator()(const QueueEntry& a, const QueueEntry& b) const {
      return a.priority < b.priority || (a.priority == b.priority && a.seq > b.seq);
    }
  };

  auto column(Index j, int a) const { return F_.col(static_cast<Eigen::Index>(j) * actions_ + a); }
  auto column(Index j, int a) { return F_.col(static_cast<Eigen::Index>(j) * actions_ + a); }
  Scalar dot(const Active& phi) const {
    Scalar s = 0;
    for (auto j : phi) s += theta_(j);
    return s;
  }

  void update_model(const Active& phi, const Active& phi2, bool terminal, int a, double reward) {
    // e = (1 − Z) φ' − F_a φ
    p_.setZero();
    for (auto j : phi) p_ += column(j, a);
    e_ = -p_;
    if (!terminal)
      for (auto i : phi2) e_(i) += Scalar(1);
    if constexpr (Control == SearchControl::prioritized_sweeping) track_support(phi, phi2, terminal);
    const auto beta = static_cast<Scalar>(beta_);
    for (auto j : phi) column(j, a) += beta * e_;
    Scalar br = 0;
    for (auto j : phi) br += b_(j, a);
    const Scalar rb = beta * (static_cast<Scalar>(reward) - br);
    for (auto j : phi) b_(j, a) += rb;
  }

  /// Records the new structural non-zeros F_a(i, j), j ∈ φ: i becomes a successor of j, so j a
  /// predecessor of i. The rows that change are those where e ≠ 0.
  void track_support(const Active& phi, const Active&, bool) {
    mask_.assign(words_, 0);
    for (int i = 0; i < m; ++i)
      if (e_(i) != Scalar(0)) mask_[static_cast<std::size_t>(i >> 6)] |= std::uint64_t{1} << (i & 63);
    for (auto j : phi) {
      std::uint64_t* s = &support_[static_cast<std::size_t>(j) * words_];
      for (std::size_t w = 0; w < words_; ++w) {
        std::uint64_t fresh = mask_[w] & ~s[w];
        s[w] |= mask_[w];
        while (fresh) {
          const int bit = std::countr_zero(fresh);
          fresh &= fresh - 1;
          predecessors_[w * 64 + static_cast<std::size_t>(bit)].push_back(j);
        }
      }
    }
  }

  void push_buffer(const Active& phi) {
    if (buffer_.size() < params_.buffer) {
      buffer_.push_back(phi);
    } else {
      buffer_[buffer_head_] = phi;
      buffer_head_ = (buffer_head_ + 1) % params_.buffer;
    }
  }

  void queue_push(Index feature, float priority) {
    if (queue_.size() >= params_.queue) {
      // Drop the oldest entries (smallest sequence numbers), then restore the heap.
      const auto drop = std::max<std::size_t>(1, static_cast<std::size_t>(params_.queue_drop * static_cast<double>(queue_.size())));
      std::nth_element(queue_.begin(), queue_.begin() + static_cast<std::ptrdiff_t>(drop), queue_.end(),
                       [](const QueueEntry& a, const QueueEntry& b) { return a.seq < b.seq; });
      queue_.erase(queue_.begin(), queue_.begin() + static_cast<std::ptrdiff_t>(drop));
      std::make_heap(queue_.begin(), queue_.end(), QueueOrder{});
    }
    queue_.push_back({priority, queue_seq_++, feature});
    std::push_heap(queue_.begin(), queue_.end(), QueueOrder{});
  }
  Index queue_pop() {
    std::pop_heap(queue_.begin(), queue_.end(), QueueOrder{});
    const Index f = queue_.back().feature;
    queue_.pop_back();
    return f;
  }

  Coder coder_;
  int actions_;
  double gamma_, alpha_ = 0.0, beta_ = 0.0;
  LinearDynaParams params_;
  Matrix F_, b_;
  Vector theta_, p_, e_;
  std::vector<Active> buffer_;
  std::size_t buffer_head_ = 0;
  std::vector<QueueEntry> queue_;
  std::uint64_t queue_seq_ = 0;
  std::size_t words_ = 0;
  std::vector<std::uint64_t> support_, mask_;
  std::vector<std::vector<Index>> predecessors_;
  bool last_greedy_ = false;
};

template <class Coder, class Scalar = float>
using AdaptiveLinearDyna = LinearDyna<Coder, SearchControl::planning_buffer, Scalar>;
template <class Coder, class Scalar = float>
using PrioritizedLinearDyna = LinearDyna<Coder, SearchControl::prioritized_sweeping, Scalar>;

// == loca::Experiment =========================================================================
//
// The improved LoCA protocol (Section 2.3 of the paper, SPEC Section 1) as an object the caller
// steps:
//     loca::Experiment exp(env, agent, schedule, seed, run);
//     while (!exp.done()) exp.step();
// Each phase sets the task and the training initial-state distribution; the agent is never told
// that the phase changed (it keeps everything). The ongoing training episode is cut at the end of
// a phase: the agent sees that last transition with truncated = true. Evaluations happen before
// any training (when `evaluate_at_start`), after every `eval_interval` training steps and at the
// end of every phase; an evaluation that closes a phase belongs to that phase. An evaluation runs
// the agent's frozen greedy policy on a copy of the environment for `eval_episodes` episodes from
// Start::evaluation and records the mean discounted return; with `top_terminal_episodes` > 0 it
// also records the top-terminal fraction of the original LoCA setup (episodes from
// Start::top_terminal that end in the terminal with the higher reward of the current task).
// Evaluation draws only from the run's evaluation stream: training is the same with or without it.
//
// The whole state (environment, agent, generators, phase, step, evaluations) is saved and
// restored with loca::save_state / loca::load_state; a resumed experiment continues exactly as
// the uninterrupted one would.

struct Phase {
  Task task = Task::A;
  Start start = Start::phase1;
  std::int64_t steps = 0;
  template <class Ar>
  void io(Ar& ar) {
    ar(task, start, steps);
  }
};

struct Schedule {
  std::vector<Phase> phases;
  std::int64_t eval_interval = 500;  ///< training steps between evaluations
  int eval_episodes = 100;           ///< episodes per evaluation
  int top_terminal_episodes = 0;     ///< episodes for the top-terminal fraction (0: not measured)
  bool evaluate_at_start = true;     ///< evaluate once before any training

  std::int64_t total_steps() const {
    std::int64_t n = 0;
    for (const auto& p : phases) n += p.steps;
    return n;
  }
  /// Training steps at the end of phase `i` (0-based).
  std::int64_t phase_end(std::size_t i) const {
    std::int64_t n = 0;
    for (std::size_t k = 0; k <= i && k < phases.size(); ++k) n += phases[k].steps;
    return n;
  }
  /// Number of evaluations an experiment with this schedule records.
  std::int64_t evaluation_count() const {
    std::int64_t n = evaluate_at_start ? 1 : 0, begin = 0;
    for (const auto& p : phases) {
      const std::int64_t end = begin + p.steps;
      n += end / eval_interval - begin / eval_interval + (end % eval_interval != 0 ? 1 : 0);
      begin = end;
    }
    return n;
  }
  void validate() const {
    detail::require(!phases.empty(), "Schedule: at least one phase is needed");
    for (const auto& p : phases) detail::require(p.steps > 0, "Schedule: every phase needs a positive number of steps");
    detail::require(eval_interval > 0, "Schedule: eval_interval must be positive");
    detail::require(eval_episodes > 0, "Schedule: eval_episodes must be positive");
    detail::require(top_terminal_episodes >= 0, "Schedule: top_terminal_episodes must not be negative");
  }
  template <class Ar>
  void io(Ar& ar) {
    ar(phases, eval_interval, eval_episodes, top_terminal_episodes, evaluate_at_start);
  }
};

/// The three LoCA phases: task A from everywhere, task B from the T1-zone, task B from everywhere.
inline std::vector<Phase> loca_phases(std::int64_t steps1, std::int64_t steps2, std::int64_t steps3) {
  std::vector<Phase> p{{Task::A, Start::phase1, steps1}, {Task::B, Start::phase2, steps2}};
  if (steps3 > 0) p.push_back({Task::B, Start::phase3, steps3});
  return p;
}

/// SPEC Section 2: 100,000 / 50,000 / 50,000 steps, 100 evaluation episodes every 500 steps and
/// before training; the top-terminal fraction from 10 episodes.
inline Schedule gridworld_schedule() {
  Schedule s;
  s.phases = loca_phases(100000, 50000, 50000);
  s.eval_interval = 500;
  s.eval_episodes = 100;
  s.top_terminal_episodes = 10;
  return s;
}

struct Evaluation {
  int phase = 1;              ///< the phase being trained (1-based)
  std::int64_t step = 0;      ///< training steps taken so far in the whole experiment
  double mean_return = 0.0;   ///< mean discounted return of the evaluation episodes
  double top_terminal_fraction = std::numeric_limits<double>::quiet_NaN();  ///< NaN: not measured
  template <class Ar>
  void io(Ar& ar) {
    ar(phase, step, mean_return, top_terminal_fraction);
  }
};

/// Runs `episodes` episodes of `policy` from `start` on `env` and returns the mean discounted
/// return; `top_hits`, when given, receives the number that ended in top_terminal(env.task()).
template <Environment Env, class P>
double evaluate_policy(Env& env, const P& policy, Start start, int episodes, Rng& rng, int* top_hits = nullptr) {
  const double gamma = env.discount();
  const Terminal top = top_terminal(env.task());
  double total = 0.0;
  int hits = 0;
  for (int i = 0; i < episodes; ++i) {
    auto obs = env.reset(start, rng);
    double g = 0.0, discount = 1.0;
    for (;;) {
      auto r = env.step(policy(obs, rng), rng);
      g += discount * r.reward;
      discount *= gamma;
      if (r.terminated) hits += r.terminal == top ? 1 : 0;
      if (r.terminated || r.truncated) break;
      obs = std::move(r.observation);
    }
    total += g;
  }
  if (top_hits) *top_hits = hits;
  return total / episodes;
}

template <Environment Env, Agent<Env> Ag>
class Experiment {
 public:
  using Observation = typename Env::Observation;

  Experiment(Env env, Ag agent, Schedule schedule, std::uint64_t seed, std::uint64_t run)
      : env_(std::move(env)),
        eval_env_(env_),
        agent_(std::move(agent)),
        schedule_(std::move(schedule)),
        rng_(RunStreams::derive(seed, run)) {
    schedule_.validate();
    total_ = schedule_.total_steps();
    phase_end_ = schedule_.phase_end(0);
    env_.set_task(schedule_.phases[0].task);
  }

  /// True when every training step and the final evaluation are done.
  bool done() const { return started_ && step_ >= total_; }

  /// One training step (and the evaluations and phase switch it triggers). The first call also
  /// makes the evaluation before training.
  void step() {
    if (!started_) {
      started_ = true;
      if (schedule_.evaluate_at_start) evaluate();
    }
    if (step_ >= total_) return;
    const Phase& phase = schedule_.phases[static_cast<std::size_t>(phase_)];
    if (!in_episode_) {
      obs_ = env_.reset(phase.start, rng_.environment);
      agent_.begin_episode(obs_, rng_.agent);
      in_episode_ = true;
    }
    const auto action = agent_.act(obs_, rng_.agent);
    auto r = env_.step(action, rng_.environment);
    ++step_;
    const bool phase_over = step_ == phase_end_;
    const bool cut = !r.terminated && (r.truncated || phase_over);
    agent_.observe(Transition<Observation, typename Env::Action>{obs_, action, r.reward, r.observation,
                                                                 r.terminated, cut},
                   rng_.agent);
    if (r.terminated || cut) {
      in_episode_ = false;
    } else {
      obs_ = std::move(r.observation);
    }
    if (step_ % schedule_.eval_interval == 0 || phase_over) evaluate();
    if (phase_over && static_cast<std::size_t>(phase_) + 1 < schedule_.phases.size()) {
      ++phase_;
      phase_end_ = schedule_.phase_end(static_cast<std::size_t>(phase_));
      env_.set_task(schedule_.phases[static_cast<std::size_t>(phase_)].task);
    }
  }

  /// Steps until done (or `max_steps` more training steps); returns the steps taken.
  std::int64_t run(std::int64_t max_steps = std::numeric_limits<std::int64_t>::max()) {
    const std::int64_t begin = step_;
    while (!done() && step_ - begin < max_steps) step();
    return step_ - begin;
  }

  std::int64_t steps() const { return step_; }
  std::int64_t total_steps() const { return total_; }
  int phase() const { return phase_ + 1; }
  const Schedule& schedule() const { return schedule_; }
  const std::vector<Evaluation>& evaluations() const { return evals_; }
  const Env& env() const { return env_; }
  const Ag& agent() const { return agent_; }
  Ag& agent() { return agent_; }
  const RunStreams& streams() const { return rng_; }

  template <class Ar>
  void io(Ar& ar) {
    ar(schedule_, total_, phase_end_, env_, eval_env_, agent_, rng_, step_, phase_, in_episode_, started_, obs_,
       evals_);
  }

 private:
  void evaluate() {
    const Phase& phase = schedule_.phases[static_cast<std::size_t>(phase_)];
    const auto policy = agent_.evaluation_policy();
    eval_env_.set_task(phase.task);
    Evaluation e;
    e.phase = phase_ + 1;
    e.step = step_;
    e.mean_return = evaluate_policy(eval_env_, policy, Start::evaluation, schedule_.eval_episodes, rng_.evaluation);
    if (schedule_.top_terminal_episodes > 0) {
      int hits = 0;
      evaluate_policy(eval_env_, policy, Start::top_terminal, schedule_.top_terminal_episodes, rng_.evaluation, &hits);
      e.top_terminal_fraction = static_cast<double>(hits) / schedule_.top_terminal_episodes;
    }
    evals_.push_back(e);
  }

  Env env_, eval_env_;
  Ag agent_;
  Schedule schedule_;
  RunStreams rng_;
  std::int64_t total_ = 0, phase_end_ = 0, step_ = 0;
  int phase_ = 0;
  bool in_episode_ = false, started_ = false;
  Observation obs_{};
  std::vector<Evaluation> evals_;
};

// == loca::stats ==============================================================================
//
// Per-phase summaries over runs, the verdict of SPEC Section 1 and the LoCA regret.
//   phase_end[p]     mean over runs of (mean of the last `window` evaluations of phase p)
//   stderr[p]        standard error of that mean over runs (sample standard deviation / sqrt(R);
//                    0 for one run)
//   fraction[p]      phase_end[p] / optimal return of the task of phase p
//   verdict          "adaptive": near-optimal (fraction >= near_optimal) at the end of phases 1
//                    and 2; "non-adaptive": near-optimal at the end of phase 1 only; "no
//                    assessment": not near-optimal at the end of phase 1
//   loca_regret      per run Σ over the evaluations of the phase that starts from Start::phase3
//                    of (1 − top-terminal fraction) × eval_interval, in steps; mean and standard
//                    error over runs (NaN when not measured)

/// One finished run: its method, index and evaluations.
struct RunResult {
  std::string method;
  int run = 0;
  std::vector<Evaluation> evaluations;
  double seconds = 0.0;  ///< wall time of the run
};

struct SummaryOptions {
  double near_optimal = 0.9;  ///< fraction of optimal that counts as near-optimal
  int window = 5;             ///< evaluations averaged at the end of a phase
};

struct MethodSummary {
  std::string method;
  int runs = 0;
  std::vector<double> phase_end, phase_stderr, fraction;
  std::string verdict;
  double loca_regret = std::numeric_limits<double>::quiet_NaN();
  double loca_regret_stderr = std::numeric_limits<double>::quiet_NaN();
};

namespace stats {
inline double mean(std::span<const double> x) {
  if (x.empty()) return std::numeric_limits<double>::quiet_NaN();
  double s = 0.0;
  for (double v : x) s += v;
  return s / static_cast<double>(x.size());
}
/// Standard error of the mean: sample standard deviation / sqrt(n); 0 for n = 1.
inline double standard_error(std::span<const double> x) {
  if (x.size() < 2) return x.empty() ? std::numeric_limits<double>::quiet_NaN() : 0.0;
  const double m = mean(x);
  double ss = 0.0;
  for (double v : x) ss += (v - m) * (v - m);
  return std::sqrt(ss / static_cast<double>(x.size() - 1) / static_cast<double>(x.size()));
}
/// Mean return of the last `window` evaluations of `phase` (1-based) in one run.
inline double phase_end_return(const std::vector<Evaluation>& evals, int phase, int window) {
  std::vector<double> v;
  for (const auto& e : evals)
    if (e.phase == phase) v.push_back(e.mean_return);
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  const std::size_t n = std::min<std::size_t>(v.size(), static_cast<std::size_t>(window));
  return mean(std::span<const double>(v).last(n));
}
/// LoCA regret of one run: Σ over the evaluations of `phase` of (1 − fraction) × interval.
inline double loca_regret(const std::vector<Evaluation>& evals, int phase, std::int64_t interval) {
  double r = 0.0;
  bool any = false;
  for (const auto& e : evals)
    if (e.phase == phase && !std::isnan(e.top_terminal_fraction)) {
      r += (1.0 - e.top_terminal_fraction) * static_cast<double>(interval);
      any = true;
    }
  return any ? r : std::numeric_limits<double>::quiet_NaN();
}
inline std::string verdict(double fraction_phase1, double fraction_phase2, double near_optimal) {
  if (!(fraction_phase1 >= near_optimal)) return "no assessment";
  return fraction_phase2 >= near_optimal ? "adaptive" : "non-adaptive";
}
}  // namespace stats

/// Summary of the runs of one method. `optimal(task)` gives the optimal return of a task.
template <class Optimal>
MethodSummary summarize(const std::string& method, const std::vector<const RunResult*>& runs, const Schedule& schedule,
                        Optimal&& optimal, const SummaryOptions& options = {}) {
  MethodSummary m;
  m.method = method;
  m.runs = static_cast<int>(runs.size());
  const std::size_t phases = schedule.phases.size();
  for (std::size_t p = 0; p < phases; ++p) {
    std::vector<double> per_run;
    for (const RunResult* r : runs)
      per_run.push_back(stats::phase_end_return(r->evaluations, static_cast<int>(p) + 1, options.window));
    m.phase_end.push_back(stats::mean(per_run));
    m.phase_stderr.push_back(stats::standard_error(per_run));
    m.fraction.push_back(m.phase_end.back() / optimal(schedule.phases[p].task));
  }
  m.verdict = phases >= 2 ? stats::verdict(m.fraction[0], m.fraction[1], options.near_optimal) : "no assessment";
  for (std::size_t p = 0; p < phases; ++p)
    if (schedule.phases[p].start == Start::phase3 && schedule.top_terminal_episodes > 0) {
      std::vector<double> per_run;
      for (const RunResult* r : runs)
        per_run.push_back(stats::loca_regret(r->evaluations, static_cast<int>(p) + 1, schedule.eval_interval));
      m.loca_regret = stats::mean(per_run);
      m.loca_regret_stderr = stats::standard_error(per_run);
    }
  return m;
}

// == loca::run_parallel =======================================================================
//
// Runs jobs 0..n-1 on `threads` worker threads (0: one per hardware thread). job(i, steps) returns
// the RunResult of job i and adds its training steps to `steps` as it goes; results come back in
// job order, so the output does not depend on the number of threads. With `progress` set, a
// progress line on that stream is rewritten about four times a second:
//     gridworld: 12/40 runs, 1.3M/8.0M steps, 0.4 s elapsed, ~0.9 s left
// An exception in a job stops the others at their next job and is rethrown here.

struct ProgressOptions {
  std::ostream* stream = nullptr;  ///< where the progress line goes (nullptr: none)
  std::string label = "loca";
  std::int64_t total_steps = 0;    ///< the sum of all jobs' training steps, for the estimate
};

namespace detail {
inline std::string human_count(double x) {
  char buf[32];
  if (x >= 1e9) {
    std::snprintf(buf, sizeof buf, "%.2fG", x / 1e9);
  } else if (x >= 1e6) {
    std::snprintf(buf, sizeof buf, "%.2fM", x / 1e6);
  } else if (x >= 1e3) {
    std::snprintf(buf, sizeof buf, "%.1fk", x / 1e3);
  } else {
    std::snprintf(buf, sizeof buf, "%.0f", x);
  }
  return buf;
}
inline std::string human_seconds(double s) {
  char buf[32];
  if (s < 120) {
    std::snprintf(buf, sizeof buf, "%.1f s", s);
  } else if (s < 7200) {
    std::snprintf(buf, sizeof buf, "%.1f min", s / 60);
  } else {
    std::snprintf(buf, sizeof buf, "%.1f h", s / 3600);
  }
  return buf;
}
}  // namespace detail

inline int default_threads() {
  const unsigned n = std::thread::hardware_concurrency();
  return n == 0 ? 1 : static_cast<int>(n);
}

template <class Job>
std::vector<RunResult> run_parallel(std::size_t jobs, int threads, Job&& job, const ProgressOptions& progress = {}) {
  detail::require(threads >= 0, "run_parallel: threads must not be negative");
  if (threads == 0) threads = default_threads();
  threads = static_cast<int>(std::min<std::size_t>(static_cast<std::size_t>(threads), std::max<std::size_t>(jobs, 1)));
  std::vector<RunResult> results(jobs);
  std::atomic<std::size_t> next{0}, finished{0};
  std::atomic<std::int64_t> steps{0};
  std::atomic<bool> failed{false};
  std::exception_ptr error;
  std::mutex error_mutex;
  auto worker = [&] {
    for (;;) {
      const std::size_t i = next.fetch_add(1);
      if (i >= jobs || failed.load()) return;
      try {
        results[i] = job(i, steps);
      } catch (...) {
        std::lock_guard<std::mutex> lock(error_mutex);
        if (!error) error = std::current_exception();
        failed.store(true);
      }
      finished.fetch_add(1);
    }
  };
  const auto t0 = std::chrono::steady_clock::now();
  auto report = [&](bool last) {
    if (!progress.stream) return;
    const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    const auto done_steps = static_cast<double>(steps.load());
    std::ostringstream line;
    line << '\r' << progress.label << ": " << finished.load() << '/' << jobs << " runs";
    if (progress.total_steps > 0) {
      line << ", " << detail::human_count(done_steps) << '/'
           << detail::human_count(static_cast<double>(progress.total_steps)) << " steps";
    }
    line << ", " << detail::human_seconds(elapsed) << " elapsed";
    if (!last && progress.total_steps > 0 && done_steps > 0) {
      const double left = elapsed * (static_cast<double>(progress.total_steps) - done_steps) / done_steps;
      line << ", ~" << detail::human_seconds(std::max(0.0, left)) << " left";
    }
    line << "     ";
    if (last) line << '\n';
    *progress.stream << line.str() << std::flush;
  };
  std::vector<std::thread> pool;
  for (int t = 0; t < threads; ++t) pool.emplace_back(worker);
  while (finished.load() < jobs && !failed.load()) {
    report(false);
    for (int k = 0; k < 25 && finished.load() < jobs && !failed.load(); ++k)
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  for (auto& t : pool) t.join();
  if (error) std::rethrow_exception(error);
  report(true);
  return results;
}

/// Runs an experiment to the end, adding its training steps to `steps` every few thousand.
template <class Exp>
void run_to_end(Exp& exp, std::atomic<std::int64_t>& steps) {
  constexpr std::int64_t chunk = 4096;
  while (!exp.done()) steps.fetch_add(exp.run(chunk));
}

// == loca::io =================================================================================
//
// CSV (long format, one row per evaluation), a JSON summary and SVG learning curves.
//   CSV header:  method,run,phase,step,return,top_terminal_fraction
//                (top_terminal_fraction is empty where it was not measured)
//   JSON:        {"optimal": {"A": a, "B": b}, "methods": {"mb-1-r": {"phase_end": [...],
//                "stderr": [...], "fraction_of_optimal": [...], "verdict": "...", ...}, ...}, ...}
//   SVG:         mean and a standard-error band per method, phase boundaries, the optimal return
//                of each phase as a dashed line, axis labels and a legend.
// Numbers are written in the shortest form that reads back to the same double.

namespace io {

inline std::string number(double x) {
  if (std::isnan(x)) return "nan";
  if (std::isinf(x)) return x > 0 ? "inf" : "-inf";
  char buf[64];
  const auto r = std::to_chars(buf, buf + sizeof buf, x);
  return std::string(buf, r.ptr);
}
inline std::string json_number(double x) { return std::isfinite(x) ? number(x) : "null"; }
inline std::string json_string(std::string_view s) {
  std::string out = "\"";
  for (char c : s) {
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\n': out += "\\n"; break;
      case '\t': out += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20) {
          char buf[8];
          std::snprintf(buf, sizeof buf, "\\u%04x", static_cast<unsigned>(static_cast<unsigned char>(c)));
          out += buf;
        } else {
          out += c;
        }
    }
  }
  return out + "\"";
}
inline std::string json_array(std::span<const double> v) {
  std::string out = "[";
  for (std::size_t i = 0; i < v.size(); ++i) out += (i ? ", " : "") + json_number(v[i]);
  return out + "]";
}
inline std::string xml_escape(std::string_view s) {
  std::string out;
  for (char c : s) {
    switch (c) {
      case '&': out += "&amp;"; break;
      case '<': out += "&lt;"; break;
      case '>': out += "&gt;"; break;
      case '"': out += "&quot;"; break;
      default: out += c;
    }
  }
  return out;
}

inline constexpr std::string_view csv_header = "method,run,phase,step,return,top_terminal_fraction";

/// One CSV row per evaluation of every run, after the header line.
inline void write_csv(std::ostream& os, const std::vector<RunResult>& runs) {
  os << csv_header << '\n';
  for (const auto& r : runs)
    for (const auto& e : r.evaluations) {
      os << r.method << ',' << r.run << ',' << e.phase << ',' << e.step << ',' << number(e.mean_return) << ',';
      if (!std::isnan(e.top_terminal_fraction)) os << number(e.top_terminal_fraction);
      os << '\n';
    }
}

/// A learning curve: mean and standard error over runs at each evaluation step.
struct Curve {
  std::string name;
  std::vector<double> x, mean, stderr_of_mean;
};

/// The learning curve of `method` over the runs in `runs` (runs of one method share their
/// evaluation steps).
inline Curve learning_curve(const std::string& method, const std::vector<RunResult>& runs) {
  Curve c;
  c.name = method;
  std::vector<const RunResult*> mine;
  for (const auto& r : runs)
    if (r.method == method) mine.push_back(&r);
  if (mine.empty()) return c;
  const std::size_t n = mine.front()->evaluations.size();
  std::vector<double> v;
  for (std::size_t i = 0; i < n; ++i) {
    v.clear();
    for (const RunResult* r : mine)
      if (i < r->evaluations.size()) v.push_back(r->evaluations[i].mean_return);
    c.x.push_back(static_cast<double>(mine.front()->evaluations[i].step));
    c.mean.push_back(stats::mean(v));
    c.stderr_of_mean.push_back(stats::standard_error(v));
  }
  return c;
}

struct Plot {
  std::string title;
  std::string x_label = "training steps";
  std::string y_label = "average discounted return";
  std::vector<Curve> curves;
  std::vector<double> phase_boundaries;  ///< x of the start of phases 2, 3, ...
  struct Level {
    double x0, x1, y;
    std::string label;
  };
  std::vector<Level> levels;  ///< dashed horizontal lines (the optimal return of each phase)
  int width = 960, height = 540;
};

namespace detail_svg {
inline std::vector<double> nice_ticks(double lo, double hi, int target = 6) {
  std::vector<double> ticks;
  if (!(hi > lo)) return {lo};
  const double raw = (hi - lo) / target, mag = std::pow(10.0, std::floor(std::log10(raw)));
  const double norm = raw / mag;
  const double step = (norm < 1.5 ? 1 : norm < 3 ? 2 : norm < 7 ? 5 : 10) * mag;
  for (double t = std::ceil(lo / step - 1e-9) * step; t <= hi + step * 1e-9; t += step)
    ticks.push_back(std::abs(t) < step * 1e-9 ? 0.0 : t);
  return ticks;
}
inline std::string tick_label(double v) {
  char buf[32];
  const double a = std::abs(v);
  if (a >= 1e6 && std::fmod(a, 1e5) == 0) {
    std::snprintf(buf, sizeof buf, "%gM", v / 1e6);
  } else if (a >= 1e3 && std::fmod(a, 100) == 0) {
    std::snprintf(buf, sizeof buf, "%gk", v / 1e3);
  } else {
    std::snprintf(buf, sizeof buf, "%g", v);
  }
  return buf;
}
inline constexpr std::array<const char*, 10> palette = {"#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd",
                                                       "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"};
}  // namespace detail_svg

inline void write_svg(std::ostream& os, const Plot& plot) {
  using detail_svg::nice_ticks;
  using detail_svg::tick_label;
  const double W = plot.width, H = plot.height, left = 80, right = 190, top = 48, bottom = 64;
  const double pw = W - left - right, ph = H - top - bottom;
  double x0 = std::numeric_limits<double>::infinity(), x1 = -x0, y0 = x0, y1 = -x0;
  for (const auto& c : plot.curves)
    for (std::size_t i = 0; i < c.x.size(); ++i) {
      const double s = std::isfinite(c.stderr_of_mean[i]) ? c.stderr_of_mean[i] : 0.0;
      if (!std::isfinite(c.mean[i])) continue;
      x0 = std::min(x0, c.x[i]);
      x1 = std::max(x1, c.x[i]);
      y0 = std::min(y0, c.mean[i] - s);
      y1 = std::max(y1, c.mean[i] + s);
    }
  for (const auto& l : plot.levels) {
    y0 = std::min(y0, l.y);
    y1 = std::max(y1, l.y);
  }
  if (!std::isfinite(x0)) x0 = 0, x1 = 1, y0 = 0, y1 = 1;
  if (x1 <= x0) x1 = x0 + 1;
  y0 = std::min(y0, 0.0);
  if (y1 <= y0) y1 = y0 + 1;
  y1 += 0.05 * (y1 - y0);
  auto X = [&](double x) { return left + (x - x0) / (x1 - x0) * pw; };
  auto Y = [&](double y) { return top + (1 - (y - y0) / (y1 - y0)) * ph; };
  auto f = [](double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.2f", v);
    return std::string(buf);
  };
  os << "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n"
     << "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"" << W << "\" height=\"" << H << "\" viewBox=\"0 0 " << W
     << ' ' << H << "\" font-family=\"Helvetica, Arial, sans-serif\" font-size=\"13\">\n"
     << "<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n";
  if (!plot.title.empty())
    os << "<text x=\"" << f(left + pw / 2) << "\" y=\"26\" text-anchor=\"middle\" font-size=\"16\">"
       << xml_escape(plot.title) << "</text>\n";
  // grid and ticks
  for (double t : nice_ticks(y0, y1)) {
    os << "<line x1=\"" << f(left) << "\" x2=\"" << f(left + pw) << "\" y1=\"" << f(Y(t)) << "\" y2=\"" << f(Y(t))
       << "\" stroke=\"#e6e6e6\"/>\n"
       << "<text x=\"" << f(left - 6) << "\" y=\"" << f(Y(t) + 4) << "\" text-anchor=\"end\">" << tick_label(t)
       << "</text>\n";
  }
  for (double t : nice_ticks(x0, x1, 8))
    os << "<line x1=\"" << f(X(t)) << "\" x2=\"" << f(X(t)) << "\" y1=\"" << f(top + ph) << "\" y2=\""
       << f(top + ph + 5) << "\" stroke=\"black\"/>\n"
       << "<text x=\"" << f(X(t)) << "\" y=\"" << f(top + ph + 20) << "\" text-anchor=\"middle\">" << tick_label(t)
       << "</text>\n";
  // phase boundaries
  for (std::size_t i = 0; i < plot.phase_boundaries.size(); ++i) {
    const double x = X(plot.phase_boundaries[i]);
    os << "<line x1=\"" << f(x) << "\" x2=\"" << f(x) << "\" y1=\"" << f(top) << "\" y2=\"" << f(top + ph)
       << "\" stroke=\"#555\" stroke-dasharray=\"2,3\"/>\n";
  }
  {
    std::vector<double> starts{x0};
    for (double b : plot.phase_boundaries) starts.push_back(b);
    starts.push_back(x1);
    if (!plot.phase_boundaries.empty())
      for (std::size_t i = 0; i + 1 < starts.size(); ++i)
        os << "<text x=\"" << f((X(starts[i]) + X(starts[i + 1])) / 2) << "\" y=\"" << f(top - 6)
           << "\" text-anchor=\"middle\" fill=\"#555\">phase " << i + 1 << "</text>\n";
  }
  // optimal levels
  for (const auto& l : plot.levels)
    os << "<line x1=\"" << f(X(l.x0)) << "\" x2=\"" << f(X(l.x1)) << "\" y1=\"" << f(Y(l.y)) << "\" y2=\""
       << f(Y(l.y)) << "\" stroke=\"black\" stroke-width=\"1.2\" stroke-dasharray=\"6,4\"><title>"
       << xml_escape(l.label) << "</title></line>\n";
  // curves: band then line
  for (std::size_t k = 0; k < plot.curves.size(); ++k) {
    const auto& c = plot.curves[k];
    const char* colour = detail_svg::palette[k % detail_svg::palette.size()];
    std::string upper, lower, line;
    for (std::size_t i = 0; i < c.x.size(); ++i) {
      if (!std::isfinite(c.mean[i])) continue;
      const double s = std::isfinite(c.stderr_of_mean[i]) ? c.stderr_of_mean[i] : 0.0;
      upper += f(X(c.x[i])) + "," + f(Y(c.mean[i] + s)) + " ";
      line += f(X(c.x[i])) + "," + f(Y(c.mean[i])) + " ";
    }
    for (std::size_t i = c.x.size(); i-- > 0;) {
      if (!std::isfinite(c.mean[i])) continue;
      const double s = std::isfinite(c.stderr_of_mean[i]) ? c.stderr_of_mean[i] : 0.0;
      lower += f(X(c.x[i])) + "," + f(Y(c.mean[i] - s)) + " ";
    }
    os << "<polygon points=\"" << upper << lower << "\" fill=\"" << colour << "\" fill-opacity=\"0.22\" stroke=\"none\"/>\n"
       << "<polyline points=\"" << line << "\" fill=\"none\" stroke=\"" << colour << "\" stroke-width=\"1.6\"/>\n";
  }
  // frame and labels
  os << "<rect x=\"" << f(left) << "\" y=\"" << f(top) << "\" width=\"" << f(pw) << "\" height=\"" << f(ph)
     << "\" fill=\"none\" stroke=\"black\"/>\n"
     << "<text x=\"" << f(left + pw / 2) << "\" y=\"" << f(H - 18) << "\" text-anchor=\"middle\">"
     << xml_escape(plot.x_label) << "</text>\n"
     << "<text transform=\"translate(22," << f(top + ph / 2) << ") rotate(-90)\" text-anchor=\"middle\">"
     << xml_escape(plot.y_label) << "</text>\n";
  // legend
  const double lx = left + pw + 18;
  double ly = top + 10;
  for (std::size_t k = 0; k < plot.curves.size(); ++k, ly += 22) {
    const char* colour = detail_svg::palette[k % detail_svg::palette.size()];
    os << "<rect x=\"" << f(lx) << "\" y=\"" << f(ly - 9) << "\" width=\"22\" height=\"12\" fill=\"" << colour
       << "\" fill-opacity=\"0.22\"/>\n"
       << "<line x1=\"" << f(lx) << "\" x2=\"" << f(lx + 22) << "\" y1=\"" << f(ly - 3) << "\" y2=\"" << f(ly - 3)
       << "\" stroke=\"" << colour << "\" stroke-width=\"1.6\"/>\n"
       << "<text x=\"" << f(lx + 30) << "\" y=\"" << f(ly + 1) << "\">" << xml_escape(plot.curves[k].name)
       << "</text>\n";
  }
  if (!plot.levels.empty())
    os << "<line x1=\"" << f(lx) << "\" x2=\"" << f(lx + 22) << "\" y1=\"" << f(ly - 3) << "\" y2=\"" << f(ly - 3)
       << "\" stroke=\"black\" stroke-width=\"1.2\" stroke-dasharray=\"6,4\"/>\n"
       << "<text x=\"" << f(lx + 30) << "\" y=\"" << f(ly + 1) << "\">optimal</text>\n";
  os << "<text x=\"" << f(lx) << "\" y=\"" << f(top + ph) << "\" fill=\"#777\" font-size=\"11\">band: ±1 standard error</text>\n";
  os << "</svg>\n";
}

}  // namespace io

// == loca::study ==============================================================================
//
// A study is several methods x R runs of one domain under one schedule: the unit that the
// `loca` driver runs, summarises and writes out. StudyResult is domain-independent.

struct StudyResult {
  std::string domain;                        ///< "gridworld", ...
  Schedule schedule;
  std::vector<std::string> methods;
  std::vector<RunResult> runs;               ///< method-major, then run index
  std::vector<MethodSummary> summaries;      ///< one per method, in `methods` order
  double optimal_a = 0.0, optimal_b = 0.0;   ///< optimal evaluation return of task A and B
  SummaryOptions summary_options;
  std::vector<std::pair<std::string, std::string>> settings;  ///< name, value (JSON-ready text)
  double seconds = 0.0;                      ///< wall time of all runs
  double optimal(Task t) const { return t == Task::A ? optimal_a : optimal_b; }
};

namespace detail {
inline void summarize_study(StudyResult& result) {
  result.summaries.clear();
  for (const auto& m : result.methods) {
    std::vector<const RunResult*> mine;
    for (const auto& r : result.runs)
      if (r.method == m) mine.push_back(&r);
    result.summaries.push_back(summarize(
        m, mine, result.schedule, [&](Task t) { return result.optimal(t); }, result.summary_options));
  }
}
}  // namespace detail

namespace io {

/// The JSON summary: optimal returns, per-method phase-end means, standard errors, fractions of
/// optimal, verdict and LoCA regret, plus the study's settings.
inline void write_summary_json(std::ostream& os, const StudyResult& s) {
  os << "{\n  \"loca_version\": " << json_string(LOCA_VERSION_STRING) << ",\n  \"domain\": " << json_string(s.domain)
     << ",\n  \"settings\": {";
  for (std::size_t i = 0; i < s.settings.size(); ++i)
    os << (i ? ", " : "") << json_string(s.settings[i].first) << ": " << s.settings[i].second;
  os << "},\n  \"schedule\": {\"phase_steps\": [";
  for (std::size_t i = 0; i < s.schedule.phases.size(); ++i) os << (i ? ", " : "") << s.schedule.phases[i].steps;
  os << "], \"phase_tasks\": [";
  for (std::size_t i = 0; i < s.schedule.phases.size(); ++i)
    os << (i ? ", " : "") << json_string(to_string(s.schedule.phases[i].task));
  os << "], \"eval_interval\": " << s.schedule.eval_interval << ", \"eval_episodes\": " << s.schedule.eval_episodes
     << ", \"top_terminal_episodes\": " << s.schedule.top_terminal_episodes << "},\n"
     << "  \"near_optimal\": " << json_number(s.summary_options.near_optimal)
     << ", \"window\": " << s.summary_options.window << ",\n"
     << "  \"optimal\": {\"A\": " << json_number(s.optimal_a) << ", \"B\": " << json_number(s.optimal_b) << "},\n"
     << "  \"seconds\": " << json_number(s.seconds) << ",\n  \"methods\": {";
  for (std::size_t i = 0; i < s.summaries.size(); ++i) {
    const auto& m = s.summaries[i];
    os << (i ? "," : "") << "\n    " << json_string(m.method) << ": {\"runs\": " << m.runs
       << ", \"phase_end\": " << json_array(m.phase_end) << ", \"stderr\": " << json_array(m.phase_stderr)
       << ", \"fraction_of_optimal\": " << json_array(m.fraction) << ", \"verdict\": " << json_string(m.verdict)
       << ", \"loca_regret\": " << json_number(m.loca_regret)
       << ", \"loca_regret_stderr\": " << json_number(m.loca_regret_stderr) << "}";
  }
  os << "\n  }\n}\n";
}

/// Learning curves of every method with phase boundaries and optimal returns.
inline Plot study_plot(const StudyResult& s, const std::string& title) {
  Plot p;
  p.title = title;
  for (const auto& m : s.methods) p.curves.push_back(learning_curve(m, s.runs));
  std::int64_t begin = 0;
  for (std::size_t i = 0; i < s.schedule.phases.size(); ++i) {
    const std::int64_t end = s.schedule.phase_end(i);
    if (i > 0) p.phase_boundaries.push_back(static_cast<double>(begin));
    const Task t = s.schedule.phases[i].task;
    p.levels.push_back({static_cast<double>(begin), static_cast<double>(end), s.optimal(t),
                        std::string("optimal return, task ") + to_string(t)});
    begin = end;
  }
  return p;
}

/// The table printed at the end of a study: per method and phase the mean of the last `window`
/// evaluations ± standard error over runs, as a fraction of optimal, and the verdict.
inline void write_table(std::ostream& os, const StudyResult& s) {
  const std::size_t phases = s.schedule.phases.size();
  std::size_t width = 6;
  for (const auto& m : s.methods) width = std::max(width, m.size());
  bool regret = false;
  for (const auto& m : s.summaries) regret = regret || std::isfinite(m.loca_regret);
  std::ostringstream head;
  head << std::left << std::setw(static_cast<int>(width) + 2) << "method";
  for (std::size_t p = 0; p < phases; ++p)
    head << std::setw(18) << ("phase " + std::to_string(p + 1) + " (" + to_string(s.schedule.phases[p].task) + ")");
  head << std::setw(15) << "verdict";
  if (regret) head << "LoCA regret";
  os << "fraction of optimal, mean of the last " << s.summary_options.window
     << " evaluations of each phase ± standard error over runs\n"
     << head.str() << '\n';
  for (const auto& m : s.summaries) {
    std::ostringstream row;
    row << std::left << std::setw(static_cast<int>(width) + 2) << m.method;
    for (std::size_t p = 0; p < phases; ++p) {
      char cell[48];
      const double opt = s.optimal(s.schedule.phases[p].task);
      std::snprintf(cell, sizeof cell, "%.3f ± %.3f", m.fraction[p], m.phase_stderr[p] / opt);
      row << cell << std::string(18 - std::min<std::size_t>(16, std::strlen(cell) - 1), ' ');
    }
    row << std::setw(15) << m.verdict;
    if (regret && std::isfinite(m.loca_regret)) {
      char cell[48];
      std::snprintf(cell, sizeof cell, "%.0f ± %.0f", m.loca_regret, m.loca_regret_stderr);
      row << cell;
    }
    os << row.str() << '\n';
  }
}


}  // namespace io

// == loca::gridworld_study ====================================================================
//
// The Figure-2 reproduction (SPEC Section 2): mb-1-r, mb-1-c, mb-2-r and Sarsa(λ) on
// GridWorldLoCA, R runs each, under gridworld_schedule(). Run r of every method uses the streams
// of (seed, r).

inline const std::vector<std::string>& gridworld_methods() {
  static const std::vector<std::string> names{"mb-1-r", "mb-1-c", "mb-2-r", "sarsa-lambda"};
  return names;
}

struct GridworldStudy {
  std::vector<std::string> methods = gridworld_methods();
  int runs = 10;
  std::uint64_t seed = 1;
  int threads = 0;  ///< 0: one per hardware thread
  double stochasticity = GridWorldDefaults::stochasticity;
  TabularModelParams model;  ///< mb-1-r, mb-1-c, mb-2-r
  SarsaParams sarsa;
  Schedule schedule = gridworld_schedule();
  SummaryOptions summary;
};

namespace detail {
template <class Ag>
RunResult gridworld_run(const GridworldStudy& st, Ag agent, const std::string& method, int run,
                        std::atomic<std::int64_t>& steps) {
  const auto t0 = std::chrono::steady_clock::now();
  Experiment exp(GridWorldLoCA(st.stochasticity), std::move(agent), st.schedule, st.seed,
                 static_cast<std::uint64_t>(run));
  run_to_end(exp, steps);
  RunResult r;
  r.method = method;
  r.run = run;
  r.evaluations = exp.evaluations();
  r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return r;
}
}  // namespace detail

/// Runs one gridworld method for run index `run`.
inline RunResult run_gridworld_method(const GridworldStudy& st, const std::string& method, int run,
                                      std::atomic<std::int64_t>& steps) {
  const GridWorldLoCA env(st.stochasticity);
  const int n = env.num_states(), m = env.num_actions();
  const double g = env.discount();
  if (method == "mb-1-r") return detail::gridworld_run(st, MB1R(n, m, g, st.model), method, run, steps);
  if (method == "mb-1-c") return detail::gridworld_run(st, MB1C(n, m, g, st.model), method, run, steps);
  if (method == "mb-2-r") return detail::gridworld_run(st, MB2R(n, m, g, st.model), method, run, steps);
  if (method == "sarsa-lambda") return detail::gridworld_run(st, SarsaLambda(n, m, g, st.sarsa), method, run, steps);
  throw Error("unknown gridworld method '" + method + "' (allowed: mb-1-r, mb-1-c, mb-2-r, sarsa-lambda)");
}

inline StudyResult run_gridworld_study(const GridworldStudy& st, std::ostream* progress = nullptr) {
  detail::require(st.runs >= 1, "GridworldStudy: runs must be at least 1");
  detail::require(!st.methods.empty(), "GridworldStudy: no methods");
  for (const auto& m : st.methods)
    detail::require(std::find(gridworld_methods().begin(), gridworld_methods().end(), m) != gridworld_methods().end(),
                    "unknown gridworld method '" + m + "' (allowed: mb-1-r, mb-1-c, mb-2-r, sarsa-lambda)");
  st.schedule.validate();
  st.model.validate();
  st.sarsa.validate();
  StudyResult result;
  result.domain = "gridworld";
  result.schedule = st.schedule;
  result.methods = st.methods;
  result.summary_options = st.summary;
  const GridWorldLoCA env(st.stochasticity);
  result.optimal_a = optimal_return(env, Task::A);
  result.optimal_b = optimal_return(env, Task::B);
  result.settings = {{"runs", std::to_string(st.runs)},
                     {"seed", std::to_string(st.seed)},
                     {"stochasticity", io::json_number(st.stochasticity)},
                     {"discount", io::json_number(env.discount())},
                     {"model_alpha", io::json_number(st.model.alpha)},
                     {"model_epsilon", io::json_number(st.model.epsilon)},
                     {"model_initial_value", io::json_number(st.model.initial_value)},
                     {"sarsa_alpha", io::json_number(st.sarsa.alpha)},
                     {"sarsa_lambda", io::json_number(st.sarsa.lambda)},
                     {"sarsa_epsilon", io::json_number(st.sarsa.epsilon)},
                     {"sarsa_trace", io::json_string(to_string(st.sarsa.trace))}};
  const std::size_t jobs = st.methods.size() * static_cast<std::size_t>(st.runs);
  ProgressOptions po;
  po.stream = progress;
  po.label = "gridworld";
  po.total_steps = static_cast<std::int64_t>(jobs) * st.schedule.total_steps();
  const auto t0 = std::chrono::steady_clock::now();
  result.runs = run_parallel(
      jobs, st.threads,
      [&](std::size_t i, std::atomic<std::int64_t>& steps) {
        return run_gridworld_method(st, st.methods[i / static_cast<std::size_t>(st.runs)],
                                    static_cast<int>(i % static_cast<std::size_t>(st.runs)), steps);
      },
      po);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  detail::summarize_study(result);
  return result;
}


// == loca::io heatmaps ========================================================================
//
// SVG heatmaps over a 2-D state box (the paper's Figures C.4–C.7): a grid of cells coloured by a
// value (viridis, with a colour bar) or by a category (the greedy action, with a legend), overlay
// shapes (terminals, zones), an optional vector field and trajectories.

namespace io {

struct Heatmap {
  std::string title, x_label = "position", y_label = "velocity", value_label = "value";
  double x0 = 0, x1 = 1, y0 = 0, y1 = 1;
  int nx = 0, ny = 0;
  std::vector<double> values;               ///< ny rows of nx cells, row 0 at y0 (bottom)
  std::vector<std::string> categories;      ///< non-empty: values are category indices
  struct Arrow {
    double x, y, dx, dy;                    ///< in data units
  };
  std::vector<Arrow> arrows;
  std::vector<std::pair<double, double>> trajectory;
  struct Shape {
    enum Kind { ellipse, rect, segment } kind;
    double a, b, c, d;                      ///< ellipse: cx, cy, rx, ry; rect and segment: x0, y0, x1, y1
    std::string label;
    bool dashed = false;
  };
  std::vector<Shape> shapes;
};

namespace detail_svg {
inline std::string viridis(double t) {
  static constexpr double anchors[5][3] = {{68, 1, 84}, {59, 82, 139}, {33, 145, 140}, {94, 201, 98}, {253, 231, 37}};
  t = std::clamp(std::isfinite(t) ? t : 0.0, 0.0, 1.0) * 4.0;
  const int i = std::min(3, static_cast<int>(t));
  const double f = t - i;
  char buf[16];
  std::snprintf(buf, sizeof buf, "#%02x%02x%02x", static_cast<int>(anchors[i][0] + f * (anchors[i + 1][0] - anchors[i][0])),
                static_cast<int>(anchors[i][1] + f * (anchors[i + 1][1] - anchors[i][1])),
                static_cast<int>(anchors[i][2] + f * (anchors[i + 1][2] - anchors[i][2])));
  return buf;
}
inline constexpr std::array<const char*, 6> category_colours = {"#4c72b0", "#c8c8c8", "#dd8452", "#55a868", "#8172b3", "#937860"};
}  // namespace detail_svg

inline void write_heatmap_svg(std::ostream& os, const Heatmap& h) {
  const double W = 640, H = 520, left = 78, top = 44, pw = 430, ph = 400;
  auto X = [&](double x) { return left + (x - h.x0) / (h.x1 - h.x0) * pw; };
  auto Y = [&](double y) { return top + (1 - (y - h.y0) / (h.y1 - h.y0)) * ph; };
  auto f = [](double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.2f", v);
    return std::string(buf);
  };
  double lo = std::numeric_limits<double>::infinity(), hi = -lo;
  for (double v : h.values)
    if (std::isfinite(v)) lo = std::min(lo, v), hi = std::max(hi, v);
  if (!std::isfinite(lo)) lo = 0, hi = 1;
  if (hi <= lo) hi = lo + 1e-9;
  const bool cat = !h.categories.empty();
  os << "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"" << W
     << "\" height=\"" << H << "\" viewBox=\"0 0 " << W << ' ' << H
     << "\" font-family=\"Helvetica, Arial, sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
     << "<text x=\"" << f(left + pw / 2) << "\" y=\"24\" text-anchor=\"middle\" font-size=\"14\">" << xml_escape(h.title)
     << "</text>\n<g shape-rendering=\"crispEdges\">\n";
  const double cw = pw / h.nx, ch = ph / h.ny;
  for (int r = 0; r < h.ny; ++r)
    for (int c = 0; c < h.nx; ++c) {
      const double v = h.values[static_cast<std::size_t>(r) * static_cast<std::size_t>(h.nx) + static_cast<std::size_t>(c)];
      const std::string colour =
          cat ? detail_svg::category_colours[static_cast<std::size_t>(std::clamp(static_cast<int>(v), 0, 5))]
              : detail_svg::viridis((v - lo) / (hi - lo));
      os << "<rect x=\"" << f(left + c * cw) << "\" y=\"" << f(top + (h.ny - 1 - r) * ch) << "\" width=\"" << f(cw + 0.3)
         << "\" height=\"" << f(ch + 0.3) << "\" fill=\"" << colour << "\"/>\n";
    }
  os << "</g>\n";
  for (const auto& s : h.shapes) {
    const std::string dash = s.dashed ? " stroke-dasharray=\"5,3\"" : "";
    if (s.kind == Heatmap::Shape::ellipse) {
      os << "<ellipse cx=\"" << f(X(s.a)) << "\" cy=\"" << f(Y(s.b)) << "\" rx=\"" << f(s.c / (h.x1 - h.x0) * pw)
         << "\" ry=\"" << f(s.d / (h.y1 - h.y0) * ph) << "\" fill=\"none\" stroke=\"#00e000\" stroke-width=\"2\"" << dash
         << "/>\n<text x=\"" << f(X(s.a)) << "\" y=\"" << f(Y(s.b) + 4) << "\" text-anchor=\"middle\" fill=\"white\">"
         << xml_escape(s.label) << "</text>\n";
    } else if (s.kind == Heatmap::Shape::rect) {
      os << "<rect x=\"" << f(X(s.a)) << "\" y=\"" << f(Y(s.d)) << "\" width=\"" << f(X(s.c) - X(s.a)) << "\" height=\""
         << f(Y(s.b) - Y(s.d)) << "\" fill=\"none\" stroke=\"white\" stroke-width=\"1.5\"" << dash << "/>\n"
         << "<text x=\"" << f((X(s.a) + X(s.c)) / 2) << "\" y=\"" << f(Y(s.d) + 14) << "\" text-anchor=\"middle\" fill=\"white\">"
         << xml_escape(s.label) << "</text>\n";
    } else {
      os << "<line x1=\"" << f(X(s.a)) << "\" y1=\"" << f(Y(s.b)) << "\" x2=\"" << f(X(s.c)) << "\" y2=\"" << f(Y(s.d))
         << "\" stroke=\"#00e000\" stroke-width=\"4\"" << dash << "/>\n<text x=\"" << f(X(s.c) - 4) << "\" y=\""
         << f((Y(s.b) + Y(s.d)) / 2) << "\" text-anchor=\"end\" fill=\"white\">" << xml_escape(s.label) << "</text>\n";
    }
  }
  for (const auto& a : h.arrows) {
    const double x = X(a.x), y = Y(a.y), ex = X(a.x + a.dx), ey = Y(a.y + a.dy);
    const double ang = std::atan2(ey - y, ex - x), len = std::hypot(ex - x, ey - y);
    if (len < 0.5) continue;
    os << "<line x1=\"" << f(x) << "\" y1=\"" << f(y) << "\" x2=\"" << f(ex) << "\" y2=\"" << f(ey)
       << "\" stroke=\"black\" stroke-width=\"0.8\"/><path d=\"M" << f(ex) << ',' << f(ey) << " L" << f(ex - 4 * std::cos(ang - 0.45))
       << ',' << f(ey - 4 * std::sin(ang - 0.45)) << " L" << f(ex - 4 * std::cos(ang + 0.45)) << ','
       << f(ey - 4 * std::sin(ang + 0.45)) << " Z\" fill=\"black\"/>\n";
  }
  if (!h.trajectory.empty()) {
    os << "<polyline fill=\"none\" stroke=\"#ff2020\" stroke-width=\"2\" points=\"";
    for (const auto& [x, y] : h.trajectory) os << f(X(x)) << ',' << f(Y(y)) << ' ';
    os << "\"/>\n<circle cx=\"" << f(X(h.trajectory.front().first)) << "\" cy=\"" << f(Y(h.trajectory.front().second))
       << "\" r=\"4\" fill=\"#ff2020\"/>\n";
  }
  os << "<rect x=\"" << f(left) << "\" y=\"" << f(top) << "\" width=\"" << f(pw) << "\" height=\"" << f(ph)
     << "\" fill=\"none\" stroke=\"black\"/>\n";
  for (double t : detail_svg::nice_ticks(h.x0, h.x1, 6))
    os << "<text x=\"" << f(X(t)) << "\" y=\"" << f(top + ph + 16) << "\" text-anchor=\"middle\">" << t << "</text>\n";
  for (double t : detail_svg::nice_ticks(h.y0, h.y1, 6))
    os << "<text x=\"" << f(left - 5) << "\" y=\"" << f(Y(t) + 4) << "\" text-anchor=\"end\">" << t << "</text>\n";
  os << "<text x=\"" << f(left + pw / 2) << "\" y=\"" << f(top + ph + 36) << "\" text-anchor=\"middle\">"
     << xml_escape(h.x_label) << "</text>\n<text transform=\"translate(18," << f(top + ph / 2)
     << ") rotate(-90)\" text-anchor=\"middle\">" << xml_escape(h.y_label) << "</text>\n";
  const double bx = left + pw + 30;
  if (cat) {
    for (std::size_t i = 0; i < h.categories.size(); ++i)
      os << "<rect x=\"" << f(bx) << "\" y=\"" << f(top + 22 * i) << "\" width=\"16\" height=\"16\" fill=\""
         << detail_svg::category_colours[i % 6] << "\"/><text x=\"" << f(bx + 22) << "\" y=\"" << f(top + 22 * i + 13)
         << "\">" << xml_escape(h.categories[i]) << "</text>\n";
  } else {
    const int steps = 40;
    for (int i = 0; i < steps; ++i)
      os << "<rect x=\"" << f(bx) << "\" y=\"" << f(top + ph * (steps - 1 - i) / steps) << "\" width=\"18\" height=\""
         << f(ph / steps + 0.5) << "\" fill=\"" << detail_svg::viridis((i + 0.5) / steps) << "\"/>\n";
    os << "<rect x=\"" << f(bx) << "\" y=\"" << f(top) << "\" width=\"18\" height=\"" << f(ph)
       << "\" fill=\"none\" stroke=\"black\"/>\n";
    for (int i = 0; i <= 4; ++i) {
      char buf[32];
      std::snprintf(buf, sizeof buf, "%.3g", lo + (hi - lo) * i / 4.0);
      os << "<text x=\"" << f(bx + 24) << "\" y=\"" << f(top + ph * (1 - i / 4.0) + 4) << "\">" << buf << "</text>\n";
    }
    os << "<text transform=\"translate(" << f(bx + 80) << ',' << f(top + ph / 2) << ") rotate(-90)\" text-anchor=\"middle\">"
       << xml_escape(h.value_label) << "</text>\n";
  }
  os << "</svg>\n";
}

}  // namespace io

// == loca::mountaincar_study ==================================================================
//
// The Figure-4 reproduction (SPEC Section 3): linear Sarsa(λ), linear Dyna and adaptive linear
// Dyna on MountainCarLoCA, R runs each, two phases of 2,000,000 steps, 10 evaluation episodes
// every 10,000 steps. Every method uses the paper's best settings for the stochasticity (Table
// C.3) unless overridden. Beside the optimal return from dynamic programming, the study computes
// the paper's baseline: the best greedy return of Sarsa(λ) trained long on each task from the
// whole state space.

inline const std::vector<std::string>& mountaincar_methods() {
  static const std::vector<std::string> names{"sarsa-lambda", "linear-dyna", "adaptive-linear-dyna"};
  return names;
}
/// Every method the driver knows (linear-dyna-random: random one-hot search control).
inline const std::vector<std::string>& mountaincar_all_methods() {
  static const std::vector<std::string> names{"sarsa-lambda", "linear-dyna", "adaptive-linear-dyna", "linear-dyna-random"};
  return names;
}

/// SPEC Section 3: phases of 2,000,000 steps, evaluation every 10,000 steps with 10 episodes.
inline Schedule mountaincar_schedule(std::int64_t phase_steps = 2000000) {
  Schedule s;
  s.phases = loca_phases(phase_steps, phase_steps, 0);
  s.eval_interval = 10000;
  s.eval_episodes = 10;
  s.top_terminal_episodes = 0;
  return s;
}

/// The settings of one linear method (the union of what the three methods use).
struct LinearSettings {
  int tilings = 5, tiles = 14;
  double alpha = 0.05, beta = 0.01, epsilon = 0.5, lambda = 0.5;
  Trace trace = Trace::dutch;
  std::size_t buffer = 4000000;
};

/// The paper's best settings for `method` at stochasticity p (Table C.3); p other than 0, 0.3 and
/// 0.5 takes the nearest of those. Choice: linear Dyna's model step size β, which Table C.3 does
/// not give, is adaptive linear Dyna's 0.01.
inline LinearSettings mountaincar_best_settings(const std::string& method, double p) {
  const int col = p < 0.15 ? 0 : p < 0.4 ? 1 : 2;
  LinearSettings s;
  if (method == "sarsa-lambda") {
    s.tilings = 10, s.tiles = 10, s.epsilon = 0.1;
    s.alpha = std::array{0.1, 0.05, 0.05}[static_cast<std::size_t>(col)];
    s.lambda = std::array{0.5, 0.5, 0.9}[static_cast<std::size_t>(col)];
  } else if (method == "linear-dyna" || method == "linear-dyna-random") {
    s.tilings = 5, s.tiles = 14, s.epsilon = 0.5, s.alpha = 0.5, s.beta = 0.01;
  } else {
    s.tilings = 5, s.tiles = 14, s.beta = 0.01, s.buffer = 4000000;
    s.epsilon = std::array{0.5, 1.0, 1.0}[static_cast<std::size_t>(col)];
    s.alpha = std::array{0.05, 0.05, 0.1}[static_cast<std::size_t>(col)];
  }
  return s;
}

/// The tilings x tiles configurations compiled into the driver.
inline bool mountaincar_coder_supported(int tilings, int tiles) {
  return (tilings == 3 && tiles == 18) || (tilings == 5 && tiles == 14) || (tilings == 10 && tiles == 10);
}

struct MountainCarStudy {
  std::vector<std::string> methods = mountaincar_methods();
  double stochasticity = 0.0;
  int runs = 10;
  std::uint64_t seed = 1;
  int threads = 0;
  Schedule schedule = mountaincar_schedule();
  EvalRegion eval_region = EvalRegion::paper;
  std::map<std::string, LinearSettings> settings;  ///< per method; missing: the paper's best
  SummaryOptions summary;
  std::int64_t sarsa_baseline_steps = 2000000;     ///< per task; 0: no Sarsa baseline
  int optimal_grid = 1001;                         ///< nodes per side of the DP grid
  std::string heatmap_dir;                         ///< non-empty: heatmaps of run 0 at each phase end
  LinearSettings settings_of(const std::string& method) const {
    const auto it = settings.find(method);
    return it != settings.end() ? it->second : mountaincar_best_settings(method, stochasticity);
  }
};

struct MountainCarStudyResult {
  StudyResult study;
  double sarsa_baseline_a = std::numeric_limits<double>::quiet_NaN();
  double sarsa_baseline_b = std::numeric_limits<double>::quiet_NaN();
  std::vector<std::string> heatmap_files;
};

namespace detail {

inline std::vector<io::Heatmap::Shape> mountaincar_shapes() {
  using S = io::Heatmap::Shape;
  return {S{S::ellipse, -0.52, 0.0, 0.07, 0.007, "T2", false}, S{S::segment, 0.5, 0.0, 0.5, 0.07, "T1", false},
          S{S::rect, 0.4, 0.0, 0.5, 0.07, "zone", true}};
}

/// Heatmaps of a linear agent at the end of a phase: value, reward model and expected next value
/// (max over actions, where the agent has them) and the greedy policy with one evaluation
/// trajectory. Returns (name, heatmap) pairs.
template <class Ag>
std::vector<std::pair<std::string, io::Heatmap>> mountaincar_heatmaps(const Ag& agent, Task task, double stochasticity,
                                                                      const std::string& title, Rng& rng) {
  constexpr int n = 60;
  const auto& box = MountainCarLoCA::full_box;
  auto make = [&](const std::string& what, const std::string& label) {
    io::Heatmap h;
    h.title = title + ": " + what;
    h.value_label = label;
    h.x0 = box.x0, h.x1 = box.x1, h.y0 = box.v0, h.y1 = box.v1, h.nx = n, h.ny = n;
    h.shapes = mountaincar_shapes();
    return h;
  };
  auto cell = [&](int c, int r) {
    return CarState{box.x0 + (c + 0.5) * (box.x1 - box.x0) / n, box.v0 + (r + 0.5) * (box.v1 - box.v0) / n};
  };
  std::vector<std::pair<std::string, io::Heatmap>> out;
  io::Heatmap value = make("value estimate", "value");
  io::Heatmap policy = make("greedy policy", "action");
  policy.categories = {"push left", "no push", "push right"};
  constexpr bool has_model = requires(const Ag& a, const CarState& s) {
    a.reward_model(s, 0);
    a.expected_next_value(s, 0);
  };
  io::Heatmap reward = make("reward model (max over actions)", "reward"),
              next = make("expected next value (max over actions)", "value");
  for (int r = 0; r < n; ++r)
    for (int c = 0; c < n; ++c) {
      const CarState s = cell(c, r);
      value.values.push_back(agent.value(s));
      Rng tie(0);
      policy.values.push_back(agent.greedy_action(s, tie));
      if constexpr (has_model) {
        double br = -1e300, bn = -1e300;
        for (int a = 0; a < 3; ++a) {
          br = std::max(br, agent.reward_model(s, a));
          bn = std::max(bn, agent.expected_next_value(s, a));
        }
        reward.values.push_back(br);
        next.values.push_back(bn);
      }
    }
  // Vector field: the state change under the greedy action on a coarser grid.
  for (int r = 1; r < n; r += 4)
    for (int c = 1; c < n; c += 4) {
      const CarState s = cell(c, r);
      Rng tie(0);
      const auto [next_state, t] = MountainCarLoCA::dynamics(s, agent.greedy_action(s, tie));
      const double dx = next_state.x - s.x, dv = next_state.v - s.v;
      const double sx = dx / (box.x1 - box.x0), sv = dv / (box.v1 - box.v0), len = std::hypot(sx, sv);
      if (len > 0) policy.arrows.push_back({s.x, s.v, dx / len * 0.025 * (box.x1 - box.x0), dv / len * 0.025 * (box.v1 - box.v0)});
    }
  MountainCarLoCA env(stochasticity);
  env.set_task(task);
  auto s = env.reset(Start::evaluation, rng);
  policy.trajectory.emplace_back(s.x, s.v);
  for (;;) {
    const auto r = env.step(agent.greedy_action(s, rng), rng);
    policy.trajectory.emplace_back(r.observation.x, r.observation.v);
    if (r.terminated || r.truncated) break;
    s = r.observation;
  }
  out.emplace_back("value", std::move(value));
  if constexpr (has_model) {
    out.emplace_back("reward", std::move(reward));
    out.emplace_back("next_value", std::move(next));
  }
  out.emplace_back("policy", std::move(policy));
  return out;
}

inline std::string p_label(double p) {
  std::string s = io::number(p);
  return s;
}

/// Runs one experiment of a mountaincar method; writes heatmaps of run 0 at the phase ends.
template <class Ag>
RunResult mountaincar_run(const MountainCarStudy& st, Ag agent, const std::string& method, int run,
                          std::atomic<std::int64_t>& steps, std::vector<std::string>* files, std::mutex* files_mutex) {
  const auto t0 = std::chrono::steady_clock::now();
  Experiment exp(MountainCarLoCA(st.stochasticity, st.eval_region), std::move(agent), st.schedule, st.seed,
                 static_cast<std::uint64_t>(run));
  const bool heatmaps = run == 0 && !st.heatmap_dir.empty();
  Rng heat_rng = Rng::stream(st.seed, static_cast<std::uint64_t>(run), Stream::user);
  for (std::size_t ph = 0; ph < st.schedule.phases.size(); ++ph) {
    const std::int64_t end = st.schedule.phase_end(ph);
    while (exp.steps() < end || (ph + 1 == st.schedule.phases.size() && !exp.done()))
      steps.fetch_add(exp.run(std::min<std::int64_t>(4096, std::max<std::int64_t>(1, end - exp.steps()))));
    if (heatmaps) {
      const std::string stem = st.heatmap_dir + "/" + method + "_p" + p_label(st.stochasticity) + "_phase" +
                               std::to_string(ph + 1) + "_";
      const std::string title = method + ", p = " + p_label(st.stochasticity) + ", end of phase " + std::to_string(ph + 1);
      for (const auto& [name, h] : mountaincar_heatmaps(exp.agent(), st.schedule.phases[ph].task, st.stochasticity, title, heat_rng)) {
        std::ofstream f(stem + name + ".svg", std::ios::binary);
        require(static_cast<bool>(f), "cannot write heatmap '" + stem + name + ".svg'");
        io::write_heatmap_svg(f, h);
        std::lock_guard<std::mutex> lock(*files_mutex);
        files->push_back(stem + name + ".svg");
      }
    }
  }
  RunResult r;
  r.method = method;
  r.run = run;
  r.evaluations = exp.evaluations();
  r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return r;
}

template <int K, int N>
RunResult mountaincar_method_with(const MountainCarStudy& st, const std::string& method, const LinearSettings& s, int run,
                                  std::atomic<std::int64_t>& steps, std::vector<std::string>* files, std::mutex* m) {
  const auto coder = mountaincar_tile_coder<K, N>();
  const double g = MountainCarLoCA::discount();
  if (method == "sarsa-lambda") {
    LinearSarsaParams p;
    p.alpha = s.alpha, p.lambda = s.lambda, p.epsilon = s.epsilon, p.trace = s.trace;
    return mountaincar_run(st, LinearSarsaLambda<decltype(coder)>(coder, 3, g, p), method, run, steps, files, m);
  }
  LinearDynaParams p;
  p.alpha = s.alpha, p.beta = s.beta, p.epsilon = s.epsilon, p.buffer = s.buffer;
  if (method == "adaptive-linear-dyna")
    return mountaincar_run(st, AdaptiveLinearDyna<decltype(coder)>(coder, 3, g, p), method, run, steps, files, m);
  if (method == "linear-dyna")
    return mountaincar_run(st, PrioritizedLinearDyna<decltype(coder)>(coder, 3, g, p), method, run, steps, files, m);
  return mountaincar_run(st, LinearDyna<decltype(coder), SearchControl::random_one_hot>(coder, 3, g, p), method, run,
                         steps, files, m);
}
}  // namespace detail

/// Runs run `run` of `method` of a mountaincar study.
inline RunResult run_mountaincar_method(const MountainCarStudy& st, const std::string& method, int run,
                                        std::atomic<std::int64_t>& steps, std::vector<std::string>* heatmap_files = nullptr,
                                        std::mutex* heatmap_mutex = nullptr) {
  const LinearSettings s = st.settings_of(method);
  std::vector<std::string> ignored;
  std::mutex ignored_mutex;
  if (!heatmap_files) heatmap_files = &ignored, heatmap_mutex = &ignored_mutex;
  if (s.tilings == 3 && s.tiles == 18) return detail::mountaincar_method_with<3, 18>(st, method, s, run, steps, heatmap_files, heatmap_mutex);
  if (s.tilings == 5 && s.tiles == 14) return detail::mountaincar_method_with<5, 14>(st, method, s, run, steps, heatmap_files, heatmap_mutex);
  if (s.tilings == 10 && s.tiles == 10) return detail::mountaincar_method_with<10, 10>(st, method, s, run, steps, heatmap_files, heatmap_mutex);
  throw Error("mountaincar: " + std::to_string(s.tilings) + " tilings of " + std::to_string(s.tiles) + "x" +
              std::to_string(s.tiles) + " tiles are not compiled in (allowed: 3 of 18x18, 5 of 14x14, 10 of 10x10)");
}

/// The paper's baseline: Sarsa(λ) (the best settings for p, 10 tilings) trained for `steps` on
/// `task` from the whole state space; the best of its 10 evaluations (20 episodes each).
inline double mountaincar_sarsa_baseline(const MountainCarStudy& st, Task task, std::atomic<std::int64_t>& steps) {
  MountainCarStudy b = st;
  b.schedule.phases = {Phase{task, Start::phase1, st.sarsa_baseline_steps}};
  b.schedule.eval_interval = std::max<std::int64_t>(1, st.sarsa_baseline_steps / 10);
  b.schedule.eval_episodes = 20;
  b.schedule.evaluate_at_start = false;
  b.heatmap_dir.clear();
  b.settings.erase("sarsa-lambda");
  const RunResult r = run_mountaincar_method(b, "sarsa-lambda", task == Task::A ? 1000 : 1001, steps);
  double best = -std::numeric_limits<double>::infinity();
  for (const auto& e : r.evaluations) best = std::max(best, e.mean_return);
  return best;
}

inline MountainCarStudyResult run_mountaincar_study(const MountainCarStudy& st, std::ostream* progress = nullptr) {
  detail::require(st.runs >= 1, "MountainCarStudy: runs must be at least 1");
  detail::require(!st.methods.empty(), "MountainCarStudy: no methods");
  for (const auto& m : st.methods) {
    detail::require(std::find(mountaincar_all_methods().begin(), mountaincar_all_methods().end(), m) !=
                        mountaincar_all_methods().end(),
                    "unknown mountaincar method '" + m +
                        "' (allowed: sarsa-lambda, linear-dyna, adaptive-linear-dyna, linear-dyna-random)");
    const LinearSettings s = st.settings_of(m);
    detail::require(mountaincar_coder_supported(s.tilings, s.tiles),
                    "mountaincar: " + std::to_string(s.tilings) + " tilings of " + std::to_string(s.tiles) +
                        " tiles are not compiled in (allowed: 3 of 18x18, 5 of 14x14, 10 of 10x10)");
  }
  detail::require(st.stochasticity >= 0.0 && st.stochasticity <= 1.0, "MountainCarStudy: stochasticity must lie in [0, 1]");
  st.schedule.validate();
  MountainCarStudyResult out;
  StudyResult& result = out.study;
  result.domain = "mountaincar";
  result.schedule = st.schedule;
  result.methods = st.methods;
  result.summary_options = st.summary;
  result.settings = {{"runs", std::to_string(st.runs)},
                     {"seed", std::to_string(st.seed)},
                     {"stochasticity", io::json_number(st.stochasticity)},
                     {"discount", io::json_number(MountainCarLoCA::discount())},
                     {"eval_region", io::json_string(to_string(st.eval_region))}};
  for (const auto& m : st.methods) {
    const LinearSettings s = st.settings_of(m);
    std::ostringstream os;
    os << "{\"tilings\": " << s.tilings << ", \"tiles\": " << s.tiles << ", \"alpha\": " << io::json_number(s.alpha)
       << ", \"epsilon\": " << io::json_number(s.epsilon);
    if (m == "sarsa-lambda") {
      os << ", \"lambda\": " << io::json_number(s.lambda) << ", \"trace\": " << io::json_string(to_string(s.trace));
    } else {
      os << ", \"beta\": " << io::json_number(s.beta);
    }
    if (m == "adaptive-linear-dyna") os << ", \"buffer\": " << s.buffer;
    os << "}";
    result.settings.emplace_back(m, os.str());
  }
  const std::size_t runs = st.methods.size() * static_cast<std::size_t>(st.runs);
  const bool baseline = st.sarsa_baseline_steps > 0;
  // The DP optimal values are computed by two jobs of their own, the Sarsa baselines by two more.
  const std::size_t jobs = runs + 2 + (baseline ? 2 : 0);
  std::vector<double> extra(4, std::numeric_limits<double>::quiet_NaN());
  std::vector<std::string> files;
  std::mutex files_mutex;
  ProgressOptions po;
  po.stream = progress;
  po.label = "mountaincar p=" + io::number(st.stochasticity);
  po.total_steps = static_cast<std::int64_t>(runs) * st.schedule.total_steps() + (baseline ? 2 * st.sarsa_baseline_steps : 0);
  const auto t0 = std::chrono::steady_clock::now();
  auto all = run_parallel(
      jobs, st.threads,
      [&](std::size_t i, std::atomic<std::int64_t>& steps) -> RunResult {
        if (i < 2) {
          extra[i] = mountaincar_optimal_return(st.stochasticity, i == 0 ? Task::A : Task::B, st.eval_region, st.optimal_grid);
          return {};
        }
        if (baseline && i < 4) {
          extra[i] = mountaincar_sarsa_baseline(st, i == 2 ? Task::A : Task::B, steps);
          return {};
        }
        const std::size_t j = i - (baseline ? 4 : 2);
        return run_mountaincar_method(st, st.methods[j / static_cast<std::size_t>(st.runs)],
                                      static_cast<int>(j % static_cast<std::size_t>(st.runs)), steps, &files, &files_mutex);
      },
      po);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  result.runs.assign(std::make_move_iterator(all.begin() + static_cast<std::ptrdiff_t>(jobs - runs)), std::make_move_iterator(all.end()));
  result.optimal_a = extra[0];
  result.optimal_b = extra[1];
  out.sarsa_baseline_a = extra[2];
  out.sarsa_baseline_b = extra[3];
  if (baseline)
    result.settings.emplace_back("sarsa_baseline", "{\"steps\": " + std::to_string(st.sarsa_baseline_steps) +
                                                       ", \"A\": " + io::json_number(extra[2]) +
                                                       ", \"B\": " + io::json_number(extra[3]) + "}");
  std::sort(files.begin(), files.end());
  out.heatmap_files = std::move(files);
  detail::summarize_study(result);
  return out;
}

}  // namespace loca

#endif  // LOCA_HPP

// ---------------------------------------------------------------------------------------------
// LICENSE
// ---------------------------------------------------------------------------------------------
// MIT License. Copyright (c) 2026 the loca.hpp authors.
// Permission is hereby granted, free of charge, to any person obtaining a copy of this software
// and associated documentation files (the "Software"), to deal in the Software without
// restriction, including without limitation the rights to use, copy, modify, merge, publish,
// distribute, sublicense, and/or sell copies of the Software, and to permit persons to whom the
// Software is furnished to do so, subject to the following conditions:
// The above copyright notice and this permission notice shall be included in all copies or
// substantial portions of the Software.
// THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING
// BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND
// NONINFRINGEMENT. IN NO EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM,
// DAMAGES OR OTHER LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
// OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE SOFTWARE.
//
// ---------------------------------------------------------------------------------------------
// CHANGE LOG
// ---------------------------------------------------------------------------------------------
// 0.1.0  the LoCA protocol, GridWorldLoCA, the tabular methods, CSV/JSON/SVG output
