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
