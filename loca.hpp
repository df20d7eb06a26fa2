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
// parameter structs whose member initialisers are the paper's values and whose fields() describe
// each hyperparameter once (name, range, meaning; see "parameters described once").
//
// ---------------------------------------------------------------------------------------------
// TABLE OF CONTENTS            (grep -n '^// == ' loca.hpp prints it with line numbers)
// ---------------------------------------------------------------------------------------------
//   loca: version and configuration      version macros, LOCA_ASSERT, loca::Error, ParameterError
//   loca::Rng                            portable generator, streams, the library's distributions
//   loca::Archive                        versioned binary save/load of whole experiment states
//   loca: core interfaces                the enumerations' names, parameters described once
//                                        (fields, for_each_field), Task, Start, Terminal,
//                                        StepResult, the Environment, Agent and Policy concepts
//   loca::Experiment                     the LoCA protocol as an object the caller steps: Phase,
//                                        Schedule, Evaluation, evaluate_policy
//   loca::stats                          per-phase summaries, the verdict, LoCA regret
//   loca::run_parallel                   R independent runs on T threads, progress line
//   loca::io                             CSV, JSON and SVG output
//   loca::io heatmaps                    SVG heatmaps over a state box
//   loca::image                          PPM and PNG writers, a PPM reader
//   loca::GridWorld                      GridWorldLoCA: the 4x25 grid, its exact model, its schedule
//   loca::value_iteration                optimal values and the optimal evaluation return
//   loca::MountainCar                    MountainCarLoCA, its optimal return by dynamic programming,
//                                        its schedule
//   loca::reacher physics                the two-link arm as MuJoCo 2.2.2 steps it; kinematics
//   loca::reacher rasteriser             the top-down camera: Renderer<Size, AntiAlias>, Canvas
//   loca::ReacherLoCA                    ReacherLoCA: targets, T1-zone, rewards, starts, observations
//   loca::reacher oracle                 the planner behind "fraction of optimal" for the reacher
//   loca::tabular                        mb-1-r, mb-1-c, mb-2-r (TabularModelBased) and Sarsa(lambda)
//   loca::TileCoder                      Sutton's tile coding with an exact index
//   loca::linear                         linear Sarsa(lambda), linear Dyna, adaptive linear Dyna
//   loca::nn: design                     why a tape, why a separate static MLP, size rules
//   loca::nn: activations                identity, tanh, relu, elu, sigmoid, softplus
//   loca::nn: losses                     squared error, BCE from logits, Gaussian NLL, Gaussian KL
//   loca::nn: action heads               one output head per action: gather, scatter
//   loca::nn: the layer products         Mlp's small products, rounded as Eigen's kernel rounds
//   loca::nn::Mlp                        fixed-shape MLP, batched forward, backpropagation
//   loca::nn::Adam                       torch.optim.Adam, save/load of its state
//   loca::nn: clipping and target networks   clip_grad_norm, copy_parameters
//   loca::nn::Parameters                 named parameter store of the tape
//   loca::nn::Tape                       reverse-mode tape over Eigen matrices
//   loca::nn: KL balancing and free nats
//                                        the RSSM's KL term (PlaNet, DreamerV2)
//   loca::nn: tape modules               Linear, DenseStack, GruCell, Conv2d, ConvTranspose2d
//   loca::NonlinearDynaQ                 nonlinear Dyna Q (Algorithm 2) on MountainCarLoCA, its schedule
//   loca::Rssm                           the RSSM of PlaNet (Gaussian) and DreamerV2 (categorical)
//   loca::CemPlanner                     the cross-entropy method over action sequences
//   loca::PlaNet                         PlaNet on ReacherLoCA: replay variants, configurations,
//                                        schedules
//   loca::DreamerV2                      DreamerV2 on ReacherLoCA: actor and critic in imagination,
//                                        configurations, schedules
//
// The `loca` program's studies, sweeps and aggregation (Figures 2, 3, 5 and 6 with their tables,
// hyperparameter grids and the paper's selection rule) are not part of the library: they live
// in the driver, examples/driver/ (namespace driver), and use only what is above.
//
// ---------------------------------------------------------------------------------------------
// EXAMPLE: one method through the protocol
// ---------------------------------------------------------------------------------------------
//     loca::GridWorldLoCA env;                                  // the paper's grid, p = 0.25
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
// Choices made where the paper is silent, and values taken from elsewhere (the paper's public
// code, chandar-lab/LoCA2; MuJoCo's reacher model), are marked "Choice:" with the reason.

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
#include <cctype>
#include <cerrno>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <istream>
#include <limits>
#include <memory>
#include <mutex>
#include <numeric>
#include <optional>
#include <ostream>
#include <span>
#include <stdexcept>
#include <string>
#include <string_view>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>

#if defined(_WIN32)
#include <process.h>  // _getpid
#include <sys/stat.h>
#else
#include <sys/stat.h>
#include <unistd.h>  // getpid
#endif

#if !EIGEN_VERSION_AT_LEAST(3, 4, 0)
#error "loca.hpp needs Eigen 3.4 or newer (Debian: apt-get install libeigen3-dev)"
#endif

namespace loca {

/// Every error the library reports: bad parameters, bad files, violated invariants.
class Error : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// A parameter out of its range: the message, and the struct and field it names (for a caller
/// that reports it under the field's own flag, as the `loca` driver does).
class ParameterError : public Error {
 public:
  ParameterError(std::string owner, std::string field, const std::string& message)
      : Error(message), owner_(std::move(owner)), field_(std::move(field)) {}
  const std::string& owner() const { return owner_; }
  const std::string& field() const { return field_; }

 private:
  std::string owner_, field_;
};

namespace detail {
[[noreturn]] inline void assertion_failed(const char* file, int line, const char* cond, const char* msg) {
  throw Error(std::string("loca.hpp: internal check failed at ") + file + ':' + std::to_string(line) + ": " + cond + " (" +
              msg + ')');
}

/// Throws loca::Error with a message when `ok` is false. Used for user input (parameters, files).
inline void require(bool ok, const std::string& message) {
  if (!ok) throw Error(message);
}
/// The same for a literal message: builds no string unless it throws (hot paths call this).
inline void require(bool ok, const char* message) {
  if (!ok) throw Error(message);
}
/// A parameter's range, [lo, hi] with either end open: the one check of a run-time parameter,
/// done by the struct that holds it, whose message the `loca` driver reports under the flag.
struct Range {
  double lo, hi;
  bool open_lo = false, open_hi = false;
  constexpr bool contains(double x) const {
    return (open_lo ? x > lo : x >= lo) && (open_hi ? x < hi : x <= hi);  // false for NaN
  }
};
inline constexpr double infinity = std::numeric_limits<double>::infinity();
/// Any finite number.
inline constexpr Range finite{-infinity, infinity, true, true};
inline std::string shortest(double x) {
  char buf[32];
  const auto r = std::to_chars(buf, buf + sizeof buf, x);
  return std::string(buf, r.ptr);
}
/// Throws loca::ParameterError "<owner>: <name> must lie in (lo, hi], got <value>" when x is
/// outside r.
inline void require_in(double x, Range r, const char* owner, const char* name) {
  if (r.contains(x)) return;
  throw ParameterError(owner, name, std::string(owner) + ": " + name + " must lie in " + (r.open_lo ? "(" : "[") +
                                        shortest(r.lo) + ", " + shortest(r.hi) + (r.open_hi ? ")" : "]") + ", got " +
                                        shortest(x));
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
enum class Stream : std::uint64_t { environment = 1, agent = 2, evaluation = 3, initialisation = 4, user = 100 };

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
// File format (version 2): the 8 bytes "LOCASTAT", a little-endian uint32 format version, a
// uint32 LOCA_VERSION, a length-prefixed string naming the saved type (checked on load), then
// the members in io order; integers and doubles little-endian, containers as a uint64 size
// followed by their elements; last, the CRC-32 of every byte after the magic. load_state checks
// the checksum before it reads a member, so a corrupt file is refused whole (any single flipped
// bit, any truncation or extension) instead of being read as other numbers. Format 1, without
// the checksum, is refused.

inline constexpr std::uint32_t archive_format_version = 2;

namespace detail {
/// CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320, as zlib's and PNG's): `crc` continues a
/// checksum over earlier bytes (0 to start). Eight bytes a step (slicing by 8, tables k = 1..7
/// advancing a byte's remainder by k more bytes of zeros), as state files of gigabytes need.
inline constexpr std::array<std::array<std::uint32_t, 256>, 8> crc32_tables = [] {
  std::array<std::array<std::uint32_t, 256>, 8> t{};
  for (std::uint32_t i = 0; i < 256; ++i) {
    std::uint32_t c = i;
    for (int k = 0; k < 8; ++k) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
    t[0][i] = c;
  }
  for (std::size_t k = 1; k < 8; ++k)
    for (std::size_t i = 0; i < 256; ++i) t[k][i] = (t[k - 1][i] >> 8) ^ t[0][t[k - 1][i] & 0xFFu];
  return t;
}();
inline std::uint32_t crc32(std::string_view bytes, std::uint32_t crc = 0) {
  const auto& t = crc32_tables;
  const auto* p = reinterpret_cast<const unsigned char*>(bytes.data());
  std::size_t n = bytes.size();
  crc = ~crc;
  for (; n >= 8; n -= 8, p += 8) {
    const std::uint32_t a = crc ^ (std::uint32_t{p[0]} | std::uint32_t{p[1]} << 8 | std::uint32_t{p[2]} << 16 | std::uint32_t{p[3]} << 24);
    crc = t[7][a & 0xFFu] ^ t[6][(a >> 8) & 0xFFu] ^ t[5][(a >> 16) & 0xFFu] ^ t[4][a >> 24] ^ t[3][p[4]] ^ t[2][p[5]] ^
          t[1][p[6]] ^ t[0][p[7]];
  }
  for (; n > 0; --n, ++p) crc = t[0][(crc ^ *p) & 0xFFu] ^ (crc >> 8);
  return ~crc;
}
/// "%08x" of a checksum: how result files record one.
inline std::string crc32_hex(std::uint32_t crc) {
  char buf[16];
  std::snprintf(buf, sizeof buf, "%08x", static_cast<unsigned>(crc));
  return buf;
}
/// A read-only, seekable stream buffer over bytes held elsewhere (no copy; <sstream> is not
/// needed).
class MemoryBuf : public std::streambuf {
 public:
  MemoryBuf(const char* data, std::size_t size) {
    char* p = const_cast<char*>(data);  // never written: only the get area is used
    setg(p, p, p + size);
  }

 protected:
  pos_type seekoff(off_type off, std::ios_base::seekdir dir, std::ios_base::openmode which) override {
    const off_type size = egptr() - eback();
    const off_type base = dir == std::ios_base::beg ? 0 : dir == std::ios_base::cur ? gptr() - eback() : size;
    if (!(which & std::ios_base::in) || off < -base || off > size - base) return pos_type(off_type(-1));
    const off_type to = base + off;
    setg(eback(), eback() + to, egptr());
    return pos_type(to);
  }
  pos_type seekpos(pos_type pos, std::ios_base::openmode which) override {
    return seekoff(off_type(pos), std::ios_base::beg, which);
  }
};
/// Arithmetic elements that an archive may copy as one block: their bytes in memory are those
/// of the file (little-endian, and not bool, which is stored as one byte 0 or 1).
template <class T>
inline constexpr bool block_copyable =
    std::endian::native == std::endian::little && std::is_arithmetic_v<T> && !std::is_same_v<T, bool>;
}  // namespace detail

class ArchiveWriter {
 public:
  explicit ArchiveWriter(std::ostream& os) : os_(os) {}
  /// The CRC-32 of every byte written so far.
  std::uint32_t checksum() const { return crc_; }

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
      write(v.data(), v.size());
    } else if constexpr (requires { v.io(*this); }) {
      v.io(*this);
    } else if constexpr (requires { typename U::Scalar; v.rows(); v.cols(); v.data(); }) {
      std::uint64_t r = static_cast<std::uint64_t>(v.rows()), c = static_cast<std::uint64_t>(v.cols());
      put_raw(r);
      put_raw(c);
      put_block(v.data(), static_cast<std::size_t>(v.size()));
    } else if constexpr (requires { v.first; v.second; }) {
      put(v.first);
      put(v.second);
    } else if constexpr (requires { v.has_value(); *v; }) {
      put_raw(static_cast<std::uint8_t>(v.has_value() ? 1 : 0));
      if (v.has_value()) put(*v);
    } else if constexpr (requires { v.size(); v.begin(); v.end(); }) {
      put_size(v.size());
      if constexpr (requires { v.data(); }) {
        put_block(v.data(), v.size());
      } else {
        for (auto& e : v) put(e);
      }
    } else {
      static_assert(sizeof(T) == 0, "loca::ArchiveWriter: this type has no io() member and is not supported");
    }
  }
  // Contiguous elements: arithmetic ones in one write (the same bytes as one put each: a pixel
  // buffer of gigabytes is not written a byte per call).
  template <class E>
  void put_block(E* p, std::size_t n) {
    if constexpr (detail::block_copyable<std::remove_cv_t<E>>) {
      write(reinterpret_cast<const char*>(p), n * sizeof(E));
    } else {
      for (std::size_t i = 0; i < n; ++i) put(p[i]);
    }
  }
  void put_size(std::size_t n) { put_raw(static_cast<std::uint64_t>(n)); }
  template <class T>
  void put_raw(T v) {
    unsigned char bytes[sizeof(T)];
    std::memcpy(bytes, &v, sizeof(T));
    if constexpr (std::endian::native == std::endian::big) std::reverse(bytes, bytes + sizeof(T));
    write(reinterpret_cast<const char*>(bytes), sizeof(T));
  }
  void write(const char* data, std::size_t n) {
    os_.write(data, static_cast<std::streamsize>(n));
    crc_ = detail::crc32(std::string_view(data, n), crc_);
  }

  std::ostream& os_;
  std::uint32_t crc_ = 0;
};

class ArchiveReader {
 public:
  /// Reads at most `limit` bytes from `is` (a state's members end before its checksum); a
  /// container longer than the bytes left is refused before it is sized.
  explicit ArchiveReader(std::istream& is, std::uint64_t limit = std::numeric_limits<std::uint64_t>::max())
      : is_(is), left_(limit) {}
  /// The bytes of the limit not read.
  std::uint64_t left() const { return left_; }
  /// The CRC-32 of every byte read so far.
  std::uint32_t checksum() const { return crc_; }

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
      const std::size_t n = get_size();
      take(n);
      v.resize(n);
      read(v.data(), n);
    } else if constexpr (requires { v.io(*this); }) {
      v.io(*this);
    } else if constexpr (requires { typename U::Scalar; v.rows(); v.cols(); v.data(); }) {
      const auto r = get_raw<std::uint64_t>(), c = get_raw<std::uint64_t>();
      detail::require(r < (1ULL << 40) && c < (1ULL << 40), "loca::ArchiveReader: corrupt matrix size");
      if constexpr (U::RowsAtCompileTime == Eigen::Dynamic || U::ColsAtCompileTime == Eigen::Dynamic) {
        fits(c, r * sizeof(typename U::Scalar));
        v.resize(static_cast<Eigen::Index>(r), static_cast<Eigen::Index>(c));
      } else {
        detail::require(static_cast<Eigen::Index>(r) == v.rows() && static_cast<Eigen::Index>(c) == v.cols(),
                        "loca::ArchiveReader: matrix size differs from the saved one");
      }
      get_block(v.data(), static_cast<std::size_t>(v.size()));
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
      const std::size_t n = get_size();
      fits(n, min_bytes<typename U::value_type>());
      v.resize(n);
      get_all(v);
    } else if constexpr (requires { v.size(); v.begin(); }) {  // std::array
      detail::require(get_size() == v.size(), "loca::ArchiveReader: array size differs from the saved one");
      get_all(v);
    } else {
      static_assert(sizeof(T) == 0, "loca::ArchiveReader: this type has no io() member and is not supported");
    }
  }
  template <class C>
  void get_all(C& v) {
    if constexpr (requires { v.data(); }) {
      get_block(v.data(), v.size());
    } else {
      for (auto& e : v) get(e);
    }
  }
  template <class E>
  void get_block(E* p, std::size_t n) {
    if constexpr (detail::block_copyable<E>) {
      take(n * sizeof(E));
      read(reinterpret_cast<char*>(p), n * sizeof(E));
    } else {
      for (std::size_t i = 0; i < n; ++i) get(p[i]);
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
    take(sizeof(T));
    read(reinterpret_cast<char*>(bytes), sizeof(T));
    if constexpr (std::endian::native == std::endian::big) std::reverse(bytes, bytes + sizeof(T));
    T v;
    std::memcpy(&v, bytes, sizeof(T));
    return v;
  }
  void read(char* p, std::size_t n) {
    is_.read(p, static_cast<std::streamsize>(n));
    detail::require(static_cast<bool>(is_), "loca::ArchiveReader: the state file ended early");
    crc_ = detail::crc32(std::string_view(p, n), crc_);
  }
  void take(std::uint64_t n) {
    detail::require(n <= left_, "loca::ArchiveReader: the state file ended early");
    left_ -= n;
  }
  // The fewest bytes an element of type E is stored in (0: not known, an io member's that does
  // not state its archive_min_bytes).
  template <class E>
  static constexpr std::uint64_t min_bytes() {
    if constexpr (std::is_arithmetic_v<E> || std::is_enum_v<E>) {
      return std::is_same_v<E, bool> ? 1 : sizeof(E);
    } else if constexpr (requires { E::archive_min_bytes; }) {
      return E::archive_min_bytes;
    } else if constexpr (requires(E& e) { e.io(std::declval<ArchiveReader&>()); }) {
      return 0;
    } else if constexpr (requires(E& e) { e.first; e.second; }) {
      return min_bytes<decltype(std::declval<E&>().first)>() + min_bytes<decltype(std::declval<E&>().second)>();
    } else if constexpr (requires(E& e) { e.has_value(); }) {
      return 1;
    } else {
      return 8;  // a string's, a container's or a matrix's size
    }
  }
  // n elements of at least `each` bytes must fit in what is left, before anything is allocated.
  void fits(std::uint64_t n, std::uint64_t each) {
    detail::require(each == 0 || n <= left_ / each, "loca::ArchiveReader: the state file ended early");
  }

  std::istream& is_;
  std::uint64_t left_;
  std::uint32_t crc_ = 0;
};

/// True for the archive that loads: io members use it for work that only loading needs (derived
/// constants, buffers sized to what was read), so that saving never changes the object.
template <class Ar>
inline constexpr bool is_loading = std::is_same_v<Ar, ArchiveReader>;

/// Writes the whole state of `object` (anything with an io member) with a header naming `kind`
/// and a trailing checksum.
template <class T>
void save_state(std::ostream& os, const T& object, const std::string& kind) {
  os.write("LOCASTAT", 8);
  ArchiveWriter ar(os);
  std::uint32_t format = archive_format_version, version = LOCA_VERSION;
  std::string k = kind;
  ar(format, version, k);
  const_cast<T&>(object).io(ar);  // the writer only reads the members
  std::uint32_t crc = ar.checksum();
  ArchiveWriter trailer(os);
  trailer(crc);
  detail::require(static_cast<bool>(os), "loca::save_state: writing failed");
}

/// A state file holding another kind of object than asked for: both kinds, for a caller that
/// names what differs.
class StateKindError : public Error {
 public:
  StateKindError(std::string stored, std::string expected)
      : Error("loca::load_state: the file holds a '" + stored + "', not a '" + expected + "'"),
        stored_(std::move(stored)), expected_(std::move(expected)) {}
  const std::string& stored() const { return stored_; }
  const std::string& expected() const { return expected_; }

 private:
  std::string stored_, expected_;
};

namespace detail {
/// load_state on a seekable stream standing at the state's first byte, `size` bytes to its end:
/// a first pass checks the header and the checksum in blocks, a second reads the members, so that
/// a state of gigabytes is never held twice (once in the file's bytes, once in the object).
template <class T>
void load_checked_state(std::istream& is, std::uint64_t size, T& object, const std::string& kind) {
  const std::streampos start = is.tellg();
  const auto read = [&](char* p, std::size_t n) {
    is.read(p, static_cast<std::streamsize>(n));
    require(static_cast<std::size_t>(is.gcount()) == n, "loca::load_state: the state file ended early");
  };
  const auto u32 = [](const unsigned char* b) {
    return std::uint32_t{b[0]} | std::uint32_t{b[1]} << 8 | std::uint32_t{b[2]} << 16 | std::uint32_t{b[3]} << 24;
  };
  unsigned char head[12];
  read(reinterpret_cast<char*>(head), std::min<std::uint64_t>(size, 12));
  require(size >= 8 && std::memcmp(head, "LOCASTAT", 8) == 0, "loca::load_state: not a loca.hpp state file");
  require(size >= 8 + 4 + 4 + 8 + 4, "loca::load_state: the state file ended early");
  const std::uint32_t format = u32(head + 8);
  require(format == archive_format_version,
          "loca::load_state: state file format " + std::to_string(format) + " is not the supported format " +
              std::to_string(archive_format_version) +
              (format == 1 ? " (format 1 was written by an earlier loca.hpp, without a checksum)" : ""));
  std::uint32_t crc = crc32(std::string_view(reinterpret_cast<const char*>(head + 8), 4));
  std::vector<char> block(std::size_t{1} << 16);
  for (std::uint64_t left = size - 16; left > 0;) {
    const std::size_t n = static_cast<std::size_t>(std::min<std::uint64_t>(left, block.size()));
    read(block.data(), n);
    crc = crc32(std::string_view(block.data(), n), crc);
    left -= n;
  }
  unsigned char trailer[4];
  read(reinterpret_cast<char*>(trailer), 4);
  require(crc == u32(trailer), "loca::load_state: the state file is corrupt (its checksum does not match its contents)");
  is.seekg(start + std::streamoff(8));  // (a file replaced by rename meanwhile is still the one open)
  require(static_cast<bool>(is), "loca::load_state: the state file cannot be read again");
  ArchiveReader ar(is, size - 12);  // the members end where the checksum begins
  std::uint32_t f = 0, version = 0;
  std::string k;
  ar(f, version, k);
  if (k != kind) throw StateKindError(k, kind);
  object.io(ar);
  require(ar.left() == 0, "loca::load_state: the state file holds " + std::to_string(ar.left()) + " bytes more than its object");
  read(reinterpret_cast<char*>(trailer), 4);  // the stream ends at the state's end, and what was read is what was checked
  require(ar.checksum() == u32(trailer), "loca::load_state: the state file changed while it was read");
}
}  // namespace detail

/// Restores a state written by save_state; throws loca::Error on a foreign, corrupt, truncated
/// or mismatched file (another format version; another kind of object: StateKindError). The
/// state runs from where `is` stands to its end, and its checksum is verified before any member
/// is read, and again over the bytes the members were read from. A stream that can seek (a file)
/// is read twice rather than held whole in memory, and stands at the state's end after a load; a
/// stream that cannot (a pipe) is read to its end and held.
template <class T>
void load_state(std::istream& is, T& object, const std::string& kind) {
  if (const std::streampos start = is.tellg(); start != std::streampos(-1)) {
    is.seekg(0, std::ios::end);
    const std::streampos end = is.tellg();
    is.clear();
    is.seekg(start);
    if (end != std::streampos(-1) && end >= start && is) {
      detail::load_checked_state(is, static_cast<std::uint64_t>(end - start), object, kind);
      return;
    }
  }
  std::string bytes;  // a pipe: held, and read from memory
  char chunk[1 << 16];
  while (is.read(chunk, sizeof chunk) || is.gcount() > 0) bytes.append(chunk, static_cast<std::size_t>(is.gcount()));
  detail::MemoryBuf buf(bytes.data(), bytes.size());
  std::istream in(&buf);
  detail::load_checked_state(in, bytes.size(), object, kind);
}

// == loca: core interfaces ====================================================================
//
// An environment holds its current state and the current task. reset(start, rng) draws an
// initial state from one of the LoCA initial-state distributions and starts an episode;
// step(action, rng) advances it. A step reports `terminated` (a terminal T1 or T2 was entered:
// the return ends there) apart from `truncated` (the episode was cut by the step cap: not a
// terminal, and models must not learn that it is).

/// The names of an enumeration's values, as flags, files and JSON spell them: one table per
/// enumeration, `enum_names(E{})` (found by argument-dependent lookup), from which to_string,
/// from_string and the list of allowed names are derived.
template <class E>
struct Named {
  E value;
  const char* name;
};
template <class E>
concept NamedEnum = std::is_enum_v<E> && requires { enum_names(E{}); };

template <NamedEnum E>
constexpr const char* to_string(E e) {
  for (const auto& n : enum_names(E{}))
    if (n.value == e) return n.name;
  return "?";
}
/// The value named `text`; none for a name the table does not hold.
template <NamedEnum E>
constexpr std::optional<E> from_string(std::string_view text) {
  for (const auto& n : enum_names(E{}))
    if (text == n.name) return n.value;
  return std::nullopt;
}
/// Every name, joined by `sep`: "dutch|accumulating|replacing".
template <NamedEnum E>
std::string enum_names_joined(std::string_view sep = "|") {
  std::string out;
  for (const auto& n : enum_names(E{})) out += (out.empty() ? "" : std::string(sep)) + n.name;
  return out;
}
/// The value named `text`; throws loca::Error naming `what` and the allowed names otherwise.
template <NamedEnum E>
E parse_name(std::string_view text, std::string_view what) {
  if (const auto e = from_string<E>(text)) return *e;
  throw Error(std::string(what) + " must be one of " + enum_names_joined<E>() + ", got '" + std::string(text) + "'");
}

// -- parameters described once --------------------------------------------------------------
// A run-time parameter struct P (TabularModelParams, ..., PlaNetParams, DreamerV2Params) names
// its hyperparameters once, in `template <class F> static constexpr void fields(F&& f)`, which
// calls f with each one's description (a template: compiled only where it is used): the name (the
// member's, as flags, JSON, checkpoints and sweeps spell it), the member, the allowed range and a
// one-line meaning; its default is a default-constructed P's. P::validate() checks every field
// against its range (validate_fields; checks across fields stay code), and for_each_field(p, f)
// calls f(info, value) for each in order, visiting a nested struct's (PlaNetParams::cem) as P's
// own. A field added to fields() reaches the driver's flags, help, printout, JSON, checkpoint
// names and sweep records without another edit.

/// What a visitor sees of a field: its description without the member.
struct FieldInfo {
  const char* owner;    ///< the struct's name, as messages give it ("PlaNetParams")
  const char* name;
  detail::Range range;  ///< numbers only (bool and enumerations: unused)
  const char* meaning;
};

/// A field of P of type T (an arithmetic type, bool or a NamedEnum).
template <class P, class T>
struct Field {
  const char* name;
  T P::*member;
  detail::Range range;
  const char* meaning;
};
/// A nested parameter struct, whose fields count as the outer struct's.
template <class P, class S>
struct Nested {
  S P::*member;
};
template <class P, class T>
  requires std::is_arithmetic_v<T> && (!std::is_same_v<T, bool>)
constexpr Field<P, T> field(const char* name, T P::*member, detail::Range range, const char* meaning) {
  return {name, member, range, meaning};
}
template <class P, class T>
  requires std::is_same_v<T, bool> || NamedEnum<T>
constexpr Field<P, T> field(const char* name, T P::*member, const char* meaning) {
  return {name, member, {0, 0}, meaning};
}
template <class P, class S>
constexpr Nested<P, S> nested(S P::*member) {
  return {member};
}

template <class P, class F>
void for_each_field(P& p, F&& f);

namespace detail {
template <class Q, class P, class T, class F>
void visit_field(P& p, const Field<Q, T>& d, F& f) {
  f(FieldInfo{Q::struct_name, d.name, d.range, d.meaning}, p.*(d.member));
}
template <class Q, class P, class S, class F>
void visit_field(P& p, const Nested<Q, S>& d, F& f) {
  for_each_field(p.*(d.member), f);
}
}  // namespace detail

template <class P, class F>
void for_each_field(P& p, F&& f) {
  using Q = std::remove_const_t<P>;
  Q::fields([&](const auto& d) { detail::visit_field<Q>(p, d, f); });
}

/// Checks every field of p against its range (an enumeration: against its names), throwing
/// ParameterError naming the struct and the field.
template <class P>
void validate_fields(const P& p) {
  for_each_field(p, [](const FieldInfo& i, const auto& v) {
    using V = std::decay_t<decltype(v)>;
    if constexpr (NamedEnum<V>) {
      if (std::string_view(to_string(v)) == "?")
        throw ParameterError(i.owner, i.name, std::string(i.owner) + ": " + i.name + " must be one of " + enum_names_joined<V>());
    } else if constexpr (!std::is_same_v<V, bool>) {
      detail::require_in(static_cast<double>(v), i.range, i.owner, i.name);
    }
  });
}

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

constexpr auto enum_names(Task) { return std::array{Named<Task>{Task::A, "A"}, Named<Task>{Task::B, "B"}}; }
constexpr auto enum_names(Terminal) {
  return std::array{Named<Terminal>{Terminal::none, "none"}, Named<Terminal>{Terminal::T1, "T1"},
                    Named<Terminal>{Terminal::T2, "T2"}};
}

/// Rewards of the LoCA tasks (Section 2.1 of the paper): only on entering a terminal.
inline constexpr double terminal_reward(Task task, Terminal terminal) {
  return terminal == Terminal::T1 ? (task == Task::A ? 4.0 : 1.0) : terminal == Terminal::T2 ? 2.0 : 0.0;
}
/// The largest reward a terminal pays in `task`: with rewards only on entering a terminal and a
/// discount of at most 1, no return of GridWorldLoCA or MountainCarLoCA exceeds it.
inline constexpr double largest_terminal_reward(Task task) {
  return std::max(terminal_reward(task, Terminal::T1), terminal_reward(task, Terminal::T2));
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
/// step (by the step cap or by the end of a phase) without reaching a terminal. It is a view: the
/// two observations are references (pixel observations are not copied), so they must outlive it.
/// Building one from a temporary observation does not compile: a Transition kept in a variable
/// would refer to a destroyed object.
template <class Observation, class Action>
struct Transition {
  Transition(const Observation& o, Action a, double r, const Observation& o2, bool term, bool trunc)
      : observation(o), action(a), reward(r), next_observation(o2), terminated(term), truncated(trunc) {}
  Transition(const Observation&&, Action, double, const Observation&, bool, bool) = delete;
  Transition(const Observation&, Action, double, const Observation&&, bool, bool) = delete;
  Transition(const Observation&&, Action, double, const Observation&&, bool, bool) = delete;

  const Observation& observation;
  Action action;
  double reward;
  const Observation& next_observation;
  bool terminated;
  bool truncated;
};

/// A frozen greedy policy used by evaluation: policy(observation, rng) -> action.
template <class P, class E>
concept StatelessPolicy = requires(const P& policy, const typename E::Observation& o, Rng& rng) {
  { policy(o, rng) } -> std::same_as<typename E::Action>;
};

/// A policy that carries state through an episode (a planner's belief over the latent state, as
/// PlaNet's, Section 4): evaluation calls begin_episode with each reset's observation, then the
/// (non-const) call operator at every step. Learning stays frozen: the state is the episode's own.
template <class P, class E>
concept EpisodicPolicy = requires(P& policy, const typename E::Observation& o, Rng& rng) {
  { policy.begin_episode(o, rng) };
  { policy(o, rng) } -> std::same_as<typename E::Action>;
};

template <class P, class E>
concept Policy = StatelessPolicy<P, E> || EpisodicPolicy<P, E>;

/// What the protocol needs of an agent. begin_episode is called at every reset; act before every
/// environment step (planning happens there); observe after it (learning). evaluation_policy()
/// is const: evaluating never changes the agent. An agent may also have begin_phase(phase, rng),
/// called when phase 2, 3, ... begins: only for options the paper names, such as the deep agents'
/// buffer reset (Section 4); the tabular and linear agents have none and are never told. An agent
/// with begin_phase says by phase_start_changes_nothing(phase) whether it leaves the agent as it
/// was (Experiment::reschedule lengthens an ended phase only then).
template <class A, class E>
concept Agent = requires(A& agent, const A& cagent, const typename E::Observation& o, Rng& rng,
                         const Transition<typename E::Observation, typename E::Action>& t) {
  { agent.begin_episode(o, rng) };
  { agent.act(o, rng) } -> std::same_as<typename E::Action>;
  { agent.observe(t, rng) };
  { cagent.evaluation_policy() } -> Policy<E>;
};

// == loca::Experiment =========================================================================
//
// The improved LoCA protocol (Section 2.3 of the paper) as an object the caller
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
//
// The paper's schedules sit with their environments and agents: gridworld_schedule (GridWorld),
// mountaincar_schedule (MountainCar), nonlinear_dyna_schedule, planet_schedule, dreamerv2_schedule.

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
  /// The (phase, step) of every evaluation an experiment with this schedule records, in order:
  /// before training, every eval_interval steps and at the end of every phase (an evaluation
  /// that closes a phase belongs to it).
  std::vector<std::pair<int, std::int64_t>> evaluation_points() const {
    std::vector<std::pair<int, std::int64_t>> out;
    if (evaluate_at_start) out.emplace_back(1, 0);
    std::int64_t begin = 0;
    for (std::size_t p = 0; p < phases.size(); ++p) {
      const std::int64_t end = begin + phases[p].steps;
      for (std::int64_t s = (begin / eval_interval + 1) * eval_interval; s < end; s += eval_interval)
        out.emplace_back(static_cast<int>(p) + 1, s);
      out.emplace_back(static_cast<int>(p) + 1, end);
      begin = end;
    }
    return out;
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
/// An EpisodicPolicy is told of every reset (pass it as a non-const object).
template <Environment Env, class P>
double evaluate_policy(Env& env, P&& policy, Start start, int episodes, Rng& rng, int* top_hits = nullptr) {
  using Pol = std::remove_cvref_t<P>;
  static_assert(Policy<Pol, Env>, "loca::evaluate_policy: the policy must be callable as policy(observation, rng) "
                                  "-> Env::Action (loca::Policy)");
  constexpr bool episodic = EpisodicPolicy<Pol, Env>, read_only = std::is_const_v<std::remove_reference_t<P>>;
  static_assert(!episodic || !read_only,
                "loca::evaluate_policy: an episodic policy (one with begin_episode) must be passed non-const");
  const double gamma = env.discount();
  const Terminal top = top_terminal(env.task());
  double total = 0.0;
  int hits = 0;
  for (int i = 0; i < episodes; ++i) {
    auto obs = env.reset(start, rng);
    if constexpr (episodic && !read_only) policy.begin_episode(obs, rng);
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
      if constexpr (requires { agent_.begin_phase(phase_ + 1, rng_.agent); }) agent_.begin_phase(phase_ + 1, rng_.agent);
    }
  }

  /// Lengthens the last phase by `more` training steps, also after the run's end: a run loaded
  /// from its final state goes on in the last phase's task (a longer phase 3, as Figure B.3, or an
  /// intervention on a finished run). Where the old end closes an episode and falls on an
  /// evaluation anyway, the run is the one the longer schedule gives; elsewhere it keeps the old
  /// end's evaluation and its cut episode.
  void extend_last_phase(std::int64_t more) {
    detail::require(more > 0, "loca::Experiment::extend_last_phase: give a positive number of steps");
    schedule_.phases.back().steps += more;
    total_ += more;
    if (static_cast<std::size_t>(phase_) + 1 == schedule_.phases.size()) phase_end_ = total_;
  }

  /// Replaces the schedule of a run that has not reached the end of its current phase under
  /// either: phases already ended, the tasks, starts and evaluation settings stay as they were;
  /// the current and later phases may change their lengths. The run then goes on as the one the
  /// new schedule gives from its start (a phase 1 found too short while it runs: lengthen it
  /// instead of starting again).
  ///
  /// A run that stands at the first step of a phase, none of it taken, may also lengthen the phase
  /// just ended (a phase 1 found too short at its end: a state saved there) where the longer
  /// schedule's run stood there too: the ended phase's last episode ended on its own at that step
  /// (the environment's episode_ended()), its last evaluation fell on the evaluation interval, and
  /// the new phase's start changed nothing in the agent (its phase_start_changes_nothing, as a
  /// kept replay's). The run goes back into that phase and on as the longer schedule's run.
  void reschedule(Schedule s) {
    s.validate();
    const auto same_phase = [](const Phase& a, const Phase& b) { return a.task == b.task && a.start == b.start; };
    bool ok = s.phases.size() == schedule_.phases.size() && s.eval_interval == schedule_.eval_interval &&
              s.eval_episodes == schedule_.eval_episodes && s.top_terminal_episodes == schedule_.top_terminal_episodes &&
              s.evaluate_at_start == schedule_.evaluate_at_start;
    for (std::size_t k = 0; ok && k < s.phases.size(); ++k) ok = same_phase(s.phases[k], schedule_.phases[k]);
    detail::require(ok, "loca::Experiment::reschedule: the new schedule must keep the phases' tasks and starts and the "
                        "evaluation settings (only phase lengths may change)");
    // At the first step of a phase, none of it taken, a new length of the phase just ended reopens it.
    const auto here = static_cast<std::size_t>(phase_);
    const bool reopen = here > 0 && step_ == schedule_.phase_end(here - 1) && s.phases[here - 1].steps != schedule_.phases[here - 1].steps;
    if (reopen) require_reopenable(here - 1, s.phases[here - 1].steps);
    const std::size_t current = reopen ? here - 1 : here;
    for (std::size_t k = 0; k < current; ++k)
      detail::require(s.phases[k].steps == schedule_.phases[k].steps,
                      "loca::Experiment::reschedule: phase " + std::to_string(k + 1) + " has ended; its length cannot change");
    detail::require((reopen || step_ < phase_end_) && step_ < s.phase_end(current),
                    "loca::Experiment::reschedule: phase " + std::to_string(current + 1) + " has reached its end (step " +
                        std::to_string(step_) + "); only a phase still running can change its length");
    if (reopen) {  // undo the switch to the next phase: its task (the agent's start changed nothing)
      phase_ = static_cast<int>(current);
      env_.set_task(schedule_.phases[current].task);
    }
    schedule_ = std::move(s);
    total_ = schedule_.total_steps();
    phase_end_ = schedule_.phase_end(current);
  }

  /// Tells the agent again that the current phase begins (its begin_phase, with the run's agent
  /// stream). For a state taken at a phase's first step from a run whose agent did nothing there,
  /// loaded into an agent that does: a phase 1 shared by a kept replay and a reset one, which
  /// clears its buffer when phase 2 begins. Only at the first step of phase 2 or later.
  void repeat_phase_start() {
    detail::require(phase_ > 0 && step_ == schedule_.phase_end(static_cast<std::size_t>(phase_) - 1),
                    "loca::Experiment::repeat_phase_start: the run is at step " + std::to_string(step_) +
                        ", not at the first step of phase 2 or later");
    if constexpr (requires { agent_.begin_phase(phase_ + 1, rng_.agent); }) agent_.begin_phase(phase_ + 1, rng_.agent);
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
  // Throws unless the run of a schedule whose phase `ended` (0-based) lasts `steps`, longer,
  // would stand where this run stands, at the first step of the next phase (see reschedule).
  void require_reopenable(std::size_t ended, std::int64_t steps) const {
    const std::string where = "loca::Experiment::reschedule: phase " + std::to_string(ended + 1) + " ended at step " +
                              std::to_string(step_) + "; ";
    detail::require(steps > schedule_.phases[ended].steps, where + "it can be lengthened, not shortened");
    detail::require(step_ % schedule_.eval_interval == 0,
                    where + "it can be lengthened only where its end fell on an evaluation (every " +
                        std::to_string(schedule_.eval_interval) + " steps)");
    if constexpr (requires { env_.episode_ended(); })
      detail::require(env_.episode_ended(), where + "its last episode was cut there, so it can no longer be lengthened");
    else
      detail::require(false, where + "the environment cannot tell whether its last episode ended there (no episode_ended())");
    if constexpr (requires(Ag& a, Rng& r) { a.begin_phase(1, r); }) {  // (this is const: ask of Ag)
      if constexpr (requires { agent_.phase_start_changes_nothing(phase_ + 1); })
        detail::require(agent_.phase_start_changes_nothing(phase_ + 1),
                        where + "the agent changed when phase " + std::to_string(phase_ + 1) +
                            " began (a reset replay), so it can no longer be lengthened");
      else
        detail::require(false, where + "the agent cannot tell whether phase " + std::to_string(phase_ + 1) +
                                   " began without changing it (no phase_start_changes_nothing())");
    }
  }

  void evaluate() {
    const Phase& phase = schedule_.phases[static_cast<std::size_t>(phase_)];
    auto policy = agent_.evaluation_policy();  // non-const: an episodic policy keeps its own state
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
// Per-phase summaries over runs, the verdict of Section 2.3 of the paper and the LoCA regret
// (Section 2.2).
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

/// What a run's reward model predicts where the true reward is a terminal's (MountainCarLoCA,
/// agents with a reward model; see mountaincar_reward_probe): the mean, over the states of a grid
/// from which some action enters the terminal, of the model's maximum over actions of b(s, a).
struct RewardProbe {
  int phase = 1;              ///< the phase being trained (1-based)
  std::int64_t step = 0;      ///< training steps taken so far in the whole experiment
  double t1 = std::numeric_limits<double>::quiet_NaN();          ///< mean prediction at T1's states
  double t2 = std::numeric_limits<double>::quiet_NaN();          ///< mean prediction at T2's states
  double t2_covered = std::numeric_limits<double>::quiet_NaN();  ///< share of T2's states predicted >= 1
  double t1_true = 0.0, t2_true = 0.0;  ///< the true rewards of the phase's task
  template <class Ar>
  void io(Ar& ar) {
    ar(phase, step, t1, t2, t2_covered, t1_true, t2_true);
  }
};

/// One finished run: its method, index, evaluations and reward-model probes.
struct RunResult {
  std::string method;
  int run = 0;
  std::vector<Evaluation> evaluations;
  double seconds = 0.0;  ///< wall time of the run
  std::vector<RewardProbe> probes;  ///< reward-model probes (mountaincar studies, agents with a model)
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
/// A schedule of one phase (e.g. the task-B baseline) has no LoCA verdict: it is judged by that
/// phase alone, "near-optimal" or "not near-optimal".
inline std::string single_phase_verdict(double fraction, double near_optimal) {
  return fraction >= near_optimal ? "near-optimal" : "not near-optimal";
}
/// The verdict of a schedule's phase-end fractions of optimal: the LoCA verdict of the first two
/// phases, the single-phase one for one phase, "no assessment" for none.
inline std::string verdict(const std::vector<double>& fractions, double near_optimal) {
  if (fractions.size() >= 2) return verdict(fractions[0], fractions[1], near_optimal);
  if (fractions.size() == 1) return single_phase_verdict(fractions[0], near_optimal);
  return "no assessment";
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
  m.verdict = stats::verdict(m.fraction, options.near_optimal);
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
// Steps restored from checkpoints count as done but not toward the speed the estimate assumes: jobs
// add them to `steps` and also to *progress.resumed. Steps that cost next to nothing (a deep
// agent's random seed episodes, counted in *progress.cheap) are left out of the speed too, so the
// estimate is the rate of the training that remains (evaluations that fall inside the seed episodes
// still take their time, so early in a run the estimate errs high). Jobs 0..helper_jobs-1 (optimal
// values, baselines) are not runs and are left out of the run count. steps_before and steps_after
// are the steps of the command's other parts, so that the line covers the whole command.
// An exception in a job stops the others at their next job and is rethrown here (the progress
// line ended first).

struct ProgressOptions {
  std::ostream* stream = nullptr;  ///< where the progress line goes (nullptr: none)
  std::string label = "loca";
  std::int64_t total_steps = 0;    ///< the sum of all jobs' training steps, for the estimate
  /// The part of the jobs' steps restored from checkpoints (or skipped as already complete)
  /// rather than trained by this process; nullptr: none. Left out of the speed of the estimate.
  const std::atomic<std::int64_t>* resumed = nullptr;
  /// The leading jobs that are not runs (a study's optimal values and baselines): the line counts
  /// "runs" over the other jobs only.
  std::size_t helper_jobs = 0;
  /// Steps that cost next to nothing (random seed episodes): their total over all jobs, those
  /// counted so far (trained or restored) and those of them restored; nullptr: none.
  std::int64_t cheap_total = 0;
  const std::atomic<std::int64_t>* cheap = nullptr;
  const std::atomic<std::int64_t>* resumed_cheap = nullptr;
  /// Steps of the command's parts run before this one (shown as done) and after it (estimated at
  /// this part's rate).
  std::int64_t steps_before = 0, steps_after = 0;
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
/// The seconds still to go when `done` of `total` steps are counted after `elapsed` seconds, of
/// which `resumed` were restored rather than trained (so took no time), and of which the `cheap`
/// (of `cheap_total`; `cheap_resumed` of them restored) cost next to nothing: the rate is that of
/// the other steps trained. Negative: no estimate yet.
inline double seconds_left(double elapsed, double done, double resumed, double total, double cheap = 0,
                           double cheap_resumed = 0, double cheap_total = 0) {
  const double trained = (done - resumed) - (cheap - cheap_resumed);
  if (total <= 0 || trained <= 0 || elapsed <= 0) return -1;
  return std::max(0.0, elapsed * ((total - cheap_total) - (done - cheap)) / trained);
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
  detail::require(progress.helper_jobs <= jobs, "run_parallel: more helper jobs than jobs");
  std::atomic<std::size_t> next{0}, finished{0}, finished_runs{0};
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
        if (i >= progress.helper_jobs) finished_runs.fetch_add(1);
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
    const auto before = static_cast<double>(progress.steps_before), after = static_cast<double>(progress.steps_after);
    std::string line = '\r' + progress.label + ": " + std::to_string(finished_runs.load()) + '/' +
                       std::to_string(jobs - progress.helper_jobs) + " runs";
    if (progress.total_steps > 0)
      line += ", " + detail::human_count(before + done_steps) + '/' +
              detail::human_count(before + static_cast<double>(progress.total_steps) + after) + " steps";
    line += ", " + detail::human_seconds(elapsed) + " elapsed";
    const auto load = [](const std::atomic<std::int64_t>* a) { return a ? static_cast<double>(a->load()) : 0.0; };
    const double left = detail::seconds_left(elapsed, done_steps, load(progress.resumed),
                                             static_cast<double>(progress.total_steps) + after, load(progress.cheap),
                                             load(progress.resumed_cheap), static_cast<double>(progress.cheap_total));
    if (!last && left >= 0) line += ", ~" + detail::human_seconds(left) + " left";
    line += "     ";
    if (last) line += '\n';
    *progress.stream << line << std::flush;
  };
  std::vector<std::thread> pool;
  for (int t = 0; t < threads; ++t) pool.emplace_back(worker);
  while (finished.load() < jobs && !failed.load()) {
    report(false);
    for (int k = 0; k < 25 && finished.load() < jobs && !failed.load(); ++k)
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  for (auto& t : pool) t.join();
  report(true);  // ends the line, also before a failure's message
  if (error) std::rethrow_exception(error);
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
//
// Files are written whole or not at all: write_file_atomically puts the content into a temporary
// file beside the target (`<path>.loca-tmp-<process id>-<token>`), checks every write, the flush
// and the close, and only then renames it over the target, so that a failing or killed writer
// leaves the previous file as it was. (Atomic against a kill; against a power cut only as far as
// the file system orders the data before the rename.)

namespace io {

/// The marker in the names of write_file_atomically's temporary files.
inline constexpr std::string_view temporary_marker = ".loca-tmp-";

namespace detail_file {
inline unsigned long process_id() {
#if defined(_WIN32)
  return static_cast<unsigned long>(_getpid());
#else
  return static_cast<unsigned long>(getpid());
#endif
}
/// True when `path` names something other than a regular file: a device (/dev/full,
/// /dev/stdout) or a pipe is written in place, never replaced by a rename.
inline bool is_special_file(const std::string& path) {
#if defined(_WIN32)
  struct _stat64 st;
  return _stat64(path.c_str(), &st) == 0 && (st.st_mode & _S_IFREG) == 0;
#else
  struct stat st;
  return stat(path.c_str(), &st) == 0 && !S_ISREG(st.st_mode);
#endif
}
/// The temporary file beside `path` that an atomic write of this thread renames over it.
inline std::string temporary_path(const std::string& path) {
  const auto token = std::hash<std::thread::id>{}(std::this_thread::get_id()) ^
                     static_cast<std::size_t>(std::chrono::steady_clock::now().time_since_epoch().count());
  return path + std::string(temporary_marker) + std::to_string(process_id()) + "-" + std::to_string(token % 1000000007u);
}
/// Writes `content` to the open `f` and closes it; false (with errno) when any step fails.
inline bool write_and_close(std::FILE* f, std::string_view content, int& error) {
  bool ok = std::fwrite(content.data(), 1, content.size(), f) == content.size() && std::fflush(f) == 0;
  error = errno;
  if (std::fclose(f) != 0 && ok) {
    ok = false;
    error = errno;
  }
  return ok;
}
}  // namespace detail_file

/// Writes `content` to `path` whole or not at all (see above). Throws loca::Error naming the
/// path and the system's reason; the target is untouched and the temporary file removed then.
inline void write_file_atomically(const std::string& path, std::string_view content) {
  const auto fail = [&](int error) {
    throw Error("cannot write '" + path + "': " + (error ? std::strerror(error) : "unknown error"));
  };
  int error = 0;
  if (detail_file::is_special_file(path)) {
    std::FILE* f = std::fopen(path.c_str(), "wb");
    if (!f) fail(errno);
    if (!detail_file::write_and_close(f, content, error)) fail(error);
    return;
  }
  const std::string tmp = detail_file::temporary_path(path);
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  if (!f) fail(errno);
  if (!detail_file::write_and_close(f, content, error)) {
    std::remove(tmp.c_str());
    fail(error);
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    error = errno;
    std::remove(tmp.c_str());
    fail(error);
  }
}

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

inline constexpr std::string_view probe_csv_header = "method,run,phase,step,t1_model,t1_true,t2_model,t2_true,t2_covered";

/// One CSV row per reward-model probe of every run (RewardProbe), after the header line.
inline void write_probe_csv(std::ostream& os, const std::vector<RunResult>& runs) {
  os << probe_csv_header << '\n';
  for (const auto& r : runs)
    for (const auto& p : r.probes)
      os << r.method << ',' << r.run << ',' << p.phase << ',' << p.step << ',' << number(p.t1) << ',' << number(p.t1_true)
         << ',' << number(p.t2) << ',' << number(p.t2_true) << ',' << number(p.t2_covered) << '\n';
}

/// The probes of each run at the end of each phase: "run r: phase 1 T1 3.98 T2 1.96 (97%), ...".
inline void write_probe_table(std::ostream& os, const std::vector<RunResult>& runs) {
  for (const auto& r : runs) {
    if (r.probes.empty()) continue;
    os << "  " << r.method << " run " << r.run << ':';
    for (std::size_t i = 0; i < r.probes.size(); ++i) {
      const auto& p = r.probes[i];
      if (p.step == 0 || (i + 1 < r.probes.size() && r.probes[i + 1].phase == p.phase)) continue;  // phase ends only
      char buf[160];
      std::snprintf(buf, sizeof buf, "  end of phase %d: T1 %.2f (true %g), T2 %.2f (true %g, %.0f%% of its states >= %g)",
                    p.phase, p.t1, p.t1_true, p.t2, p.t2_true, 100.0 * p.t2_covered, 0.5 * p.t2_true);
      os << buf;
    }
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
    double x0 = 0, x1 = 0, y = 0;
    std::string label;
    std::string colour = "black";
    std::string legend;  ///< non-empty: a legend entry of its own (empty: "optimal")
    Level() = default;
    Level(double from, double to, double value, std::string title, std::string line_colour = "black",
          std::string legend_text = {})
        : x0(from), x1(to), y(value), label(std::move(title)), colour(std::move(line_colour)), legend(std::move(legend_text)) {}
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
       << f(Y(l.y)) << "\" stroke=\"" << l.colour << "\" stroke-width=\"1.2\" stroke-dasharray=\"6,4\"><title>"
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
  // One entry per distinct text and colour: a level drawn once per phase is listed once.
  std::vector<std::pair<std::string, std::string>> listed;
  for (const auto& l : plot.levels) {
    std::pair<std::string, std::string> entry{l.legend.empty() ? "optimal" : l.legend, l.colour};
    if (std::find(listed.begin(), listed.end(), entry) != listed.end()) continue;
    os << "<line x1=\"" << f(lx) << "\" x2=\"" << f(lx + 22) << "\" y1=\"" << f(ly - 3) << "\" y2=\"" << f(ly - 3)
       << "\" stroke=\"" << l.colour << "\" stroke-width=\"1.2\" stroke-dasharray=\"6,4\"/>\n"
       << "<text x=\"" << f(lx + 30) << "\" y=\"" << f(ly + 1) << "\">" << xml_escape(entry.first) << "</text>\n";
    listed.push_back(std::move(entry));
    ly += 22;
  }
  os << "<text x=\"" << f(lx) << "\" y=\"" << f(top + ph) << "\" fill=\"#777\" font-size=\"11\">band: ±1 standard error</text>\n";
  os << "</svg>\n";
}

}  // namespace io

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
  std::vector<double> values;               ///< ny rows of nx cells, row 0 at y0 (bottom); NaN: no value (grey)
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
  /// Value cells: a range the colour bar covers at least, widened to the values beyond it. Unset:
  /// the lowest and highest value of this heatmap. Heatmaps meant to be compared side by side
  /// need one range, or a colour means another value in each.
  std::optional<std::pair<double, double>> colour_range;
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
  if (h.colour_range) {
    lo = h.colour_range->first, hi = h.colour_range->second;
    detail::require(std::isfinite(lo) && std::isfinite(hi) && lo < hi,
                    "heatmap '" + h.title + "': colour_range must be two finite values, the first below the second");
  }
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
          !std::isfinite(v) ? "#d0d0d0"  // no value (e.g. out of the arm's reach)
          : cat ? detail_svg::category_colours[static_cast<std::size_t>(std::clamp(static_cast<int>(v), 0, 5))]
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
    for (double t : detail_svg::nice_ticks(lo, hi, 4)) {   // labels at round values, a tick mark each
      char buf[32];
      std::snprintf(buf, sizeof buf, "%g", t);
      const double y = top + ph * (1 - (t - lo) / (hi - lo));
      os << "<line x1=\"" << f(bx + 18) << "\" y1=\"" << f(y) << "\" x2=\"" << f(bx + 22) << "\" y2=\"" << f(y)
         << "\" stroke=\"black\"/><text x=\"" << f(bx + 24) << "\" y=\"" << f(y + 4) << "\">" << buf << "</text>\n";
    }
    os << "<text transform=\"translate(" << f(bx + 80) << ',' << f(top + ph / 2) << ") rotate(-90)\" text-anchor=\"middle\">"
       << xml_escape(h.value_label) << "</text>\n";
  }
  os << "</svg>\n";
}

}  // namespace io

// == loca::image ==============================================================================
//
// Frames to look at: binary PPM (P6) and PNG writers for 8-bit RGB images, and a PPM reader (for
// reference images in tests). The PNG is valid but not compressed: its zlib stream holds "stored"
// deflate blocks (RFC 1951 section 3.2.4), every row with filter type 0; CRC-32 (PNG) and Adler-32
// (zlib) are computed here. A 64x64 frame takes 12,680 bytes.
//
//     std::ofstream f("frame.png", std::ios::binary);
//     loca::image::write_png(f, {rgb, 64, 64, 64 * 3});

namespace image {

/// A read-only view of 8-bit RGB pixels, row 0 at the top, `stride` bytes from one row to the next.
struct View {
  const std::uint8_t* pixels = nullptr;
  int width = 0, height = 0;
  std::ptrdiff_t stride = 0;
  const std::uint8_t* row(int y) const { return pixels + static_cast<std::ptrdiff_t>(y) * stride; }
};

/// An owned 8-bit RGB image, rows packed (stride = 3 * width).
struct Image {
  int width = 0, height = 0;
  std::vector<std::uint8_t> rgb;
  View view() const { return {rgb.data(), width, height, static_cast<std::ptrdiff_t>(width) * 3}; }
  const std::uint8_t* pixel(int x, int y) const { return rgb.data() + (static_cast<std::size_t>(y) * width + x) * 3; }
};

namespace detail {
inline void check_view(const View& v) {
  loca::detail::require(v.pixels != nullptr && v.width > 0 && v.height > 0 && v.stride >= 3 * std::ptrdiff_t{v.width},
                        "loca::image: an image needs pixels, a positive size and a stride of at least 3 * width");
}

/// CRC-32 of PNG (ISO 3309: the state files' CRC-32), updated over `n` bytes; start from 0.
inline std::uint32_t crc32(std::uint32_t crc, const std::uint8_t* data, std::size_t n) {
  return loca::detail::crc32(std::string_view(reinterpret_cast<const char*>(data), n), crc);
}

/// Adler-32 of zlib (RFC 1950), updated over `n` bytes; start from 1.
inline std::uint32_t adler32(std::uint32_t adler, const std::uint8_t* data, std::size_t n) {
  std::uint32_t a = adler & 0xFFFFu, b = adler >> 16;
  while (n > 0) {
    const std::size_t chunk = std::min<std::size_t>(n, 5552);  // the most bytes before b can overflow
    for (std::size_t i = 0; i < chunk; ++i) {
      a += data[i];
      b += a;
    }
    a %= 65521u;
    b %= 65521u;
    data += chunk;
    n -= chunk;
  }
  return (b << 16) | a;
}

inline void put_be32(std::vector<std::uint8_t>& out, std::uint32_t v) {
  for (int s = 24; s >= 0; s -= 8) out.push_back(static_cast<std::uint8_t>(v >> s));
}

inline void write_chunk(std::ostream& os, const char* type, const std::vector<std::uint8_t>& data) {
  std::vector<std::uint8_t> buf;
  buf.reserve(data.size() + 12);
  put_be32(buf, static_cast<std::uint32_t>(data.size()));
  buf.insert(buf.end(), type, type + 4);
  buf.insert(buf.end(), data.begin(), data.end());
  put_be32(buf, crc32(0, buf.data() + 4, data.size() + 4));  // over type and data
  os.write(reinterpret_cast<const char*>(buf.data()), static_cast<std::streamsize>(buf.size()));
}
}  // namespace detail

/// Binary PPM (P6, maxval 255).
inline void write_ppm(std::ostream& os, const View& v) {
  detail::check_view(v);
  os << "P6\n" << v.width << ' ' << v.height << "\n255\n";
  for (int y = 0; y < v.height; ++y) os.write(reinterpret_cast<const char*>(v.row(y)), 3 * std::streamsize{v.width});
  loca::detail::require(static_cast<bool>(os), "loca::image::write_ppm: writing failed");
}

/// PNG, 8-bit RGB, not interlaced, uncompressed (stored deflate blocks).
inline void write_png(std::ostream& os, const View& v) {
  detail::check_view(v);
  constexpr std::uint8_t signature[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  os.write(reinterpret_cast<const char*>(signature), 8);
  std::vector<std::uint8_t> ihdr;
  detail::put_be32(ihdr, static_cast<std::uint32_t>(v.width));
  detail::put_be32(ihdr, static_cast<std::uint32_t>(v.height));
  ihdr.insert(ihdr.end(), {8, 2, 0, 0, 0});  // bit depth 8, colour type RGB, deflate, filter 0, no interlace
  detail::write_chunk(os, "IHDR", ihdr);
  // The raw stream: each row is a filter byte (0, none) and the row's bytes.
  const std::size_t row_bytes = 3 * static_cast<std::size_t>(v.width) + 1;
  std::vector<std::uint8_t> raw(row_bytes * static_cast<std::size_t>(v.height));
  for (int y = 0; y < v.height; ++y) {
    raw[static_cast<std::size_t>(y) * row_bytes] = 0;
    std::memcpy(&raw[static_cast<std::size_t>(y) * row_bytes + 1], v.row(y), row_bytes - 1);
  }
  // zlib: CMF 0x78 (deflate, 32K window), FLG 0x01 (no dictionary, fastest; 0x7801 % 31 == 0),
  // stored blocks of at most 65535 bytes (BFINAL on the last, BTYPE 00, LEN, NLEN), Adler-32.
  std::vector<std::uint8_t> z{0x78, 0x01};
  z.reserve(raw.size() + raw.size() / 65535 * 5 + 16);
  std::size_t pos = 0;
  do {
    const std::size_t len = std::min<std::size_t>(65535, raw.size() - pos);
    const bool last = pos + len == raw.size();
    z.push_back(last ? 1 : 0);
    z.push_back(static_cast<std::uint8_t>(len & 0xFF));
    z.push_back(static_cast<std::uint8_t>(len >> 8));
    z.push_back(static_cast<std::uint8_t>(~len & 0xFF));
    z.push_back(static_cast<std::uint8_t>((~len >> 8) & 0xFF));
    z.insert(z.end(), raw.begin() + static_cast<std::ptrdiff_t>(pos),
             raw.begin() + static_cast<std::ptrdiff_t>(pos + len));
    pos += len;
  } while (pos < raw.size());
  detail::put_be32(z, detail::adler32(1, raw.data(), raw.size()));
  detail::write_chunk(os, "IDAT", z);
  detail::write_chunk(os, "IEND", {});
  loca::detail::require(static_cast<bool>(os), "loca::image::write_png: writing failed");
}

/// Reads a binary PPM (P6) with maxval 255; '#' comments in the header are skipped.
inline Image read_ppm(std::istream& is) {
  auto token = [&]() {
    std::string t;
    for (;;) {
      const int c = is.get();
      loca::detail::require(c != std::char_traits<char>::eof(), "loca::image::read_ppm: the header ended early");
      if (c == '#') {
        while (is.good() && is.get() != '\n') {}
        if (!t.empty()) return t;
      } else if (c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\v' || c == '\f') {
        if (!t.empty()) return t;
      } else {
        t += static_cast<char>(c);
      }
    }
  };
  auto number = [&](const char* what) {
    const std::string t = token();
    int v = 0;
    const auto r = std::from_chars(t.data(), t.data() + t.size(), v);
    loca::detail::require(r.ec == std::errc() && r.ptr == t.data() + t.size() && v > 0 && v <= 65535,
                          std::string("loca::image::read_ppm: bad ") + what + " '" + t + "'");
    return v;
  };
  loca::detail::require(token() == "P6", "loca::image::read_ppm: not a binary PPM (P6)");
  Image im;
  im.width = number("width");
  im.height = number("height");
  loca::detail::require(number("maxval") == 255, "loca::image::read_ppm: only maxval 255 is supported");
  im.rgb.resize(static_cast<std::size_t>(im.width) * im.height * 3);  // token() ate the one whitespace byte
  is.read(reinterpret_cast<char*>(im.rgb.data()), static_cast<std::streamsize>(im.rgb.size()));
  loca::detail::require(static_cast<bool>(is), "loca::image::read_ppm: the pixel data ended early");
  return im;
}

}  // namespace image

// == loca::GridWorld ==========================================================================
//
// GridWorldLoCA (Section 3 and Appendix A.2 of the paper, Table A.1). A grid of `rows` x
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
    detail::require_in(stochasticity, {0, 1}, "GridWorld", "stochasticity");
  }

  static constexpr int num_states() { return states; }
  static constexpr int num_actions() { return actions; }
  static constexpr double discount() { return Config::discount; }
  /// No return exceeds it (rewards only on entering a terminal; returns are never negative).
  static constexpr double largest_return(Task task) { return largest_terminal_reward(task); }
  double stochasticity() const { return stochasticity_; }
  Task task() const { return task_; }
  void set_task(Task t) { task_ = t; }
  State state() const { return state_; }
  int steps_in_episode() const { return steps_; }
  /// Whether the last step ended the episode (a terminal or the time limit).
  bool episode_ended() const { return steps_ > 0 && steps_ >= cap_; }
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

/// Table A.1 of the paper: 100,000 / 50,000 / 50,000 steps, 100 evaluation episodes every 500 steps and
/// before training; the top-terminal fraction from 10 episodes.
inline Schedule gridworld_schedule() {
  Schedule s;
  s.phases = loca_phases(100000, 50000, 50000);
  s.eval_interval = 500;
  s.eval_episodes = 100;
  s.top_terminal_episodes = 10;
  return s;
}

// == loca::value_iteration ====================================================================
//
// For environments with an exact finite model (GridWorld's transition_matrix and
// expected_reward). The optimal evaluation return of the protocol is computed in three steps:
// value iteration to V* (sup-norm change below 1e-13), the greedy policy of V* (ties, within
// 1e-12, split uniformly as the evaluation's random tie-breaking does), and the expected
// discounted return of that policy over `eval_step_cap` steps (episodes not terminated by the cut
// contribute what they have collected, which is 0 here), averaged over the evaluation
// initial-state distribution (tests/test_gridworld.cpp checks them against a second solver).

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
  // R + γ P v in plain loops, which is all a grid needs and keeps Eigen's matrix-vector kernels
  // out of a user's translation unit. Each row is summed in column order with a fused multiply-add
  // where Eigen uses one: for the paper's grid (100 states) these are the values of Eigen 3.4's
  // product bit for bit (tests/test_gridworld.cpp); Eigen sums 128 columns or more in chunks, so
  // larger grids may differ from it in the last bits.
  const auto madd = [](double a, double b, double c) {
#ifdef EIGEN_VECTORIZE_FMA
    return std::fma(a, b, c);
#else
    return a * b + c;
#endif
  };
  const auto backup = [&](const Eigen::MatrixXd& Pa, const Eigen::VectorXd& Ra, const Eigen::VectorXd& v, auto&& out) {
    for (int s = 0; s < n; ++s) {
      double sum = 0.0;
      for (int t = 0; t < n; ++t) sum = madd(Pa(s, t), v(t), sum);
      out(s, madd(sum, gamma, Ra(s)));
    }
  };
  const auto backup_q = [&] {
    for (int a = 0; a < m; ++a) backup(P[a], R[a], sol.value, [&](int s, double x) { sol.q(s, a) = x; });
  };
  for (int it = 1; it <= 100000; ++it) {
    backup_q();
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
  backup_q();
  sol.policy = Eigen::MatrixXd::Zero(n, m);
  for (int s = 0; s < n; ++s) {
    double best = sol.q(s, 0);
    for (int a = 1; a < m; ++a) best = std::max(best, sol.q(s, a));
    double ties = 0.0;
    for (int a = 0; a < m; ++a) ties += sol.policy(s, a) = sol.q(s, a) >= best - 1e-12 ? 1.0 : 0.0;
    for (int a = 0; a < m; ++a) sol.policy(s, a) /= ties;
  }
  Eigen::MatrixXd Ppi = Eigen::MatrixXd::Zero(n, n);
  Eigen::VectorXd Rpi = Eigen::VectorXd::Zero(n);
  for (int a = 0; a < m; ++a)
    for (int s = 0; s < n; ++s) {
      for (int t = 0; t < n; ++t) Ppi(s, t) += sol.policy(s, a) * P[a](s, t);
      Rpi(s) += sol.policy(s, a) * R[a](s);
    }
  sol.capped_return = Eigen::VectorXd::Zero(n);
  Eigen::VectorXd next(n);
  for (int k = 0; k < step_cap; ++k) {
    backup(Ppi, Rpi, sol.capped_return, [&](int s, double x) { next(s) = x; });
    sol.capped_return.swap(next);
  }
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
// MountainCarLoCA (Section 5 and Appendix C.1 of the paper). State (x, v) in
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
constexpr auto enum_names(EvalRegion) {
  return std::array{Named<EvalRegion>{EvalRegion::paper, "paper"}, Named<EvalRegion>{EvalRegion::full, "full"}};
}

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
    detail::require_in(stochasticity, {0, 1}, "MountainCar", "stochasticity");
  }

  static constexpr int num_actions() { return actions; }
  static constexpr double discount() { return Config::discount; }
  /// No return exceeds it (rewards only on entering a terminal; returns are never negative).
  static constexpr double largest_return(Task task) { return largest_terminal_reward(task); }
  double stochasticity() const { return stochasticity_; }
  EvalRegion eval_region() const { return eval_region_; }
  Task task() const { return task_; }
  void set_task(Task t) { task_ = t; }
  State state() const { return state_; }
  int steps_in_episode() const { return steps_; }
  /// Whether the last step ended the episode (a terminal or the time limit).
  bool episode_ended() const { return steps_ > 0 && steps_ >= cap_; }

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
// Accuracy: between grids of 401, 801 and 1601 nodes per side the mean evaluation value changes by
// 0.12 % and 0.04 %, so the default 1001 x 1001 grid is within about 0.1 % of the limit; V agrees
// with exhaustive search over action sequences where that search is conclusive
// (tests/test_mountaincar.cpp); mountaincar_greedy_return gives a lower bound by running the
// DP-greedy policy on the true dynamics (within 0.15 % of the DP value for p = 0).

class MountainCarValueGrid {
 public:
  MountainCarValueGrid(double stochasticity, Task task, int nx = 1001, int nv = 1001, int horizon = 500,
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
                                         int grid = 1001) {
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

/// Table C.2 of the paper: phases of 2,000,000 steps, evaluation every 10,000 steps with 10 episodes.
inline Schedule mountaincar_schedule(std::int64_t phase_steps = 2000000) {
  Schedule s;
  s.phases = loca_phases(phase_steps, phase_steps, 0);
  s.eval_interval = 10000;
  s.eval_episodes = 10;
  s.top_terminal_episodes = 0;
  return s;
}

// == loca::reacher physics ====================================================================
//
// The two-link planar arm of the DeepMind Control Suite reacher (its reacher.xml, Section 4 of
// the paper) as MuJoCo simulates it: two hinge joints about z, capsule links of radius 0.01 with MuJoCo's geom-derived
// inertia at density 1000, joint damping 0.01 (implicit), motors of gear 0.05 on clipped controls,
// MuJoCo's soft limit on the wrist (+-160 degrees), the semi-implicit Euler step of 0.02 s.
//
// step() is written as the phases of MuJoCo's mj_step (after box2d-lite's World::Step): mass
// matrix, smooth forces, the wrist's constraint force, implicit damping, velocities, positions.
// Model holds the parameters and the constants derived from them once (inertias, the limit's
// stiffness and regulariser), so a step is a sine, a cosine and a few dozen flops.
//
// Tested against MuJoCo 2.2.2 (Debian libmujoco-dev) on the same model (the MJCF string of
// tests/test_reacher_mujoco.cpp): random-control and limit-pushing trajectories of 1000 steps
// agree within 1e-8 rad.
//
//     loca::reacher::Model model;                 // reacher.xml's numbers; damping etc. may be changed
//     loca::reacher::Joints s{0.3, -1.0, 0, 0};   // q1, q2, qd1, qd2
//     loca::reacher::step(model, s, 0.5, -1.0);   // one 0.02 s step with controls u1, u2
//     Eigen::Vector2d f = loca::reacher::finger(s);
//
// Angles are radians and are never wrapped (q1 may wind up past +-pi, as in MuJoCo).

namespace reacher {

/// MuJoCo's value of pi (mjPI), so that derived constants round as MuJoCo's do.
inline constexpr double pi = 3.14159265358979323846;

/// The joint state of the arm: shoulder angle q1, wrist angle q2 (radians) and their rates.
struct Joints {
  double q1 = 0.0, q2 = 0.0, qd1 = 0.0, qd2 = 0.0;
  friend bool operator==(const Joints&, const Joints&) = default;
  template <class Ar>
  void io(Ar& ar) {
    ar(q1, q2, qd1, qd2);
  }
};

/// Geometry of the reacher model (reacher.xml of the DeepMind Control Suite; metres).
inline constexpr double link_length = 0.12;    ///< shoulder to wrist, and wrist to finger centre
inline constexpr double hand_length = 0.10;    ///< length of the hand capsule's segment
inline constexpr double link_radius = 0.01;    ///< radius of both capsules and of the finger sphere
inline constexpr double arm_height = 0.01;     ///< z of the arm's axis above the floor
inline constexpr double reach = 2 * link_length;

namespace detail {
/// Mass and inertia about the centre of mass (perpendicular to the axis) of a capsule of radius
/// r whose segment has length h, at `density`: MuJoCo's split into a cylinder and two
/// hemispheres displaced along the axis.
struct CapsuleInertia {
  double mass, inertia;
};
constexpr CapsuleInertia capsule_inertia(double density, double r, double h) {
  const double mass = density * pi * (r * r * h + 4.0 / 3.0 * r * r * r);
  const double sphere = mass * 4.0 * r / (4.0 * r + 3.0 * h);  // the two hemispheres together
  const double cylinder = mass - sphere;
  const double i = cylinder * (3.0 * r * r + h * h) / 12.0 + 2.0 * sphere * r * r / 5.0 +
                   sphere * h * (3.0 * r + 2.0 * h) / 8.0;
  return {mass, i};
}
}  // namespace detail

/// The model's run-time parameters and the constants derived from them. Change a parameter, then
/// call update() (the constructor does) to recompute the derived constants.
struct Model {
  // -- parameters (reacher.xml / MuJoCo defaults) ---------------------------------------------
  double timestep = 0.02;                   ///< s
  double damping = 0.01;                    ///< N m s / rad on both joints
  double gear = 0.05;                       ///< N m per unit of control
  bool wrist_limited = true;                ///< the wrist's soft limit on or off
  double wrist_range = 160.0 * pi / 180.0;  ///< |q2| limit (MuJoCo converts degrees with mjPI)
  double density = 1000.0;                  ///< kg/m^3 of every geom
  // MuJoCo's default solver parameters of the limit: solref (timeconst, dampratio) and solimp
  // (dmin, dmax, width, midpoint, power).
  double solref_timeconst = 0.02, solref_dampratio = 1.0;
  double solimp_dmin = 0.9, solimp_dmax = 0.95, solimp_width = 0.001, solimp_mid = 0.5, solimp_power = 2.0;

  // -- derived constants (update()) -----------------------------------------------------------
  double a1 = 0.0;        ///< arm link's inertia about the shoulder
  double a2 = 0.0;        ///< hand + finger inertia about the wrist (= M22)
  double m2 = 0.0;        ///< hand + finger mass
  double h0 = 0.0;        ///< m2 c2 l1, the coupling coefficient of M and of the bias forces
  double m11_const = 0.0; ///< M11 = m11_const + 2 h0 cos q2
  double invweight0 = 0.0;  ///< (M^-1)_22 at q = 0: MuJoCo's dof_invweight0 of the wrist
  double limit_k = 0.0, limit_b = 0.0;  ///< stiffness and damping of the limit's reference acceleration
  double hb = 0.0;        ///< timestep * damping, added to M's diagonal by the implicit step

  Model() { update(); }

  void update() {
    loca::detail::require(timestep > 0.0, "reacher::Model: timestep must be positive");
    loca::detail::require(damping >= 0.0, "reacher::Model: damping must not be negative");
    loca::detail::require(density > 0.0, "reacher::Model: density must be positive");
    loca::detail::require(wrist_range > 0.0 && wrist_range < pi, "reacher::Model: wrist_range must lie in (0, pi)");
    const auto arm = detail::capsule_inertia(density, link_radius, link_length);
    const auto hand = detail::capsule_inertia(density, link_radius, hand_length);
    const double finger_mass = density * 4.0 / 3.0 * pi * link_radius * link_radius * link_radius;
    const double finger_inertia = 0.4 * finger_mass * link_radius * link_radius;
    const double c_arm = link_length / 2, c_hand = hand_length / 2;
    a1 = arm.inertia + arm.mass * c_arm * c_arm;
    a2 = hand.inertia + hand.mass * c_hand * c_hand + finger_inertia + finger_mass * link_length * link_length;
    m2 = hand.mass + finger_mass;
    h0 = (hand.mass * c_hand + finger_mass * link_length) * link_length;
    m11_const = a1 + a2 + m2 * link_length * link_length;
    const double m11 = m11_const + 2.0 * h0, m12 = a2 + h0;
    invweight0 = m11 / (m11 * a2 - m12 * m12);
    // MuJoCo's "refsafe": the time constant is at least two timesteps.
    const double tc = std::max(solref_timeconst, 2.0 * timestep);
    limit_k = 1.0 / (solimp_dmax * solimp_dmax * tc * tc * solref_dampratio * solref_dampratio);
    limit_b = 2.0 / (solimp_dmax * tc);
    hb = timestep * damping;
  }
};

/// The model of this section in MuJoCo's MJCF: capsules at MuJoCo's default density 1000, hinges
/// about z with damping 0.01, the wrist limited to ±160°, motors of gear 0.05 with controls
/// clipped to [-1, 1], timestep 0.02 (Euler), contacts disabled. loca.hpp never reads it; it is
/// what tests/test_reacher_mujoco.cpp and bench/bench_reacher.cpp load into MuJoCo to compare.
/// The floor, walls and targets are static and do not affect the dynamics, so they are left out.
inline const char* mujoco_model() {
  return R"(
<mujoco model="loca reacher">
  <compiler angle="degree"/>
  <option timestep="0.02" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.01"/>
    <motor gear="0.05" ctrlrange="-1 1" ctrllimited="true"/>
  </default>
  <worldbody>
    <body name="arm" pos="0 0 0.01">
      <joint name="shoulder"/>
      <geom name="arm" type="capsule" fromto="0 0 0 0.12 0 0" size="0.01"/>
      <body name="hand" pos="0.12 0 0">
        <joint name="wrist" limited="true" range="-160 160"/>
        <geom name="hand" type="capsule" fromto="0 0 0 0.1 0 0" size="0.01"/>
        <body name="finger" pos="0.12 0 0">
          <geom name="finger" type="sphere" size="0.01"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder"/>
    <motor name="wrist" joint="wrist"/>
  </actuator>
</mujoco>
)";
}

/// Finger (end effector) position: (l cos q1 + l cos(q1+q2), l sin q1 + l sin(q1+q2)).
inline Eigen::Vector2d finger(double q1, double q2) {
  const double q12 = q1 + q2;
  return {link_length * (std::cos(q1) + std::cos(q12)), link_length * (std::sin(q1) + std::sin(q12))};
}
inline Eigen::Vector2d finger(const Joints& s) { return finger(s.q1, s.q2); }
/// Wrist position (end of the arm link).
inline Eigen::Vector2d wrist(double q1) { return {link_length * std::cos(q1), link_length * std::sin(q1)}; }

/// Inverse kinematics: joint angles (q1, q2) that put the finger at `p`. `elbow` +1 picks the
/// solution with q2 >= 0 (counter-clockwise bend), -1 the one with q2 <= 0. Returns nothing when
/// the point is out of reach or needs |q2| beyond `max_wrist` (default: the wrist limit).
template <class D>
std::optional<Eigen::Vector2d> inverse_kinematics(const Eigen::MatrixBase<D>& point, int elbow,
                                                  double max_wrist = 160.0 * pi / 180.0) {
  const Eigen::Vector2d p = point;
  const double r2 = p.squaredNorm();
  // Law of cosines with equal links: |p|^2 = 2 l^2 (1 + cos q2).
  const double c2 = r2 / (2.0 * link_length * link_length) - 1.0;
  if (!(c2 >= -1.0 && c2 <= 1.0)) return std::nullopt;
  const double q2 = (elbow >= 0 ? 1.0 : -1.0) * std::acos(c2);
  if (std::abs(q2) > max_wrist) return std::nullopt;
  // The finger lies at angle q1 + q2/2 from the shoulder (the triangle is isosceles).
  const double q1 = std::atan2(p.y(), p.x()) - q2 / 2.0;
  return Eigen::Vector2d(q1, q2);
}

/// Kinetic energy 1/2 qd^T M(q) qd (J).
inline double kinetic_energy(const Model& m, const Joints& s) {
  const double c = std::cos(s.q2);
  const double m11 = m.m11_const + 2.0 * m.h0 * c, m12 = m.a2 + m.h0 * c, m22 = m.a2;
  return 0.5 * (m11 * s.qd1 * s.qd1 + 2.0 * m12 * s.qd1 * s.qd2 + m22 * s.qd2 * s.qd2);
}

namespace detail {
/// The 2x2 symmetric positive definite system M x = y solved through M = L^T D L with L unit
/// lower triangular, factored from the last joint as MuJoCo's tree factorisation does.
struct Ldl2 {
  double l, d1_inv, d2_inv;
  Ldl2(double m11, double m12, double m22) : l(m12 / m22), d1_inv(1.0 / (m11 - l * m12)), d2_inv(1.0 / m22) {}
  void solve(double y1, double y2, double& x1, double& x2) const {
    const double w1 = (y1 - l * y2) * d1_inv, w2 = y2 * d2_inv;
    x1 = w1;
    x2 = w2 - l * w1;
  }
};
}  // namespace detail

/// One physics step of `model.timestep` seconds with controls (u1, u2) (clipped to [-1, 1]).
/// The phases follow MuJoCo's mj_step with the Euler integrator.
inline void step(const Model& model, Joints& s, double u1, double u2) {
  // 1. Position-dependent terms: the mass matrix M(q2).
  const double sin2 = std::sin(s.q2), cos2 = std::cos(s.q2);
  const double m11 = model.m11_const + 2.0 * model.h0 * cos2;
  const double m12 = model.a2 + model.h0 * cos2;
  const double m22 = model.a2;

  // 2. Smooth forces: actuators on clipped controls, minus the bias (Coriolis and centrifugal;
  //    gravity along -z does no work on z hinges), minus the passive damping at the current rate.
  const double t1 = model.gear * std::clamp(u1, -1.0, 1.0) +
                    model.h0 * sin2 * (2.0 * s.qd1 * s.qd2 + s.qd2 * s.qd2) - model.damping * s.qd1;
  double t2 = model.gear * std::clamp(u2, -1.0, 1.0) - model.h0 * sin2 * s.qd1 * s.qd1 - model.damping * s.qd2;

  // 3. The wrist's soft limit, active only when the angle at the start of the step is past it.
  //    MuJoCo's constraint: impedance imp(|dist|), regulariser R, reference acceleration aref;
  //    the force is the exact solution of the one-row problem, F = max(0, (aref - J a0)/(A + R)).
  if (model.wrist_limited) {
    const double upper = model.wrist_range - s.q2, lower = s.q2 + model.wrist_range;
    if (upper < 0.0 || lower < 0.0) {
      const double dist = upper < 0.0 ? upper : lower;
      const double jac = upper < 0.0 ? -1.0 : 1.0;
      const detail::Ldl2 ldl(m11, m12, m22);
      double a01, a02;
      ldl.solve(t1, t2, a01, a02);                          // unconstrained acceleration M^-1 t
      const double A = m11 / (m11 * m22 - m12 * m12);       // (M^-1)_22 at the current q
      const double x = std::min(1.0, -dist / model.solimp_width);
      const double mid = model.solimp_mid, p = model.solimp_power;
      double y = 1.0;
      if (x < 1.0)
        y = x <= mid ? std::pow(x, p) / std::pow(mid, p - 1.0)
                     : 1.0 - std::pow(1.0 - x, p) / std::pow(1.0 - mid, p - 1.0);
      const double imp = model.solimp_dmin + y * (model.solimp_dmax - model.solimp_dmin);
      const double R = (1.0 - imp) / imp * model.invweight0;
      const double aref = -model.limit_b * jac * s.qd2 - model.limit_k * imp * dist;
      const double force = std::max(0.0, (aref - jac * a02) / (A + R));
      t2 += jac * force;
    }
  }

  // 4. Implicit damping: (M + h diag(b)) a = t.
  const detail::Ldl2 ldl(m11 + model.hb, m12, m22 + model.hb);
  double a1, a2;
  ldl.solve(t1, t2, a1, a2);

  // 5. Integrate velocities, then 6. positions with the new velocities.
  s.qd1 += model.timestep * a1;
  s.qd2 += model.timestep * a2;
  s.q1 += model.timestep * s.qd1;
  s.q2 += model.timestep * s.qd2;
}

}  // namespace reacher

// == loca::reacher rasteriser =================================================================
//
// The reacher's scene seen from its "fixed" camera (reacher.xml): at (0, 0, 0.75), looking straight
// down, vertical field of view 45 degrees. A point (x, y, z) lands at the continuous image
// coordinates
//     u = S/2 + f x / (0.75 - z),   v = S/2 - f y / (0.75 - z),   f = (S/2) / tan(22.5 deg)
// for an S x S image (column u, row v, row 0 at the top, +y up); pixel (i, j) covers
// [i, i+1) x [j, j+1), so its centre is (i + 0.5, j + 0.5). Round things (capsules, spheres)
// project with the silhouette radius f r / sqrt(d^2 - r^2), d the depth of their centre.
//
// Coverage rule: without anti-aliasing a pixel belongs to a shape when its centre lies inside
// the shape's projection or on its boundary (distance to the capsule's segment <= radius).
// With anti-aliasing the same rule is applied to 4 x 4 sample points at ((i + (a+0.5)/4),
// (j + (b+0.5)/4)) and the pixel's colour is blended with weight (samples inside)/16.
//
// Layers, from the bottom: the floor (four checker quadrants with a radial light falloff and a
// brighter rim where the walls are reflected), the walls seen edge-on at the border, then the arm
// and hand capsules (radius 0.01, about 2 px wide at 64 px) and the finger sphere, then the two
// targets (spheres of radius 0.05 at z = 0.01, drawn over the arm because they are taller: colour
// from (255,163,163) at the centre to (200,90,90) at the rim) and the base at the image centre.
// Choice: flat colours for the arm, the finger and the base; the floor's falloff and rim were
// fitted to MuJoCo 2.2.2's renders in shared/reference/ (the spotlight of dm_control's scene).
//
// Speed: everything but the arm is static, so a Renderer computes the floor, walls, targets and
// base once, with a per-pixel visibility mask of the top layer; a frame is one copy of that
// background and the arm's three shapes drawn inside their bounding boxes.
//
//     loca::reacher::Renderer<64> renderer;                     // 64 x 64, anti-aliased
//     std::array<std::uint8_t, 64 * 64 * 3> rgb;
//     renderer.render(joints, rgb.data());                       // or a Canvas with a stride

namespace reacher {

/// Positions of the LoCA targets: radius 0.15 at angles pi/4 (T1, up-right) and 5pi/4 (T2).
inline constexpr double target_offset = 0.15 * 0.70710678118654752440;  // 0.106066...
inline constexpr double target_radius = 0.05;
inline constexpr double target_height = 0.01;  ///< z of the targets' centres
inline constexpr double base_radius = 0.011;   ///< the base cylinder, z from 0 to 0.02
inline constexpr double base_top = 0.02;
inline constexpr double floor_half_size = 0.3;
inline Eigen::Vector2d target_t1() { return {target_offset, target_offset}; }
inline Eigen::Vector2d target_t2() { return {-target_offset, -target_offset}; }

/// A caller-owned RGB8 canvas: `width` x `height` pixels, row 0 at the top, `stride` bytes from
/// one row to the next (at least 3 * width).
struct Canvas {
  std::uint8_t* pixels = nullptr;
  int width = 0, height = 0;
  std::ptrdiff_t stride = 0;
  std::uint8_t* row(int y) const { return pixels + static_cast<std::ptrdiff_t>(y) * stride; }
  image::View view() const { return {pixels, width, height, stride}; }
};

/// An 8-bit colour kept in doubles for blending.
struct Colour {
  double r, g, b;
};

/// Colours of the scene (reacher.xml's materials as MuJoCo renders them; the floor's from a fit to
/// MuJoCo's renders, tests/data/reacher).
namespace palette {
inline constexpr Colour arm{204, 168, 114};
inline constexpr Colour finger{255, 176, 91};
inline constexpr Colour base{197, 255, 255};  // Choice: MuJoCo's lit colour of the base
inline constexpr Colour wall{40, 66, 92};
inline constexpr Colour target_centre{255, 163, 163};
inline constexpr Colour target_rim{200, 90, 90};
/// Floor quadrants at the image centre; +x-y and -x+y are dark, the other two light.
inline constexpr Colour floor_dark{43.9, 89.6, 133.5};
inline constexpr Colour floor_light{88.4, 131.2, 176.7};
}  // namespace palette

inline constexpr double camera_height = 0.75;
inline constexpr double camera_tan_half_fovy = 0.41421356237309504880;  // tan(22.5 degrees)

/// Focal length in pixels of an image with `size` rows.
constexpr double focal_length(int size) { return 0.5 * size / camera_tan_half_fovy; }

/// Continuous image coordinates (u, v) of the world point (x, y, z) in a `size` x `size` image.
inline Eigen::Vector2d project(double x, double y, double z, int size) {
  const double k = focal_length(size) / (camera_height - z);
  return {0.5 * size + k * x, 0.5 * size - k * y};
}

/// Radius in pixels of the silhouette of a sphere (or of a capsule, across its axis) of radius r
/// whose centre lies at height z below the camera.
inline double projected_radius(double r, double z, int size) {
  const double d = camera_height - z;
  return focal_length(size) * r / std::sqrt(d * d - r * r);
}

namespace detail {
/// Colour of the static scene at image point (u, v); `top` tells whether the point lies on the
/// top layer (a target or the base) that hides the arm.
inline Colour static_scene(double u, double v, int size, bool& top) {
  top = false;
  // Targets: a colour gradient over the disc, centre to rim.
  const double rt = projected_radius(target_radius, target_height, size);
  for (const double sign : {1.0, -1.0}) {
    const Eigen::Vector2d c = project(sign * target_offset, sign * target_offset, target_height, size);
    const double rho2 = ((u - c.x()) * (u - c.x()) + (v - c.y()) * (v - c.y())) / (rt * rt);
    if (rho2 <= 1.0) {
      top = true;
      // Choice: a smooth profile fitted to MuJoCo's render: green and blue fall from the centre's
      // value to the rim's as (1 - rho^2)^2.5, red follows green in the rim's ratio up to 255.
      const double w = std::pow(1.0 - rho2, 2.5);
      const double g = palette::target_rim.g + (palette::target_centre.g - palette::target_rim.g) * w;
      return {std::min(255.0, g * palette::target_rim.r / palette::target_rim.g), g, g};
    }
  }
  // The base: the top of the cylinder at the origin.
  const double rb = focal_length(size) * base_radius / (camera_height - base_top);
  const double half = 0.5 * size;
  if ((u - half) * (u - half) + (v - half) * (v - half) <= rb * rb) {
    top = true;
    return palette::base;
  }
  // The floor (z = 0) and, outside it, the walls seen edge-on.
  const double k = camera_height / focal_length(size);
  const double x = (u - half) * k, y = (half - v) * k;
  if (std::abs(x) > floor_half_size || std::abs(y) > floor_half_size) return palette::wall;
  const bool dark = (x > 0.0) != (y > 0.0);
  const double r2 = x * x + y * y;
  // Radial falloff of the light, fitted per quadrant colour (residual about 1 unit).
  double shade = dark ? 1.0 - 3.14 * r2 + 11.35 * r2 * r2 : 1.0 - 3.82 * r2 + 16.34 * r2 * r2;
  // Within 2 cm of an edge the floor reflects the lit wall: brighter, most at the edge's middle.
  const double rim = 0.02;
  double gain = 1.0;
  if (floor_half_size - std::abs(y) < rim) gain = std::max(gain, 1.12 + 0.46 * std::exp(-std::abs(x) / 0.04));
  if (floor_half_size - std::abs(x) < rim) gain = std::max(gain, 1.12 + 0.46 * std::exp(-std::abs(y) / 0.04));
  shade *= gain;
  const Colour& c = dark ? palette::floor_dark : palette::floor_light;
  return {c.r * shade, c.g * shade, c.b * shade};
}

inline std::uint8_t to_byte(double v) { return static_cast<std::uint8_t>(std::clamp(v, 0.0, 255.0) + 0.5); }
}  // namespace detail

/// Renders the reacher scene into S x S RGB8 canvases. Size is the image size (16 or more; 32,
/// 64, 84 and 128 are the usual ones); AntiAlias selects 4 x 4 supersampling.
template <int Size = 64, bool AntiAlias = true>
class Renderer {
  static_assert(Size >= 16 && Size <= 4096, "reacher::Renderer: the image size must lie in [16, 4096] pixels");

 public:
  static constexpr int size = Size;
  static constexpr bool anti_aliasing = AntiAlias;
  static constexpr int subsamples = AntiAlias ? 4 : 1;  ///< sample points per pixel and axis
  static constexpr std::size_t bytes = static_cast<std::size_t>(Size) * Size * 3;

  /// Computes the static layers (about a millisecond at 64 x 64).
  Renderer() : background_(bytes), visible_(static_cast<std::size_t>(Size) * Size) {
    constexpr int n = subsamples;
    for (int y = 0; y < Size; ++y)
      for (int x = 0; x < Size; ++x) {
        double r = 0, g = 0, b = 0;
        int on_top = 0;
        for (int sy = 0; sy < n; ++sy)
          for (int sx = 0; sx < n; ++sx) {
            bool top = false;
            const Colour c = detail::static_scene(x + (sx + 0.5) / n, y + (sy + 0.5) / n, Size, top);
            r += c.r;
            g += c.g;
            b += c.b;
            on_top += top ? 1 : 0;
          }
        std::uint8_t* p = &background_[(static_cast<std::size_t>(y) * Size + x) * 3];
        p[0] = detail::to_byte(r / (n * n));
        p[1] = detail::to_byte(g / (n * n));
        p[2] = detail::to_byte(b / (n * n));
        visible_[static_cast<std::size_t>(y) * Size + x] = detail::to_byte(255.0 * (n * n - on_top) / (n * n));
      }
  }

  /// The static layers alone (floor, walls, targets, base).
  image::View background() const { return {background_.data(), Size, Size, 3 * Size}; }

  /// Draws the scene with the arm at joint angles (s.q1, s.q2) into `out` (Size x Size).
  void render(const Joints& s, const Canvas& out) const {
    if (out.pixels == nullptr || out.width != Size || out.height != Size || out.stride < 3 * Size)  // message built only then
      throw Error("reacher::Renderer::render: the canvas must be " + std::to_string(Size) + " x " + std::to_string(Size) +
                  " with a stride of at least " + std::to_string(3 * Size));
    // 1. The static layers, copied.
    if (out.stride == 3 * Size) {
      std::memcpy(out.pixels, background_.data(), bytes);
    } else {
      for (int y = 0; y < Size; ++y)
        std::memcpy(out.row(y), &background_[static_cast<std::size_t>(y) * 3 * Size], 3 * Size);
    }
    // 2. The arm's key points projected at the height of its axis.
    const double c1 = std::cos(s.q1), s1 = std::sin(s.q1), c12 = std::cos(s.q1 + s.q2), s12 = std::sin(s.q1 + s.q2);
    const Eigen::Vector2d shoulder = project(0.0, 0.0, arm_height, Size);
    const Eigen::Vector2d wrist = project(link_length * c1, link_length * s1, arm_height, Size);
    const Eigen::Vector2d hand_end =
        project(link_length * c1 + hand_length * c12, link_length * s1 + hand_length * s12, arm_height, Size);
    const Eigen::Vector2d tip =
        project(link_length * (c1 + c12), link_length * (s1 + s12), arm_height, Size);
    const double r = projected_radius(link_radius, arm_height, Size);
    // 3. Arm capsule, hand capsule, finger sphere, each hidden where the top layer covers it.
    draw_capsule(out, shoulder, wrist, r, palette::arm);
    draw_capsule(out, wrist, hand_end, r, palette::arm);
    draw_capsule(out, tip, tip, r, palette::finger);
  }
  void render(const Joints& s, std::uint8_t* rgb) const { render(s, Canvas{rgb, Size, Size, 3 * Size}); }

 private:
  /// Blends `colour` over the pixels covered by the capsule of radius r around segment a-b.
  void draw_capsule(const Canvas& out, const Eigen::Vector2d& a, const Eigen::Vector2d& b, double r,
                    const Colour& colour) const {
    const int x0 = std::max(0, static_cast<int>(std::floor(std::min(a.x(), b.x()) - r)));
    const int x1 = std::min(Size - 1, static_cast<int>(std::floor(std::max(a.x(), b.x()) + r)));
    const int y0 = std::max(0, static_cast<int>(std::floor(std::min(a.y(), b.y()) - r)));
    const int y1 = std::min(Size - 1, static_cast<int>(std::floor(std::max(a.y(), b.y()) + r)));
    const double dx = b.x() - a.x(), dy = b.y() - a.y(), len2 = dx * dx + dy * dy;
    const double inv_len2 = len2 > 0.0 ? 1.0 / len2 : 0.0, r2 = r * r;
    const auto dist2 = [&](double px, double py) {  // squared distance from (px, py) to the segment
      const double t = std::clamp(((px - a.x()) * dx + (py - a.y()) * dy) * inv_len2, 0.0, 1.0);
      const double ex = px - a.x() - t * dx, ey = py - a.y() - t * dy;
      return ex * ex + ey * ey;
    };
    const std::uint8_t cr = detail::to_byte(colour.r), cg = detail::to_byte(colour.g), cb = detail::to_byte(colour.b);
    for (int y = y0; y <= y1; ++y) {
      std::uint8_t* row = out.row(y);
      const std::uint8_t* vis = &visible_[static_cast<std::size_t>(y) * Size];
      for (int x = x0; x <= x1; ++x) {
        if (vis[x] == 0) continue;
        const double d2 = dist2(x + 0.5, y + 0.5);
        std::uint8_t* p = row + 3 * x;
        if constexpr (!AntiAlias) {
          if (d2 > r2) continue;
          p[0] = cr;
          p[1] = cg;
          p[2] = cb;
        } else {
          // A pixel whose centre is farther than r + sqrt(1/2) from the segment has no sample
          // inside; one nearer than r - sqrt(1/2) has all of them inside.
          constexpr double half_diagonal = 0.70710678118654752440;
          if (d2 > (r + half_diagonal) * (r + half_diagonal)) continue;
          double cover = 1.0;
          if (r <= half_diagonal || d2 > (r - half_diagonal) * (r - half_diagonal)) {
            int inside = 0;
            for (int sy = 0; sy < subsamples; ++sy)
              for (int sx = 0; sx < subsamples; ++sx)
                inside += dist2(x + (sx + 0.5) / subsamples, y + (sy + 0.5) / subsamples) <= r2 ? 1 : 0;
            if (inside == 0) continue;
            cover = static_cast<double>(inside) / (subsamples * subsamples);
          }
          const double w = cover * vis[x] / 255.0;
          p[0] = detail::to_byte(p[0] + w * (colour.r - p[0]));
          p[1] = detail::to_byte(p[1] + w * (colour.g - p[1]));
          p[2] = detail::to_byte(p[2] + w * (colour.b - p[2]));
        }
      }
    }
  }

  std::vector<std::uint8_t> background_;  // Size x Size x 3: floor, walls, targets, base
  std::vector<std::uint8_t> visible_;     // Size x Size: 255 where nothing of the top layer hides the arm
};

}  // namespace reacher

// == loca::ReacherLoCA ========================================================================
//
// ReacherLoCA (Section 4 and Appendix B of the paper): the reacher arm with two
// fixed targets, T1 up-right and T2 down-left, and a one-way zone around T1.
//   - Reward per physics step: r_T1 [d1 <= 0.06] + 2 [d2 <= 0.06], d the distance from the finger
//     to a target's centre (0.06 = target radius + finger radius); r_T1 = 4 in task A, 1 in task B.
//     A decision repeats its action for `action_repeat` physics steps and returns the sum; the
//     reward of a physics step is read after it (after the undo rule below), as dm_control does.
//   - Targets at radius 0.15, angles pi/4 and 5pi/4. Choice: exactly 0.15 / sqrt(2) = 0.1060660
//     per coordinate (0.106066 rounded).
//   - T1-zone: the finger within 0.1 of T1. A physics step that would take the finger from inside
//     the zone to outside is undone: position and velocity stay as before it. Choice: distances
//     equal to a radius count as inside (zone and reward discs are closed).
//   - Episodes last 1000 physics steps (500 decisions): the last one is `truncated`; no step is
//     ever `terminated` (the targets are terminals only in the LoCA sense). Undiscounted.
//   - Initial states, at rest: phases 1 and 3, q1 ~ U(-pi, pi) and q2 ~ U(-w, w); evaluation, the
//     same redrawn while the finger is in the T1-zone. Choice: w is the wrist limit, 160 degrees =
//     2.7925268 rad. Phase 2: the finger uniform over the T1-zone's disc
//     (each try draws x, y uniform over the enclosing square, then the elbow's side by a fair coin;
//     redrawn when outside the disc or out of the arm's reach within the wrist limit), the angles
//     by inverse kinematics. Choice: both elbow sides, with probability 1/2 each. Choice: the
//     whole disc, as Table B.1 of the paper says ("uniform distribution over states within
//     T1-zone"); the authors' code draws the finger in one quadrant of it.
//     Choice: Start::top_terminal uses the evaluation distribution (the paper defines no
//     top-terminal region for this domain).
//   - Observation, chosen at compile time. Choice: the state vector is dm_control's reacher
//     observation extended to two targets, (q1, q2, q1', q2', T1 - finger (x, y), T2 - finger
//     (x, y)), an Eigen::Matrix<double, 8, 1>; angles not wrapped. Pixels: a
//     std::array<std::uint8_t, S * S * 3>, row-major, row 0 at the top, RGB interleaved (HWC), as
//     dm_control's render returns them. Choice: anti-aliased by default (MuJoCo renders with
//     multisampling).
//   - All randomness comes from the Rng passed to reset(); the dynamics are deterministic.
//
//     loca::ReacherLoCA<> env;                                   // state vector, action repeat 2
//     struct Pixels : loca::ReacherDefaults { static constexpr auto observation = loca::ReacherObservation::pixels; };
//     loca::ReacherLoCA<Pixels> seen;                            // 64 x 64 x 3 frames
//     loca::Rng rng(1);
//     auto obs = env.reset(loca::Start::phase1, rng);
//     auto r = env.step(Eigen::Vector2d(0.3, -1.0), rng);       // r.reward, r.truncated

enum class ReacherObservation : std::uint8_t { state = 0, pixels = 1 };

struct ReacherDefaults {
  static constexpr int action_repeat = 2;      ///< physics steps per decision
  static constexpr int episode_steps = 1000;   ///< physics steps per episode (20 s)
  static constexpr int image_size = 64;        ///< pixels per side of the pixel observation
  static constexpr ReacherObservation observation = ReacherObservation::state;
  static constexpr bool anti_aliasing = true;  ///< 4 x 4 supersampling of the pixel observation
};

template <class Config = ReacherDefaults>
class ReacherLoCA {
  static_assert(Config::action_repeat >= 1, "ReacherLoCA: Config::action_repeat must be at least 1");
  static_assert(Config::episode_steps >= 1, "ReacherLoCA: Config::episode_steps must be at least 1");
  static_assert(Config::episode_steps % Config::action_repeat == 0,
                "ReacherLoCA: Config::episode_steps must be a multiple of Config::action_repeat");
  static_assert(Config::image_size >= 16 && Config::image_size <= 1024,
                "ReacherLoCA: Config::image_size must lie in [16, 1024] (32, 64, 84 and 128 are the usual ones)");
  static_assert(Config::observation == ReacherObservation::state || Config::observation == ReacherObservation::pixels,
                "ReacherLoCA: Config::observation must be ReacherObservation::state or ::pixels");

 public:
  using config = Config;
  static constexpr bool pixels = Config::observation == ReacherObservation::pixels;
  static constexpr int image_size = Config::image_size;
  static constexpr int action_repeat = Config::action_repeat;
  static constexpr int episode_steps = Config::episode_steps;
  static constexpr int decisions_per_episode = Config::episode_steps / Config::action_repeat;
  using Renderer = reacher::Renderer<Config::image_size, Config::anti_aliasing>;
  using StateVector = Eigen::Matrix<double, 8, 1>;
  using Frame = std::array<std::uint8_t, static_cast<std::size_t>(Config::image_size) * Config::image_size * 3>;
  using Observation = std::conditional_t<pixels, Frame, StateVector>;
  using Action = Eigen::Vector2d;  ///< controls (u1, u2), clipped to [-1, 1] by the motors
  using State = reacher::Joints;

  static constexpr double zone_radius = 0.1;
  static constexpr double reward_radius = reacher::target_radius + reacher::link_radius;  // 0.06

  explicit ReacherLoCA(const reacher::Model& model = reacher::Model()) : model_(model) {
    if constexpr (pixels) renderer_ = std::make_shared<const Renderer>();
  }

  static constexpr double discount() { return 1.0; }
  /// No return exceeds it: the better target's reward on every physics step (the two reward
  /// discs are far apart, so the finger is never in both).
  static constexpr double largest_return(Task task) { return largest_terminal_reward(task) * Config::episode_steps; }
  Task task() const { return task_; }
  void set_task(Task t) { task_ = t; }
  State state() const { return joints_; }
  const reacher::Model& model() const { return model_; }
  int steps_in_episode() const { return steps_; }  ///< physics steps since the reset
  /// Whether the last step ended the episode (at its time limit; ReacherLoCA has no terminals).
  bool episode_ended() const { return steps_ >= Config::episode_steps; }

  template <class D>
  static bool in_t1_zone(const Eigen::MatrixBase<D>& finger) {
    return (finger - reacher::target_t1()).squaredNorm() <= zone_radius * zone_radius;
  }
  static bool in_t1_zone(const State& s) { return in_t1_zone(reacher::finger(s)); }

  /// Reward of one physics step that ends with the finger at `f`.
  template <class D>
  static double step_reward(Task task, const Eigen::MatrixBase<D>& f) {
    const double r2 = reward_radius * reward_radius;
    return ((f - reacher::target_t1()).squaredNorm() <= r2 ? terminal_reward(task, Terminal::T1) : 0.0) +
           ((f - reacher::target_t2()).squaredNorm() <= r2 ? terminal_reward(task, Terminal::T2) : 0.0);
  }

  /// Draws an initial state from `start` (q' = 0).
  State sample_start(Start start, Rng& rng) const {
    State s;
    if (start == Start::phase2) {
      for (;;) {
        const double dx = rng.uniform(-zone_radius, zone_radius), dy = rng.uniform(-zone_radius, zone_radius);
        const Eigen::Vector2d p = reacher::target_t1() + Eigen::Vector2d(dx, dy);
        const bool elbow_up = rng.bernoulli(0.5);
        if (!in_t1_zone(p)) continue;
        const auto q = reacher::inverse_kinematics(p, elbow_up ? 1 : -1, model_.wrist_range);
        if (!q) continue;
        s.q1 = (*q)(0);
        s.q2 = (*q)(1);
        if (in_t1_zone(s)) return s;  // rounding could put a boundary point outside
      }
    }
    for (;;) {
      s.q1 = rng.uniform(-reacher::pi, reacher::pi);
      s.q2 = rng.uniform(-model_.wrist_range, model_.wrist_range);
      if (start == Start::phase1 || start == Start::phase3 || !in_t1_zone(s)) return s;
    }
  }

  Observation reset(Start start, Rng& rng) { return reset_to(sample_start(start, rng)); }

  /// Puts the arm in state `s` and starts an episode (tests, the CLI, planners).
  Observation reset_to(const State& s) {
    joints_ = s;
    steps_ = 0;
    return observe();
  }

  StepResult<Observation> step(const Action& action, Rng&) {
    LOCA_ASSERT(steps_ < Config::episode_steps, "ReacherLoCA::step called after the episode ended; call reset");
    detail::require(std::isfinite(action(0)) && std::isfinite(action(1)),
                    "ReacherLoCA::step: the action must be finite");
    StepResult<Observation> r;
    for (int k = 0; k < Config::action_repeat && steps_ < Config::episode_steps; ++k) {
      r.reward += physics_step(action(0), action(1));
      ++steps_;
    }
    r.truncated = steps_ >= Config::episode_steps;
    r.observation = observe();
    return r;
  }

  /// One physics step with the T1-zone's undo rule; returns its reward. Does not count steps.
  double physics_step(double u1, double u2) {
    const State before = joints_;
    const bool inside = in_t1_zone(before);
    reacher::step(model_, joints_, u1, u2);
    Eigen::Vector2d f = reacher::finger(joints_);
    if (inside && !in_t1_zone(f)) {
      joints_ = before;  // the one-way zone: the step is undone
      f = reacher::finger(joints_);
    }
    return step_reward(task_, f);
  }

  Observation observe() const {
    Observation o;
    if constexpr (pixels) {
      renderer_->render(joints_, o.data());
    } else {
      const Eigen::Vector2d f = reacher::finger(joints_);
      const Eigen::Vector2d d1 = reacher::target_t1() - f, d2 = reacher::target_t2() - f;
      o << joints_.q1, joints_.q2, joints_.qd1, joints_.qd2, d1.x(), d1.y(), d2.x(), d2.y();
    }
    return o;
  }

  template <class Ar>
  void io(Ar& ar) {
    ar(model_.timestep, model_.damping, model_.gear, model_.wrist_limited, model_.wrist_range, model_.density,
       model_.solref_timeconst, model_.solref_dampratio, model_.solimp_dmin, model_.solimp_dmax, model_.solimp_width,
       model_.solimp_mid, model_.solimp_power);
    if constexpr (is_loading<Ar>) model_.update();
    ar(task_, joints_, steps_);
  }

 private:
  reacher::Model model_;
  Task task_ = Task::A;
  State joints_{};
  int steps_ = Config::episode_steps;  // no episode until reset
  std::shared_ptr<const Renderer> renderer_;  // pixel observations only; immutable, shared by copies
};

// == loca::reacher oracle =====================================================================
//
// A baseline for "fraction of optimal": the best return a planner with the true simulator finds
// from a start state, averaged over evaluation starts. It is a LOWER bound on the optimal return:
// the planner searches a family of policies, not all action sequences.
//
// The family: an optional bang-bang opening (per joint: full torque of one sign for `push`
// decisions, then the opposite sign for `brake` decisions), then a computed-torque PD law towards
// a joint-space goal, saturated by the motors. Both act at the agent's decision rate (one action
// per action_repeat physics steps):
//     a* = kp (q_goal - q) - kd q',   u = clip((M(q) a* + c(q, q') + b q') / gear, -1, 1).
// The goal is a point near the target that pays most in the task (in task B, T1 too), reached
// with either elbow and either way round the shoulder. The search, every candidate rolled out for
// the whole episode on the true dynamics (T1-zone included) and stopped as soon as it can no
// longer beat the best so far:
//   1. a grid: targets x 3 goal offsets towards the start x 2 elbows x 2 windings x 4 gains;
//   2. `refinements` random perturbations of the best offset and gains;
//   3. `openings` random bang-bang openings (push and brake of 0 to 19 decisions per joint)
//      in front of the best controller.
// Being a lower bound, the fractions of it that agents reach may slightly exceed 1.
//
//     auto r = loca::reacher::oracle_return(loca::Task::A, 100, /*seed*/ 1);  // r.mean, r.stderr_
//     auto plan = loca::reacher::oracle_plan(env, env.state(), env.task());
//     for (int k = 0; k < 500; ++k) env.step(plan.action(k, env.model(), env.state()), rng);

namespace reacher {

/// A saturating computed-torque PD controller towards joint angles (goal_q1, goal_q2).
struct OracleController {
  double goal_q1 = 0.0, goal_q2 = 0.0, kp = 400.0, kd = 40.0;

  Eigen::Vector2d operator()(const Model& m, const Joints& s) const {
    const double sin2 = std::sin(s.q2), cos2 = std::cos(s.q2);
    const double m11 = m.m11_const + 2.0 * m.h0 * cos2, m12 = m.a2 + m.h0 * cos2, m22 = m.a2;
    const double a1 = kp * (goal_q1 - s.q1) - kd * s.qd1, a2 = kp * (goal_q2 - s.q2) - kd * s.qd2;
    const double t1 = m11 * a1 + m12 * a2 - m.h0 * sin2 * (2.0 * s.qd1 * s.qd2 + s.qd2 * s.qd2) + m.damping * s.qd1;
    const double t2 = m12 * a1 + m22 * a2 + m.h0 * sin2 * s.qd1 * s.qd1 + m.damping * s.qd2;
    return {std::clamp(t1 / m.gear, -1.0, 1.0), std::clamp(t2 / m.gear, -1.0, 1.0)};
  }
};

struct OracleParams {
  int refinements = 24;           ///< stage 2: perturbations of the best controller
  int openings = 1000;            ///< stage 3: random bang-bang openings tried
  std::uint64_t search_seed = 0;  ///< seed of stages 2 and 3 (the planner is deterministic given it)
  static constexpr const char* struct_name = "reacher::OracleParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = OracleParams;
    f(field("refinements", &P::refinements, {0, 1e6}, "perturbations of the best controller"));
    f(field("openings", &P::openings, {0, 1e9}, "random bang-bang openings tried"));
    f(field("search_seed", &P::search_seed, {0, 1.8446744073709552e19}, "seed of the refinements and openings"));
  }
  void validate() const { validate_fields(*this); }
};

/// The planner's policy for one episode: a bang-bang opening, then the controller.
struct OraclePlan {
  OracleController controller;
  std::array<int, 2> sign{1, 1};   ///< torque sign of the push, per joint
  std::array<int, 2> push{0, 0};   ///< decisions of full torque `sign`, per joint
  std::array<int, 2> brake{0, 0};  ///< then decisions of full torque -sign
  double expected_return = 0.0;    ///< the return of this plan from the start it was made for
  int rollouts = 0;                ///< rollouts the search made

  /// The action of decision k (0-based) of the episode in state s.
  Eigen::Vector2d action(int k, const Model& m, const Joints& s) const {
    Eigen::Vector2d u = controller(m, s);
    for (int j = 0; j < 2; ++j) {
      if (k < push[j]) u(j) = sign[j];
      else if (k < push[j] + brake[j]) u(j) = -sign[j];
    }
    return u;
  }
};

struct OracleResult {
  double mean = 0.0;     ///< mean return over the evaluation starts
  double stderr_ = 0.0;  ///< standard error of the mean
  int episodes = 0;
  std::int64_t rollouts = 0;  ///< planner rollouts in all
};

namespace detail {
/// Config with the state-vector observation.
template <class Config>
struct WithStateObservation : Config {
  static constexpr ReacherObservation observation = ReacherObservation::state;
};

/// Return of one episode of `plan` from `start`, or a value not above `beat` as soon as the
/// episode can no longer exceed `beat`.
template <class Env>
double oracle_rollout(Env& env, const OraclePlan& plan, const Joints& start, double beat) {
  env.reset_to(start);
  Rng unused(0);
  const double best_step = terminal_reward(env.task(), top_terminal(env.task()));
  double g = 0.0;
  for (int k = 0; k < Env::decisions_per_episode; ++k) {
    g += env.step(plan.action(k, env.model(), env.state()), unused).reward;
    if (g + best_step * (Env::episode_steps - env.steps_in_episode()) <= beat) return g;
  }
  return g;
}
}  // namespace detail

/// Searches the policy family for the best return from `start` in `task` (the environment's
/// model and configuration are used; its state is not touched).
template <class Config = ReacherDefaults>
OraclePlan oracle_plan(const ReacherLoCA<Config>& prototype, const Joints& start, Task task,
                       const OracleParams& params = {}) {
  ReacherLoCA<detail::WithStateObservation<Config>> env(prototype.model());  // rollouts need no pixels
  env.set_task(task);
  OraclePlan best;
  best.expected_return = -1.0;
  int rollouts = 0;
  const auto consider = [&](const OraclePlan& plan) {
    const double g = detail::oracle_rollout(env, plan, start, best.expected_return);
    ++rollouts;
    if (g > best.expected_return) {
      best = plan;
      best.expected_return = g;
    }
  };
  // A controller for the goal `offset` metres from target `t` towards the start, reached with
  // `elbow`, the shoulder turning the short way (winding 0) or the long way (winding 1).
  const Eigen::Vector2d from = finger(start);
  struct Candidate {
    Eigen::Vector2d target;
    double offset, kp, zeta;
    int elbow, winding;
  };
  const auto controller = [&](const Candidate& c, OracleController& out) {
    const Eigen::Vector2d dir = from - c.target;
    const double n = dir.norm();
    const Eigen::Vector2d goal = n > 1e-9 ? Eigen::Vector2d(c.target + c.offset * dir / n) : c.target;
    const auto q = inverse_kinematics(goal, c.elbow, env.model().wrist_range);
    if (!q) return false;
    double q1 = (*q)(0) + 2.0 * pi * std::round((start.q1 - (*q)(0)) / (2.0 * pi));  // the nearest turn
    if (c.winding == 1) q1 += q1 > start.q1 ? -2.0 * pi : 2.0 * pi;
    out = {q1, (*q)(1), c.kp, 2.0 * c.zeta * std::sqrt(c.kp)};
    return true;
  };
  Candidate best_c{Eigen::Vector2d::Zero(), 0.0, 0.0, 1.0, 1, 0};
  const auto try_candidate = [&](const Candidate& c) {
    OraclePlan plan;
    if (!controller(c, plan.controller)) return;
    const double before = best.expected_return;
    consider(plan);
    if (best.expected_return > before) best_c = c;
  };
  // 1. The grid.
  std::vector<Eigen::Vector2d> targets{top_terminal(task) == Terminal::T1 ? target_t1() : target_t2()};
  if (task == Task::B) targets.push_back(target_t1());
  for (const auto& t : targets)
    for (const double offset : {0.0, 0.02, 0.04})
      for (const int elbow : {1, -1})
        for (const int winding : {0, 1})
          for (const double kp : {150.0, 300.0, 600.0, 1200.0}) try_candidate({t, offset, kp, 1.0, elbow, winding});
  LOCA_ASSERT(best.expected_return >= 0.0, "oracle_plan: no candidate reached a target");
  // 2. Perturbations of the best goal offset and gains.
  Rng rng(params.search_seed);
  for (int i = 0; i < params.refinements; ++i) {
    Candidate c = best_c;
    c.offset = std::clamp(c.offset + rng.uniform(-0.01, 0.01), 0.0, 0.055);
    c.kp = std::clamp(c.kp * std::exp(rng.uniform(-0.3, 0.3)), 50.0, 5000.0);
    c.zeta = std::clamp(c.zeta * std::exp(rng.uniform(-0.2, 0.2)), 0.5, 2.0);
    try_candidate(c);
  }
  // 3. Bang-bang openings in front of the best controller.
  const OracleController ctl = best.controller;
  for (int i = 0; i < params.openings; ++i) {
    OraclePlan plan;
    plan.controller = ctl;
    for (int j = 0; j < 2; ++j) {
      plan.sign[j] = rng.bernoulli(0.5) ? 1 : -1;
      plan.push[j] = rng.integer(20);
      plan.brake[j] = rng.integer(20);
    }
    consider(plan);
  }
  best.rollouts = rollouts;
  return best;
}

/// Mean planner return (and its standard error) over `episodes` starts drawn from the evaluation
/// distribution with Rng(seed), in `task`, on the default ReacherLoCA.
template <class Config = ReacherDefaults>
OracleResult oracle_return(Task task, int episodes, std::uint64_t seed, const OracleParams& params = {}) {
  loca::detail::require(episodes >= 1, "reacher::oracle_return: episodes must be at least 1");
  ReacherLoCA<Config> env;
  Rng rng(seed);
  std::vector<double> g;
  OracleResult out;
  for (int i = 0; i < episodes; ++i) {
    const Joints start = env.sample_start(Start::evaluation, rng);
    const auto plan = oracle_plan(env, start, task, params);
    g.push_back(plan.expected_return);
    out.rollouts += plan.rollouts;
  }
  out.episodes = episodes;
  out.mean = std::accumulate(g.begin(), g.end(), 0.0) / episodes;
  double ss = 0.0;
  for (double x : g) ss += (x - out.mean) * (x - out.mean);
  out.stderr_ = episodes > 1 ? std::sqrt(ss / (episodes - 1) / episodes) : 0.0;
  return out;
}

}  // namespace reacher

// == loca::tabular ============================================================================
//
// The tabular methods of Section 3 and Appendix A of the paper, for any environment whose observation is a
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
// model update below applied to every stored entry; entries never seen are exactly 0.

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
  static constexpr const char* struct_name = "TabularModelParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = TabularModelParams;
    f(field("alpha", &P::alpha, {0, 1, true}, "model step size"));
    f(field("epsilon", &P::epsilon, {0, 1}, "exploration of the epsilon-greedy behaviour"));
    f(field("initial_value", &P::initial_value, detail::finite, "V at the start (optimistic)"));
    f(field("initial_reward", &P::initial_reward, detail::finite, "the reward model at the start (optimistic)"));
  }
  void validate() const { validate_fields(*this); }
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
      double best = -std::numeric_limits<double>::infinity();
      for (double v : q) best = std::max(best, v);  // NaN never wins
      const std::size_t before = best_.size();
      for (int a = 0; a < actions; ++a)
        if (q[static_cast<std::size_t>(a)] == best) best_.push_back(a);
      if (best_.size() == before)  // every value NaN: all actions tie
        for (int a = 0; a < actions; ++a) best_.push_back(a);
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
/// Index of the maximum of q(0..n-1) with uniform tie-breaking. NaN values never win; when all
/// are NaN (a diverged learner) every action is tied, so a diverged run keeps going instead of
/// crashing.
template <class Q>
int argmax_random_ties(int n, Rng& rng, Q&& q) {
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
  if (count == 0) return rng.integer(n);
  return ties[static_cast<std::size_t>(count == 1 ? 0 : rng.integer(count))];
}
template <class Q>
int epsilon_greedy(int n, double epsilon, Rng& rng, Q&& q) {
  if (epsilon > 0.0 && rng.uniform() < epsilon) return rng.integer(n);
  return argmax_random_ties(n, rng, q);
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

constexpr auto enum_names(Trace) {
  return std::array{Named<Trace>{Trace::dutch, "dutch"}, Named<Trace>{Trace::accumulating, "accumulating"},
                    Named<Trace>{Trace::replacing, "replacing"}};
}

/// Run-time hyperparameters of tabular Sarsa(λ) (paper values, Appendix A.2).
struct SarsaParams {
  double alpha = 0.03;
  double lambda = 0.95;
  double epsilon = 0.1;
  double initial_value = 8.0;
  Trace trace = Trace::dutch;
  static constexpr const char* struct_name = "SarsaParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = SarsaParams;
    f(field("alpha", &P::alpha, {0, 1, true}, "step size"));
    f(field("lambda", &P::lambda, {0, 1}, "trace decay"));
    f(field("epsilon", &P::epsilon, {0, 1}, "exploration of the epsilon-greedy policy"));
    f(field("initial_value", &P::initial_value, detail::finite, "q at the start (optimistic)"));
    f(field("trace", &P::trace, "eligibility traces"));
  }
  void validate() const { validate_fields(*this); }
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
// Sutton's tile coding with asymmetric offsets (Appendix C.1 of the paper; Sutton and Barto, 2018, Section 9.5.4): `Tilings` tilings of a grid of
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

/// A tile coding: `tilings` tilings of a `tiles` x `tiles` grid.
struct TileConfig {
  int tilings = 0, tiles = 0;
  friend constexpr bool operator==(const TileConfig&, const TileConfig&) = default;
};
/// The three tile codings the paper tests on MountainCarLoCA (Table C.1), the ones a program that
/// picks a coding at run time (such as the `loca` driver) compiles in.
inline constexpr std::array<TileConfig, 3> paper_tile_configs{{{3, 18}, {5, 14}, {10, 10}}};
/// "3 of 18x18, 5 of 14x14, 10 of 10x10": the codings of paper_tile_configs, for messages.
inline std::string paper_tile_configs_text() {
  std::string out;
  for (const auto& c : paper_tile_configs)
    out += (out.empty() ? "" : ", ") + std::to_string(c.tilings) + " of " + std::to_string(c.tiles) + "x" +
           std::to_string(c.tiles);
  return out;
}
inline constexpr bool is_paper_tile_config(TileConfig c) {
  return std::find(paper_tile_configs.begin(), paper_tile_configs.end(), c) != paper_tile_configs.end();
}

/// A tile coder over MountainCarLoCA's state box.
template <int Tilings, int Tiles>
TileCoder<Tilings, Tiles, 2> mountaincar_tile_coder() {
  return TileCoder<Tilings, Tiles, 2>({MountainCarLoCA::x_min, MountainCarLoCA::v_min},
                                      {MountainCarLoCA::x_max, MountainCarLoCA::v_max});
}

// == loca::linear =============================================================================
//
// Linear methods over tile-coded features (Section 5 and Appendix C of the paper). Step sizes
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
// F is dense (the least-squares model of overlapping tiles has non-zeros almost everywhere),
// stored as one matrix with the columns of the actions of a feature side
// by side, so q(φ, ·) reads k contiguous blocks; updates and action values touch only the
// columns of the active features. Choice: θ, F and b are initialised to zero (Algorithm 1).

/// Run-time hyperparameters of linear Sarsa(λ) (paper's best for p = 0, Table C.3).
struct LinearSarsaParams {
  double alpha = 0.1;    ///< divided by the number of tilings
  double lambda = 0.5;
  double epsilon = 0.1;
  double initial_value = 0.0;
  Trace trace = Trace::dutch;
  static constexpr const char* struct_name = "LinearSarsaParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = LinearSarsaParams;
    f(field("alpha", &P::alpha, {0, 1, true}, "value step size before division by the tilings"));
    f(field("lambda", &P::lambda, {0, 1}, "trace decay"));
    f(field("epsilon", &P::epsilon, {0, 1}, "exploration of the epsilon-greedy policy"));
    f(field("initial_value", &P::initial_value, detail::finite, "the weights at the start"));
    f(field("trace", &P::trace, "eligibility traces"));
  }
  void validate() const { validate_fields(*this); }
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
    return detail::argmax_random_ties(actions_, rng, [&](int k) { return qs[static_cast<std::size_t>(k)]; });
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
constexpr auto enum_names(SearchControl) {
  return std::array{Named<SearchControl>{SearchControl::planning_buffer, "planning-buffer"},
                    Named<SearchControl>{SearchControl::prioritized_sweeping, "prioritized-sweeping"},
                    Named<SearchControl>{SearchControl::random_one_hot, "random-one-hot"}};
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
  static constexpr const char* struct_name = "LinearDynaParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = LinearDynaParams;
    f(field("alpha", &P::alpha, {0, 1, true}, "value step size before division by the tilings"));
    f(field("beta", &P::beta, {0, 1, true}, "model step size before division by the tilings"));
    f(field("epsilon", &P::epsilon, {0, 1}, "exploration of the epsilon-greedy policy"));
    f(field("planning_steps", &P::planning_steps, {0, 1e6}, "planning updates per real step"));
    f(field("buffer", &P::buffer, {1, 1e12}, "planning-buffer capacity (adaptive linear Dyna)"));
    f(field("queue", &P::queue, {10, 1e12}, "priority-queue capacity (prioritized sweeping)"));
    f(field("queue_drop", &P::queue_drop, {0, 1, true}, "share of the oldest queue entries dropped when full"));
    f(field("predecessors", &P::predecessors, {1, 1e6}, "predecessors updated per planning step"));
  }
  void validate() const { validate_fields(*this); }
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
      a = detail::argmax_random_ties(actions_, rng, [&](int k) { return q[static_cast<std::size_t>(k)]; });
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
    return detail::argmax_random_ties(actions_, rng, [&](int k) { return q[static_cast<std::size_t>(k)]; });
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
  /// The planning buffer's feature vectors (adaptive linear Dyna; empty for the other variants).
  std::span<const Active> planning_buffer() const { return buffer_; }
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
    if (std::isnan(priority)) priority = std::numeric_limits<float>::infinity();  // keeps the heap's order strict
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

}  // namespace loca

namespace loca::nn {

// == loca::nn: design =========================================================================
//
// Two ways to train a network, sharing the optimiser, the losses, the activations and the file
// format:
//
//   Mlp<S, Act, Sizes...>   a fixed-shape multilayer perceptron with hand-written forward and
//                           backward passes: the fast path for nonlinear Dyna Q (Appendix C.4),
//                           whose networks are 2 -> 64 -> 64 -> 64 -> 64 -> outputs, tanh.
//   Tape<S>                 a small reverse-mode tape over Eigen matrices: the general path for
//                           what comes next (the RSSM world model of PlaNet and DreamerV2, the CEM
//                           planner's model rollouts, the actor-critic learned in imagination).
//
// Why a tape. What comes next needs a GRU unrolled over a run-time number of steps with
// backpropagation through time, reparameterised Gaussian and straight-through categorical
// latents, KL terms with free nats and balancing (stop-gradients on one side), and convolutions
// for pixels, all composed differently by each method. Alternatives considered:
//   - hand-derived backward passes per model (what Mlp does): fine for one fixed network, but
//     every new composition (GRU inside the RSSM inside an imagination rollout) would need its
//     own derivation and its own finite-difference test;
//   - compile-time expression-template autodiff: fast, but the graph must be known at compile
//     time (an unroll of T steps, chosen at run time, is not), compile times grow and errors are
//     pages long;
//   - a scalar-level tape (one node per number): far too slow for matrix work.
// A matrix-level tape records each operation eagerly (the forward value is computed at once),
// and backward() walks the records in reverse. Each operation's backward is a few lines, tested
// once against finite differences; any composition is then correct by the chain rule.
// Choice: the operations are a closed enum with one switch for the backward pass, not
// std::function closures: recording allocates nothing once the tape has been used (clear()
// keeps every node's buffers), and all backward rules are readable in one place. Adding an
// operation means an enum value, a recording function and a case in backprop().
//
// Why Mlp is separate from the tape. Nonlinear Dyna Q makes about 40 passes of batch 32 per
// environment step, so every microsecond counts 40 times. Mlp fuses bias and activation into
// one pass, writes gradients straight into its flat gradient vector (no zero-then-accumulate
// buffers, no copy into a store), keeps compile-time row counts, and has a const forward()
// with a caller-owned workspace, so a const evaluation policy can run the network, and it
// computes its products with its own layer_product (below), which rounds as Eigen's product
// does without its packing (bench_nn compares the two paths); both allocate nothing after
// warm-up. The tape stays the general tool, and Mlp the one for fixed small networks.
//
// Conventions of both paths:
//   - a batch is a matrix whose columns are the samples (features x batch);
//   - parameters live in one flat, contiguous vector per network (Mlp) or per store
//     (Parameters), with a flat gradient vector of the same size: Adam, clipping, target copies
//     and save/load work on these vectors (the Trainable concept);
//   - every random draw comes from a loca::Rng passed explicitly; nothing here uses threads, so
//     results never depend on a thread count.
//
// Fixed or dynamic Eigen sizes. Choice: a layer width n enters Eigen types as a compile-time
// size when n <= max_fixed_dim (256) and as Eigen::Dynamic above that; the batch dimension is
// always dynamic. Small fixed sizes let Eigen drop run-time size checks and choose kernels at
// compile time, which pays for small layers called thousands of times a second; above a few
// hundred units the matrix product dominates, and dynamic sizes keep code size and compile time
// down (each fixed size instantiates its own kernels) and keep any fixed-size temporary under
// Eigen's stack-allocation limit.

/// Version of the save format of Mlp, Adam and Parameters (the io members below).
inline constexpr std::uint32_t format_version = 1;

/// Largest layer width that enters Eigen types as a compile-time size (see above).
inline constexpr int max_fixed_dim = 256;

namespace detail {
template <class S>
inline constexpr bool is_scalar_v = std::is_same_v<S, float> || std::is_same_v<S, double>;

constexpr int eigen_dim(int n) { return n <= max_fixed_dim ? n : Eigen::Dynamic; }

/// Like loca::detail::require, but builds no std::string unless the check fails: hot paths call
/// it thousands of times per second and must not allocate.
inline void check(bool ok, const char* message) {
  if (!ok) loca::detail::require(false, message);
}

template <class S>
constexpr const char* scalar_name() {
  return std::is_same_v<S, float> ? "float" : "double";
}
}  // namespace detail

template <class S>
using Vector = Eigen::Matrix<S, Eigen::Dynamic, 1>;
template <class S>
using Matrix = Eigen::Matrix<S, Eigen::Dynamic, Eigen::Dynamic>;

/// Anything that exposes its parameters and their gradients as two flat vectors of equal size:
/// Mlp and Parameters. Adam, clip_grad_norm and copy_parameters work on any Trainable.
template <class T>
concept Trainable = requires(T& t, const T& c) {
  typename T::Scalar;
  { t.parameters() } -> std::same_as<Vector<typename T::Scalar>&>;
  { t.gradients() } -> std::same_as<Vector<typename T::Scalar>&>;
  { c.parameters() } -> std::same_as<const Vector<typename T::Scalar>&>;
};

/// Whether backward passes replace the gradients or add to them.
enum class GradMode : std::uint8_t { overwrite, accumulate };

// == loca::nn: activations ====================================================================
//
// Each activation is a type with `f(z)` (an Eigen array expression of the pre-activation z) and
// `df(y)` (its derivative, written in terms of the output y = f(z), so that backward passes need
// to keep only the outputs). Defaults as in PyTorch: ELU with alpha = 1.
//   identity  y = z                          dy/dz = 1
//   tanh      y = tanh z                     1 - y^2
//   relu      y = max(z, 0)                  1 where y > 0, else 0 (0 at z = 0, as PyTorch)
//   elu       y = z if z > 0 else e^z - 1    1 where y > 0, else y + 1
//   sigmoid   y = 1 / (1 + e^-z)             y (1 - y)
//   softplus  y = log(1 + e^z)               1 - e^-y  (= sigmoid(z)); computed as
//             max(z, 0) + log1p(e^-|z|), which never overflows. Choice: no threshold (PyTorch
//             returns z above 20; the difference is below float precision there).

enum class ActivationKind : std::uint8_t { identity, tanh, relu, elu, sigmoid, softplus };

struct Identity {
  static constexpr ActivationKind kind = ActivationKind::identity;
  static constexpr std::string_view name = "identity";
  template <class Z>
  static const Z& f(const Eigen::ArrayBase<Z>& z) {
    return z.derived();
  }
  template <class Y>
  static auto df(const Eigen::ArrayBase<Y>& y) {
    return Y::PlainObject::Ones(y.rows(), y.cols());
  }
};
struct Tanh {
  static constexpr ActivationKind kind = ActivationKind::tanh;
  static constexpr std::string_view name = "tanh";
  template <class Z>
  static auto f(const Eigen::ArrayBase<Z>& z) {
    return z.tanh();
  }
  template <class Y>
  static auto df(const Eigen::ArrayBase<Y>& y) {
    return typename Y::Scalar(1) - y.square();
  }
};
struct Relu {
  static constexpr ActivationKind kind = ActivationKind::relu;
  static constexpr std::string_view name = "relu";
  template <class Z>
  static auto f(const Eigen::ArrayBase<Z>& z) {
    return z.max(typename Z::Scalar(0));
  }
  template <class Y>
  static auto df(const Eigen::ArrayBase<Y>& y) {
    using S = typename Y::Scalar;
    return (y > S(0)).template cast<S>();
  }
};
struct Elu {
  static constexpr ActivationKind kind = ActivationKind::elu;
  static constexpr std::string_view name = "elu";
  /// max(z, 0) + exp(min(z, 0)) - 1: every operation vectorises (Eigen 3.4 evaluates select()
  /// and expm1 entry by entry, 4x slower in DreamerV2's networks); below 0 the absolute error of
  /// exp(z) - 1 stays within the type's epsilon, above 0 the value is z exactly.
  template <class Z>
  static auto f(const Eigen::ArrayBase<Z>& z) {
    using S = typename Z::Scalar;
    return z.max(S(0)) + (z.min(S(0)).exp() - S(1));
  }
  /// 1 above 0, y + 1 below (y = elu(z)).
  template <class Y>
  static auto df(const Eigen::ArrayBase<Y>& y) {
    using S = typename Y::Scalar;
    return y.min(S(0)) + S(1);
  }
};
struct Sigmoid {
  static constexpr ActivationKind kind = ActivationKind::sigmoid;
  static constexpr std::string_view name = "sigmoid";
  template <class Z>
  static auto f(const Eigen::ArrayBase<Z>& z) {
    return z.logistic();
  }
  template <class Y>
  static auto df(const Eigen::ArrayBase<Y>& y) {
    return y * (typename Y::Scalar(1) - y);
  }
};
struct Softplus {
  static constexpr ActivationKind kind = ActivationKind::softplus;
  static constexpr std::string_view name = "softplus";
  template <class Z>
  static auto f(const Eigen::ArrayBase<Z>& z) {
    using S = typename Z::Scalar;
    return z.max(S(0)) + (-z.abs()).exp().log1p();
  }
  template <class Y>
  static auto df(const Eigen::ArrayBase<Y>& y) {
    return -((-y).expm1());
  }
};

/// What Mlp needs of its activation type.
template <class A>
concept Activation = requires(const Eigen::ArrayXXd& z) {
  { A::kind } -> std::convertible_to<ActivationKind>;
  { A::name } -> std::convertible_to<std::string_view>;
  A::f(z);
  A::df(z);
};

namespace detail {
/// Calls f(A{}) with the activation type of `kind`.
template <class F>
decltype(auto) with_activation(ActivationKind kind, F&& f) {
  switch (kind) {
    case ActivationKind::identity: return f(Identity{});
    case ActivationKind::tanh: return f(Tanh{});
    case ActivationKind::relu: return f(Relu{});
    case ActivationKind::elu: return f(Elu{});
    case ActivationKind::sigmoid: return f(Sigmoid{});
    case ActivationKind::softplus: break;
  }
  return f(Softplus{});
}
}  // namespace detail

// == loca::nn: losses =========================================================================
//
// Per-element losses, each with its gradient, shared by the Mlp path (functions below that
// return the sum and write gradients) and the tape (operations that return one value per
// column). squared_error and bce_with_logits also take an optional per-column weight w_j (a
// 1 x batch row, e.g. (1 - z_j) / B to mask terminal transitions and average over the batch);
// the value is then  sum_j w_j sum_i l(i, j)  and the gradient is scaled alike. No function
// here allocates once its gradient outputs have their size.
//
//   squared_error(p, t)           l = (p - t)^2 / 2                 dl/dp = p - t
//   bce_with_logits(x, t)         l = max(x, 0) - x t + log1p(e^-|x|)
//                                 (= -t log s(x) - (1 - t) log(1 - s(x)), stable for any x;
//                                 as torch BCEWithLogitsLoss)      dl/dx = s(x) - t
//   gaussian_nll(m, s, t)         l = log s + (t - m)^2 / (2 s^2) + log(2 pi) / 2
//                                 (s is the standard deviation, not the variance)
//   kl_diag_gaussian(m1,s1,m2,s2) l = log(s2/s1) + (s1^2 + (m1 - m2)^2) / (2 s2^2) - 1/2
//                                 KL(N(m1, s1^2) || N(m2, s2^2)) per dimension
// Choice: the squared error carries the 1/2 of Algorithm 2, so its gradient is p - t.

namespace detail {
template <class S>
S sigmoid(S x) {
  if (x >= S(0)) return S(1) / (S(1) + std::exp(-x));
  const S e = std::exp(x);
  return e / (S(1) + e);
}
template <class S>
S bce_logits_value(S x, S t) {
  return std::max(x, S(0)) - x * t + std::log1p(std::exp(-std::abs(x)));
}
template <class S>
inline constexpr S half_log_two_pi = S(0.91893853320467274178032973640561764);

template <class S>
S gaussian_nll_value(S m, S s, S t) {
  const S z = (t - m) / s;
  return std::log(s) + S(0.5) * z * z + half_log_two_pi<S>;
}
template <class S>
void gaussian_nll_grad(S m, S s, S t, S& dm, S& ds, S& dt) {
  const S z = (t - m) / s;
  dm = -z / s;
  ds = (S(1) - z * z) / s;
  dt = z / s;
}
template <class S>
S kl_gauss_value(S m1, S s1, S m2, S s2) {
  const S d = m1 - m2;
  return std::log(s2 / s1) + (s1 * s1 + d * d) / (S(2) * s2 * s2) - S(0.5);
}
template <class S>
void kl_gauss_grad(S m1, S s1, S m2, S s2, S& dm1, S& ds1, S& dm2, S& ds2) {
  const S d = m1 - m2, v2 = s2 * s2;
  dm1 = d / v2;
  dm2 = -d / v2;
  ds1 = -S(1) / s1 + s1 / v2;
  ds2 = S(1) / s2 - (s1 * s1 + d * d) / (v2 * s2);
}

template <class A, class B>
void check_same_shape(const Eigen::MatrixBase<A>& a, const Eigen::MatrixBase<B>& b, const char* message) {
  check(a.rows() == b.rows() && a.cols() == b.cols(), message);
}
template <class W, class A>
void check_weight(const Eigen::MatrixBase<W>& w, const Eigen::MatrixBase<A>& a, const char* message) {
  check(w.rows() == 1 && w.cols() == a.cols(), message);
}

// The loss kernels behind the public functions; w(j) is the weight of column j.
template <class S>
struct UnitWeight {
  S operator()(Eigen::Index) const { return S(1); }
};
template <class W>
struct RowWeight {
  const Eigen::MatrixBase<W>& w;
  typename W::Scalar operator()(Eigen::Index j) const { return w(0, j); }
};
template <class P, class T, class Wf, class G>
typename P::Scalar squared_error_impl(const Eigen::MatrixBase<P>& p, const Eigen::MatrixBase<T>& t, const Wf& w,
                                      Eigen::PlainObjectBase<G>& grad) {
  using S = typename P::Scalar;
  check_same_shape(p, t, "loca::nn::squared_error: prediction and target differ in shape");
  grad.resize(p.rows(), p.cols());
  S total = 0;
  for (Eigen::Index j = 0; j < p.cols(); ++j) {
    const S wj = w(j);
    S col = 0;
    for (Eigen::Index i = 0; i < p.rows(); ++i) {
      const S d = p(i, j) - t(i, j);
      col += d * d;
      grad(i, j) = wj * d;
    }
    total += wj * S(0.5) * col;
  }
  return total;
}
template <class X, class T, class Wf, class G>
typename X::Scalar bce_impl(const Eigen::MatrixBase<X>& x, const Eigen::MatrixBase<T>& t, const Wf& w,
                            Eigen::PlainObjectBase<G>& grad) {
  using S = typename X::Scalar;
  check_same_shape(x, t, "loca::nn::bce_with_logits: logits and target differ in shape");
  grad.resize(x.rows(), x.cols());
  S total = 0;
  for (Eigen::Index j = 0; j < x.cols(); ++j) {
    const S wj = w(j);
    S col = 0;
    for (Eigen::Index i = 0; i < x.rows(); ++i) {
      col += bce_logits_value(x(i, j), t(i, j));
      grad(i, j) = wj * (sigmoid(x(i, j)) - t(i, j));
    }
    total += wj * col;
  }
  return total;
}
}  // namespace detail

/// Sum of (p - t)^2 / 2 over all entries; grad = p - t.
template <class P, class T, class G>
typename P::Scalar squared_error(const Eigen::MatrixBase<P>& prediction, const Eigen::MatrixBase<T>& target,
                                 Eigen::PlainObjectBase<G>& grad) {
  return detail::squared_error_impl(prediction, target, detail::UnitWeight<typename P::Scalar>{}, grad);
}
/// sum_j w_j sum_i (p - t)^2 / 2 with a 1 x batch row of column weights; grad = w_j (p - t).
template <class P, class T, class W, class G>
typename P::Scalar squared_error(const Eigen::MatrixBase<P>& prediction, const Eigen::MatrixBase<T>& target,
                                 const Eigen::MatrixBase<W>& column_weight, Eigen::PlainObjectBase<G>& grad) {
  detail::check_weight(column_weight, prediction, "loca::nn::squared_error: the weight must be a 1 x batch row");
  return detail::squared_error_impl(prediction, target, detail::RowWeight<W>{column_weight}, grad);
}

/// Binary cross-entropy of sigmoid(logits) against targets in [0, 1], summed; grad = s(x) - t.
template <class X, class T, class G>
typename X::Scalar bce_with_logits(const Eigen::MatrixBase<X>& logits, const Eigen::MatrixBase<T>& target,
                                   Eigen::PlainObjectBase<G>& grad) {
  return detail::bce_impl(logits, target, detail::UnitWeight<typename X::Scalar>{}, grad);
}
template <class X, class T, class W, class G>
typename X::Scalar bce_with_logits(const Eigen::MatrixBase<X>& logits, const Eigen::MatrixBase<T>& target,
                                   const Eigen::MatrixBase<W>& column_weight, Eigen::PlainObjectBase<G>& grad) {
  detail::check_weight(column_weight, logits, "loca::nn::bce_with_logits: the weight must be a 1 x batch row");
  return detail::bce_impl(logits, target, detail::RowWeight<W>{column_weight}, grad);
}

/// Negative log-likelihood of `target` under N(mean, stddev^2), summed over all entries;
/// writes the gradients with respect to the mean and the standard deviation.
template <class M, class D, class T, class GM, class GS>
typename M::Scalar gaussian_nll(const Eigen::MatrixBase<M>& mean, const Eigen::MatrixBase<D>& stddev,
                                const Eigen::MatrixBase<T>& target, Eigen::PlainObjectBase<GM>& grad_mean,
                                Eigen::PlainObjectBase<GS>& grad_stddev) {
  using S = typename M::Scalar;
  detail::check_same_shape(mean, stddev, "loca::nn::gaussian_nll: mean and stddev differ in shape");
  detail::check_same_shape(mean, target, "loca::nn::gaussian_nll: mean and target differ in shape");
  grad_mean.resize(mean.rows(), mean.cols());
  grad_stddev.resize(mean.rows(), mean.cols());
  S total = 0, dt = 0;
  for (Eigen::Index j = 0; j < mean.cols(); ++j)
    for (Eigen::Index i = 0; i < mean.rows(); ++i) {
      detail::check(stddev(i, j) > S(0), "loca::nn::gaussian_nll: stddev must be positive");
      total += detail::gaussian_nll_value(mean(i, j), stddev(i, j), target(i, j));
      detail::gaussian_nll_grad(mean(i, j), stddev(i, j), target(i, j), grad_mean(i, j), grad_stddev(i, j), dt);
    }
  return total;
}

/// KL(N(m1, s1^2) || N(m2, s2^2)) of diagonal Gaussians, summed over all entries; writes the four
/// gradients.
template <class M1, class S1, class M2, class S2, class G>
typename M1::Scalar kl_diag_gaussian(const Eigen::MatrixBase<M1>& m1, const Eigen::MatrixBase<S1>& s1,
                                     const Eigen::MatrixBase<M2>& m2, const Eigen::MatrixBase<S2>& s2,
                                     Eigen::PlainObjectBase<G>& grad_m1, Eigen::PlainObjectBase<G>& grad_s1,
                                     Eigen::PlainObjectBase<G>& grad_m2, Eigen::PlainObjectBase<G>& grad_s2) {
  using S = typename M1::Scalar;
  detail::check_same_shape(m1, s1, "loca::nn::kl_diag_gaussian: m1 and s1 differ in shape");
  detail::check_same_shape(m1, m2, "loca::nn::kl_diag_gaussian: m1 and m2 differ in shape");
  detail::check_same_shape(m1, s2, "loca::nn::kl_diag_gaussian: m1 and s2 differ in shape");
  for (auto* g : {&grad_m1, &grad_s1, &grad_m2, &grad_s2}) g->resize(m1.rows(), m1.cols());
  S total = 0;
  for (Eigen::Index j = 0; j < m1.cols(); ++j)
    for (Eigen::Index i = 0; i < m1.rows(); ++i) {
      detail::check(s1(i, j) > S(0) && s2(i, j) > S(0), "loca::nn::kl_diag_gaussian: stddevs must be positive");
      total += detail::kl_gauss_value(m1(i, j), s1(i, j), m2(i, j), s2(i, j));
      detail::kl_gauss_grad(m1(i, j), s1(i, j), m2(i, j), s2(i, j), grad_m1(i, j), grad_s1(i, j), grad_m2(i, j),
                            grad_s2(i, j));
    }
  return total;
}

// == loca::nn: action heads ===================================================================
//
// A network of action values may have one output head per action (nonlinear Dyna Q's shared value
// network, QNetwork::shared; by default each action has a network of its own). A network with A
// heads of size h has A*h outputs, head a in rows [a*h, (a+1)*h). gather_heads picks, for each
// column j, the head of action[j]; scatter_heads puts a gradient for those heads back into a
// full-size gradient that is zero elsewhere, so that the other heads receive no update.

template <class Y, class O>
void gather_heads(const Eigen::MatrixBase<Y>& outputs, std::span<const int> actions, int head_size,
                  Eigen::PlainObjectBase<O>& heads) {
  detail::check(head_size > 0 && outputs.rows() % head_size == 0,
                "loca::nn::gather_heads: the number of outputs is not a multiple of the head size");
  detail::check(static_cast<Eigen::Index>(actions.size()) == outputs.cols(),
                "loca::nn::gather_heads: one action per column is needed");
  const int num_heads = static_cast<int>(outputs.rows() / head_size);
  heads.resize(head_size, outputs.cols());
  for (Eigen::Index j = 0; j < outputs.cols(); ++j) {
    const int a = actions[static_cast<std::size_t>(j)];
    detail::check(a >= 0 && a < num_heads, "loca::nn::gather_heads: action out of range");
    heads.col(j) = outputs.col(j).segment(Eigen::Index(a) * head_size, head_size);
  }
}

template <class G, class O>
void scatter_heads(const Eigen::MatrixBase<G>& head_grad, std::span<const int> actions, int num_heads,
                   Eigen::PlainObjectBase<O>& grad) {
  detail::check(static_cast<Eigen::Index>(actions.size()) == head_grad.cols(),
                "loca::nn::scatter_heads: one action per column is needed");
  const Eigen::Index h = head_grad.rows();
  grad.setZero(h * num_heads, head_grad.cols());
  for (Eigen::Index j = 0; j < head_grad.cols(); ++j) {
    const int a = actions[static_cast<std::size_t>(j)];
    detail::check(a >= 0 && a < num_heads, "loca::nn::scatter_heads: action out of range");
    grad.col(j).segment(Eigen::Index(a) * h, h) = head_grad.col(j);
  }
}

// == loca::nn: the layer products =============================================================
//
// Mlp's products are small: a 64 x 64 weight times a batch of 1 to a few dozen columns. At these
// sizes Eigen's general product spends much of its time outside its arithmetic: packing both
// operands into blocks, choosing block sizes, zeroing the result, dispatch. detail::layer_product computes C = A B or C += A B straight from the
// column-major operands, with register tiles like Eigen's own.
//
// Choice: it rounds exactly as Eigen 3.4.0's product kernel (gebp) does, so that it is a drop-in
// replacement with bit-identical products, and a study trained with Eigen's product trains again
// to the same numbers. Eigen computes each entry as a chain of
// multiply-adds over k (fused where the build has FMA), in order, from zero, then adds the chain
// to the destination (which holds zero for C = A B) with one more multiply-add by 1. It splits the
// rows into panels of 3 packets, then 2, then 1 (of 2, then 1 without FMA). One exception to the
// order: in the one-packet panel (on AVX-512, for 64 rows, rows 48-63), the entries in full groups
// of four columns alternate between two chains for the steps k below K rounded down to a multiple
// of 8, and the two chains are added before the remaining steps. The backward pass's W^T g reads a
// transposed copy of W, as Eigen's packing does.
//
// layer_product reproduces all of this; it is used only where these rules were checked: x86 vector
// builds with Eigen 3.4.0 (no BLAS, MKL or OpenMP backend), a row count that is a multiple of the
// packet size, at least two columns (Eigen computes one column as a matrix-vector product, which
// sums in another order), and operand types and sizes for which Eigen uses its blocked kernel at
// all, in one block of depth and columns and in row blocks of whole panels (Eigen's own block-size
// heuristic decides; Mlp asks once per batch size). Everything else goes to Eigen.
// tests/test_layer_product.cpp compares the two bit for bit over a grid of shapes and several
// networks, in the portable build and in the native one; bench_nonlinear measures the gain.
namespace detail {
#if defined(EIGEN_VECTORIZE_SSE) && !defined(EIGEN_DONT_VECTORIZE) && EIGEN_VERSION_AT_LEAST(3, 4, 0) && \
    !EIGEN_VERSION_AT_LEAST(3, 4, 1) && !defined(EIGEN_USE_BLAS) && !defined(EIGEN_USE_MKL) &&            \
    !defined(EIGEN_USE_MKL_ALL) && !defined(EIGEN_HAS_OPENMP)
template <class S>
struct LayerProduct {
  using Packet = typename Eigen::internal::packet_traits<S>::type;
  using Traits = Eigen::internal::gebp_traits<S, S>;
  static constexpr int P = Eigen::internal::unpacket_traits<Packet>::size;
  static constexpr int mr = Traits::mr;
  static constexpr bool wide = EIGEN_ARCH_DEFAULT_NUMBER_OF_REGISTERS >= 32;
  static constexpr bool available =
      P > 1 && Traits::LhsProgress == P && Traits::nr == 4 && (mr == 3 * P || mr == 2 * P);

  /// Whether Eigen's blocking (one thread) keeps an M x N product of depth K in one block of
  /// depth and of columns, in row blocks of whole register panels: then its kernel sees the
  /// panels layer_product assumes. (Deeper products are summed block by block into C.)
  static bool one_block(Eigen::Index M, Eigen::Index N, Eigen::Index K) {
    Eigen::Index kc = K, mc = M, nc = N;
    Eigen::internal::computeProductBlockingSizes<S, S>(kc, mc, nc, Eigen::Index(1));
    return kc >= K && nc >= N && (mc >= M || mc % mr == 0);
  }

  /// One register tile: rows [0, RP packets) x NC columns of C; the last SP packets follow the
  /// alternating rule (SP is 0 or 1). B(k, j) = B[k * bk + j * bj].
  template <int RP, int NC, int SP>
  static void tile(const S* A, Eigen::Index lda, const S* B, Eigen::Index bk, Eigen::Index bj, Eigen::Index K, S* C,
                   Eigen::Index ldc, bool accumulate) {
    namespace ei = Eigen::internal;
    Packet acc[RP][NC], alt[SP > 0 ? NC : 1];
    for (int r = 0; r < RP; ++r)
      for (int c = 0; c < NC; ++c) acc[r][c] = ei::pset1<Packet>(S(0));
    Eigen::Index k = 0;
    if constexpr (SP > 0) {
      for (int c = 0; c < NC; ++c) alt[c] = ei::pset1<Packet>(S(0));
      const Eigen::Index peeled = K & ~Eigen::Index(7);
      for (; k < peeled; k += 2) {
        step<RP, NC, RP>(A + k * lda, B + k * bk, bj, acc, alt);
        step<RP, NC, RP - SP>(A + (k + 1) * lda, B + (k + 1) * bk, bj, acc, alt);
      }
      for (int c = 0; c < NC; ++c) acc[RP - 1][c] = ei::padd(acc[RP - 1][c], alt[c]);
    }
    for (; k < K; ++k) step<RP, NC, RP>(A + k * lda, B + k * bk, bj, acc, alt);
    const Packet one = ei::pset1<Packet>(S(1));
    for (int c = 0; c < NC; ++c)
      for (int r = 0; r < RP; ++r) {
        S* out = C + c * ldc + r * P;
        const Packet base = accumulate ? ei::ploadu<Packet>(out) : ei::pset1<Packet>(S(0));
        ei::pstoreu(out, ei::pmadd(acc[r][c], one, base));
      }
  }
  /// One k: packets r < Seq add to acc, the others to alt.
  template <int RP, int NC, int Seq, class Alt>
  static void step(const S* a, const S* b, Eigen::Index bj, Packet (&acc)[RP][NC], Alt& alt) {
    namespace ei = Eigen::internal;
    Packet x[RP];
    for (int r = 0; r < RP; ++r) x[r] = ei::ploadu<Packet>(a + r * P);
    for (int c = 0; c < NC; ++c) {
      const Packet y = ei::pset1<Packet>(b[c * bj]);
      for (int r = 0; r < Seq; ++r) acc[r][c] = ei::pmadd(x[r], y, acc[r][c]);
      if constexpr (Seq < RP) alt[c] = ei::pmadd(x[RP - 1], y, alt[c]);
    }
  }
  /// All rows of C for columns [j, j + NC).
  template <int NC>
  static void columns(Eigen::Index M, const S* A, Eigen::Index lda, const S* B, Eigen::Index bk, Eigen::Index bj,
                      Eigen::Index K, S* C, Eigen::Index ldc, bool accumulate) {
    // Eigen's row panels: 3 packets (with FMA), then 2, then 1; the 1-packet panel (at most
    // one: M is a multiple of P) alternates in full column groups.
    const Eigen::Index m3 = mr >= 3 * P ? M / (3 * P) * (3 * P) : 0;
    const Eigen::Index m2 = m3 + (M - m3) / (2 * P) * (2 * P);
    constexpr int SP = NC == 4 ? 1 : 0;
    Eigen::Index i = 0;
    for (; i + 3 * P <= m3; i += 3 * P) {
      if constexpr (wide) {
        if (i + 3 * P == m3 && m2 == m3 && M - m3 == P) {  // the last panel and the 1-packet rows in one tile
          tile<4, NC, SP>(A + i, lda, B, bk, bj, K, C + i, ldc, accumulate);
          return;
        }
      }
      tile<3, NC, 0>(A + i, lda, B, bk, bj, K, C + i, ldc, accumulate);
    }
    for (; i < m2; i += 2 * P) tile<2, NC, 0>(A + i, lda, B, bk, bj, K, C + i, ldc, accumulate);
    if (i < M) tile<1, NC, SP>(A + i, lda, B, bk, bj, K, C + i, ldc, accumulate);
  }
};
#else
template <class S>
struct LayerProduct {
  static constexpr int P = 1;
  static constexpr bool available = false;
};
#endif

/// Whether Eigen computes Lhs * Rhs with its blocked product (not coefficient by coefficient, as
/// an outer product or as a matrix-vector product), judged from the types alone.
template <class Lhs, class Rhs>
inline constexpr bool eigen_blocked_product =
    static_cast<int>(Eigen::internal::product_type<Lhs, Rhs>::value) == static_cast<int>(Eigen::GemmProduct);

/// Whether layer_product computes an M x N product of depth K as Eigen's blocked product of
/// dynamic-size operands would (else the caller uses Eigen's). Eigen computes products below
/// EIGEN_GEMM_TO_COEFFBASED_THRESHOLD coefficient by coefficient, as vectorised dot products.
/// Callers also check that Eigen chooses its blocked product for their operand types at all
/// (eigen_blocked_product): small fixed sizes get a coefficient-based product. Not for a
/// hot path: it runs Eigen's block-size heuristic (Mlp keeps the answer per batch size).
template <class S>
bool layer_product_applies(Eigen::Index M, Eigen::Index N, Eigen::Index K) {
  if constexpr (LayerProduct<S>::available)
    return M >= LayerProduct<S>::P && M % LayerProduct<S>::P == 0 && N >= 2 && K >= 1 &&
           M + N + K >= EIGEN_GEMM_TO_COEFFBASED_THRESHOLD && LayerProduct<S>::one_block(M, N, K);
  else
    return false;
}

/// C (M x N, column-major, leading dimension ldc) = A B, or += A B with `accumulate`, where A is
/// M x K column-major (leading dimension lda) and B(k, j) = B[k * bk + j * bj]. Only where
/// layer_product_applies(M, N, K).
template <class S>
void layer_product(Eigen::Index M, Eigen::Index N, Eigen::Index K, const S* A, Eigen::Index lda, const S* B,
                   Eigen::Index bk, Eigen::Index bj, S* C, Eigen::Index ldc, bool accumulate) {
  if constexpr (LayerProduct<S>::available) {
    using L = LayerProduct<S>;
    Eigen::Index j = 0;
    for (; j + 4 <= N; j += 4) L::template columns<4>(M, A, lda, B + j * bj, bk, bj, K, C + j * ldc, ldc, accumulate);
    switch (N - j) {
      case 3: L::template columns<3>(M, A, lda, B + j * bj, bk, bj, K, C + j * ldc, ldc, accumulate); break;
      case 2: L::template columns<2>(M, A, lda, B + j * bj, bk, bj, K, C + j * ldc, ldc, accumulate); break;
      case 1: L::template columns<1>(M, A, lda, B + j * bj, bk, bj, K, C + j * ldc, ldc, accumulate); break;
      default: break;
    }
  } else {
    (void)M, (void)N, (void)K, (void)A, (void)lda, (void)B, (void)bk, (void)bj, (void)C, (void)ldc, (void)accumulate;
    loca::detail::require(false, "loca::nn::detail::layer_product: not available in this build");
  }
}

// PacketBlock<__m512, 16> drops the vector type's alignment attribute in a template argument,
// harmlessly (Eigen's headers silence the same warning for their own uses).
#if defined(__GNUC__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wignored-attributes"
#endif
/// dst (C x R, column-major) = the transpose of src (R x C, column-major), by blocks of P x P
/// packets where both sizes allow.
template <class S>
void transpose_into(const S* src, Eigen::Index R, Eigen::Index C, S* dst) {
  if constexpr (LayerProduct<S>::available) {
    namespace ei = Eigen::internal;
    using L = LayerProduct<S>;
    constexpr int P = L::P;
    if (R % P == 0 && C % P == 0) {
      for (Eigen::Index c0 = 0; c0 < C; c0 += P)
        for (Eigen::Index r0 = 0; r0 < R; r0 += P) {
          ei::PacketBlock<typename L::Packet, P> block;
          for (int c = 0; c < P; ++c) block.packet[c] = ei::ploadu<typename L::Packet>(src + (c0 + c) * R + r0);
          ei::ptranspose(block);
          for (int r = 0; r < P; ++r) ei::pstoreu(dst + (r0 + r) * C + c0, block.packet[r]);
        }
      return;
    }
  }
  for (Eigen::Index c = 0; c < C; ++c)
    for (Eigen::Index r = 0; r < R; ++r) dst[r * C + c] = src[c * R + r];
}
#if defined(__GNUC__)
#pragma GCC diagnostic pop
#endif

/// out = A B, where out is already A.rows() x B.cols(). Eigen's blocked product packs blocks of
/// depth kc x mc rows and kc x nc columns, on the stack when they fit EIGEN_STACK_ALLOCATION_LIMIT
/// and on the heap otherwise: at the paper's sizes (a GRU of 600 x 200 times 4,000 candidates)
/// every product would allocate. Such a product is computed here in tiles that fit. Tiles are whole
/// register panels (multiples of Eigen's mr rows and nr columns, the rest joined to the last tile)
/// and Eigen's kc depends on the depth alone, so every entry is rounded as in the untiled product.
/// Where not even 2 mr - 1 rows fit (Eigen's kc above limit / (2 mr - 1): from depths of about
/// 350 in float on AVX-512 builds, the paper's deeper convolutions), the row tiles are whole
/// packets instead, and entries may round differently. out must not overlap A or B.
template <class DA, class DB, class DO>
void stack_product(const Eigen::MatrixBase<DA>& A, const Eigen::MatrixBase<DB>& B, const Eigen::MatrixBase<DO>& out_) {
  using S = typename DA::Scalar;
  static_assert(std::is_same_v<S, typename DB::Scalar> && std::is_same_v<S, typename DO::Scalar>,
                "stack_product: the operands and the result must have one scalar type");
  static_assert((DA::Flags & Eigen::DirectAccessBit) && (DB::Flags & Eigen::DirectAccessBit) &&
                    !(DO::Flags & Eigen::RowMajorBit),
                "stack_product: the operands must be matrices or blocks of them, the result column-major");
  DO& out = out_.const_cast_derived();  // Eigen's idiom for a writable expression argument
  const Eigen::Index M = A.rows(), N = B.cols(), K = A.cols();
  constexpr Eigen::Index limit = Eigen::Index(EIGEN_STACK_ALLOCATION_LIMIT) / Eigen::Index(sizeof(S));
  using Traits = Eigen::internal::gebp_traits<S, S>;
  constexpr Eigen::Index mr = Traits::mr, nr = Traits::nr;
  Eigen::Index kc = K, mc = M, nc = N;
  if (M >= 2 && N >= 2) Eigen::internal::computeProductBlockingSizes<S, S>(kc, mc, nc, Eigen::Index(1));
  // Tiles of tm rows (tn columns), multiples of step (nr); the last takes the rest, up to
  // tm + join - 1 rows, so that no tile is a single row (a vector product, rounded otherwise).
  const Eigen::Index fit = limit / std::max<Eigen::Index>(kc, 1);
  constexpr Eigen::Index packet = Traits::LhsProgress;
  Eigen::Index step = mr, join = std::max<Eigen::Index>(mr, 2), tm = (fit - join + 1) / step * step;
  if (tm < mr) step = packet, join = std::max<Eigen::Index>(packet, 2), tm = (fit - join + 1) / step * step;
  const Eigen::Index tn = (fit - nr + 1) / nr * nr;
  const bool fits = kc * std::min(mc, M) <= limit && kc * std::min(nc, N) <= limit;
  if (fits || M < 2 || N < 2 || tm < packet || tn < nr) {  // one product (a vector product packs nothing)
    out.noalias() = A * B;
    return;
  }
  for (Eigen::Index i = 0; i < M;) {
    const Eigen::Index rows = M - i < tm + join ? M - i : tm;
    for (Eigen::Index j = 0; j < N;) {
      const Eigen::Index cols = N - j < tn + nr ? N - j : tn;
      out.block(i, j, rows, cols).noalias() = A.middleRows(i, rows) * B.middleCols(j, cols);
      j += cols;
    }
    i += rows;
  }
}
}  // namespace detail

// == loca::nn::Mlp ============================================================================
//
// Mlp<S, Act, n0, n1, ..., nL>: inputs n0, hidden layers n1..n(L-1) with activation Act, a
// linear output layer of nL units (Choice: the output layer has no activation; losses take
// logits). S is float or double (double for gradient checks).
//
//     using Net = loca::nn::Mlp<float, loca::nn::Tanh, 2, 64, 64, 64, 64, 6>;   // or Mlp4x64Tanh<2, 6>
//     loca::Rng rng(1);
//     Net net(rng);                     // PyTorch's nn.Linear initialisation
//     Net::Workspace ws;                // activations of one batch; keep one per batch size
//     const auto& y = net.forward(x, ws);   // x: 2 x B, y: 6 x B (a reference into ws)
//     net.backward(ws, dy);             // dy = dL/dy (6 x B); writes net.gradients()
//
// Storage: one flat vector of parameters; layer l (inputs n_l, outputs n_{l+1}) holds its weight
// matrix (n_{l+1} x n_l, column-major) followed by its bias (n_{l+1}); layers in order. The
// gradient vector has the same layout. forward() is const and writes only the workspace, so one
// network can serve several workspaces (e.g. batch 32 for learning, batch 1 for acting).
// Allocation: a workspace allocates when it first sees a batch size and never again for that
// size; forward and backward allocate nothing else.
//
// Initialisation (PyTorch nn.Linear.reset_parameters: kaiming_uniform_ with a = sqrt(5), which
// gives bound 1/sqrt(fan_in)): every weight and bias of layer l ~ U(-1/sqrt(n_l), 1/sqrt(n_l)),
// drawn from the Rng in storage order (layer by layer, weight column-major, then bias).

template <class S, class Act, int... Sizes>
class Mlp {
  static_assert(detail::is_scalar_v<S>, "loca::nn::Mlp: the scalar type must be float or double");
  static_assert(Activation<Act>,
                "loca::nn::Mlp: the activation must be nn::Identity, Tanh, Relu, Elu, Sigmoid or Softplus "
                "(or a type with kind, name, f and df like them)");
  static_assert(sizeof...(Sizes) >= 2,
                "loca::nn::Mlp: give at least an input and an output size, e.g. Mlp<float, Tanh, 2, 64, 3>");
  static_assert(((Sizes >= 1) && ...), "loca::nn::Mlp: every layer size must be positive");

 public:
  using Scalar = S;
  using Hidden = Act;
  static constexpr int num_layers = static_cast<int>(sizeof...(Sizes)) - 1;
  static constexpr std::array<int, sizeof...(Sizes)> sizes{Sizes...};
  static constexpr int inputs = sizes.front();
  static constexpr int outputs = sizes.back();

  /// Offset of layer l's weight in the flat vector; offsets[num_layers] is the parameter count.
  static constexpr std::array<Eigen::Index, sizeof...(Sizes)> offsets = [] {
    std::array<Eigen::Index, sizeof...(Sizes)> o{};
    for (std::size_t l = 0; l + 1 < sizes.size(); ++l)
      o[l + 1] = o[l] + Eigen::Index(sizes[l + 1]) * (Eigen::Index(sizes[l]) + 1);
    return o;
  }();
  static constexpr Eigen::Index num_parameters = offsets.back();
  /// The largest weight matrix's entry count.
  static constexpr Eigen::Index max_weight_size = [] {
    Eigen::Index n = 0;
    for (std::size_t l = 0; l + 1 < sizes.size(); ++l) n = std::max(n, Eigen::Index(sizes[l + 1]) * sizes[l]);
    return n;
  }();

  template <int Rows>
  using Batch = Eigen::Matrix<S, detail::eigen_dim(Rows), Eigen::Dynamic>;
  using Input = Batch<inputs>;
  using Output = Batch<outputs>;
  template <int L>
  using WeightMap = Eigen::Map<Eigen::Matrix<S, detail::eigen_dim(sizes[L + 1]), detail::eigen_dim(sizes[L])>>;
  template <int L>
  using ConstWeightMap =
      Eigen::Map<const Eigen::Matrix<S, detail::eigen_dim(sizes[L + 1]), detail::eigen_dim(sizes[L])>>;
  template <int L>
  using BiasMap = Eigen::Map<Eigen::Matrix<S, detail::eigen_dim(sizes[L + 1]), 1>>;
  template <int L>
  using ConstBiasMap = Eigen::Map<const Eigen::Matrix<S, detail::eigen_dim(sizes[L + 1]), 1>>;

  /// The activations and back-propagated gradients of one batch.
  class Workspace {
   public:
    Eigen::Index batch() const { return batch_; }
    /// The output of the last forward pass.
    const Output& output() const { return std::get<num_layers>(a_); }

   private:
    friend class Mlp;
    void resize(Eigen::Index n) {
      if (n == batch_) return;
      resize_rows(n, std::make_index_sequence<sizeof...(Sizes)>{});
      choose_products(n, std::make_integer_sequence<int, num_layers>{});
      batch_ = n;
    }
    template <int... L>
    void choose_products(Eigen::Index n, std::integer_sequence<int, L...>) {
      ((own_[L] = Mlp::own_products<L>(n)), ...);
    }
    template <std::size_t... I>
    void resize_rows(Eigen::Index n, std::index_sequence<I...>) {
      ((std::get<I>(a_).resize(sizes[I], n), std::get<I>(g_).resize(sizes[I], n)), ...);
    }
    std::tuple<Batch<Sizes>...> a_;  // a_[0] the input, a_[l] the output of layer l
    std::tuple<Batch<Sizes>...> g_;  // g_[l] dL/d(pre-activation of layer l); g_[0] unused
    Vector<S> transposed_;           // a transposed weight matrix for the backward pass
    // per layer, at this batch size: whether its forward product, weight gradient and input
    // gradient go to detail::layer_product (else to Eigen's product)
    std::array<std::array<bool, 3>, num_layers> own_{};
    Eigen::Index batch_ = -1;
  };

  /// All parameters zero (call init before training).
  Mlp() : params_(Vector<S>::Zero(num_parameters)), grads_(Vector<S>::Zero(num_parameters)) {}
  /// PyTorch's default initialisation drawn from rng.
  explicit Mlp(Rng& rng) : Mlp() { init(rng); }

  /// PyTorch's nn.Linear initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases.
  void init(Rng& rng) {
    for (int l = 0; l < num_layers; ++l) {
      const double bound = 1.0 / std::sqrt(static_cast<double>(sizes[static_cast<std::size_t>(l)]));
      for (Eigen::Index i = offsets[static_cast<std::size_t>(l)]; i < offsets[static_cast<std::size_t>(l) + 1]; ++i)
        params_[i] = static_cast<S>(rng.uniform(-bound, bound));
    }
  }

  /// The initialisation of the paper's code (layer_init in its network_utils.py): each hidden
  /// layer's weights ~ U(±hidden_gain·sqrt(3/fan_in)) (torch.nn.init.kaiming_uniform_ with
  /// nonlinearity 'tanh' is hidden_gain = 5/3), the output layer's ~ U(±sqrt(6/fan_in))
  /// (kaiming_uniform_'s default gain sqrt(2)), every bias zero. Drawn from rng in storage order.
  void init_kaiming_uniform(Rng& rng, double hidden_gain = 5.0 / 3.0) {
    loca::detail::require(hidden_gain > 0.0 && std::isfinite(hidden_gain),
                    "loca::nn::Mlp::init_kaiming_uniform: hidden_gain must be positive and finite");
    params_.setZero();
    for (int l = 0; l < num_layers; ++l) {
      const auto fan_in = static_cast<double>(sizes[static_cast<std::size_t>(l)]);
      const double gain = l + 1 == num_layers ? std::sqrt(2.0) : hidden_gain;
      const double bound = gain * std::sqrt(3.0 / fan_in);
      const Eigen::Index begin = offsets[static_cast<std::size_t>(l)];
      const Eigen::Index weights = Eigen::Index(sizes[static_cast<std::size_t>(l) + 1]) * sizes[static_cast<std::size_t>(l)];
      for (Eigen::Index i = begin; i < begin + weights; ++i) params_[i] = static_cast<S>(rng.uniform(-bound, bound));
    }
  }

  Vector<S>& parameters() { return params_; }
  const Vector<S>& parameters() const { return params_; }
  Vector<S>& gradients() { return grads_; }
  const Vector<S>& gradients() const { return grads_; }
  void zero_grad() { grads_.setZero(); }

  template <int L>
  ConstWeightMap<L> weight() const {
    static_assert(L >= 0 && L < num_layers, "loca::nn::Mlp::weight<L>: no such layer");
    return ConstWeightMap<L>(params_.data() + offsets[L], sizes[L + 1], sizes[L]);
  }
  template <int L>
  WeightMap<L> weight() {
    static_assert(L >= 0 && L < num_layers, "loca::nn::Mlp::weight<L>: no such layer");
    return WeightMap<L>(params_.data() + offsets[L], sizes[L + 1], sizes[L]);
  }
  template <int L>
  ConstBiasMap<L> bias() const {
    static_assert(L >= 0 && L < num_layers, "loca::nn::Mlp::bias<L>: no such layer");
    return ConstBiasMap<L>(params_.data() + offsets[L] + Eigen::Index(sizes[L + 1]) * sizes[L], sizes[L + 1]);
  }
  template <int L>
  BiasMap<L> bias() {
    static_assert(L >= 0 && L < num_layers, "loca::nn::Mlp::bias<L>: no such layer");
    return BiasMap<L>(params_.data() + offsets[L] + Eigen::Index(sizes[L + 1]) * sizes[L], sizes[L + 1]);
  }
  template <int L>
  WeightMap<L> weight_gradient() {
    return WeightMap<L>(grads_.data() + offsets[L], sizes[L + 1], sizes[L]);
  }
  template <int L>
  BiasMap<L> bias_gradient() {
    return BiasMap<L>(grads_.data() + offsets[L] + Eigen::Index(sizes[L + 1]) * sizes[L], sizes[L + 1]);
  }

  /// Forward pass of a batch (inputs x B); returns the outputs (outputs x B), kept in ws.
  template <class D>
  const Output& forward(const Eigen::MatrixBase<D>& x, Workspace& ws) const {
    static_assert(D::RowsAtCompileTime == Eigen::Dynamic || D::RowsAtCompileTime == inputs,
                  "loca::nn::Mlp::forward: the input has the wrong number of rows");
    detail::check(x.rows() == inputs, "loca::nn::Mlp::forward: the input has the wrong number of rows");
    detail::check(x.cols() >= 1, "loca::nn::Mlp::forward: the batch is empty");
    ws.resize(x.cols());
    std::get<0>(ws.a_) = x;
    forward_layers(ws, std::make_integer_sequence<int, num_layers>{});
    return std::get<num_layers>(ws.a_);
  }

  /// Backward pass of the batch last seen by forward(x, ws): dy = dL/dy (outputs x B). Writes
  /// (GradMode::overwrite) or adds to (GradMode::accumulate) gradients().
  template <class D>
  void backward(Workspace& ws, const Eigen::MatrixBase<D>& dy, GradMode mode = GradMode::overwrite) {
    start_backward(ws, dy);
    backward_layer<num_layers - 1>(ws, mode, static_cast<Input*>(nullptr));
  }
  /// As above, and writes dL/dx (inputs x B) into dx.
  template <class D>
  void backward(Workspace& ws, const Eigen::MatrixBase<D>& dy, Input& dx, GradMode mode = GradMode::overwrite) {
    start_backward(ws, dy);
    backward_layer<num_layers - 1>(ws, mode, &dx);
  }

  /// "loca::nn::Mlp float tanh 2-64-64-64-64-6": checked when loading.
  static std::string layout() {
    std::string s = std::string("loca::nn::Mlp ") + detail::scalar_name<S>() + ' ' + std::string(Act::name) + ' ';
    for (std::size_t l = 0; l < sizes.size(); ++l) s += (l ? "-" : "") + std::to_string(sizes[l]);
    return s;
  }

  /// Save format (format_version 1), in loca::Archive encoding: uint32 format_version; the
  /// layout() string (uint64 length, bytes); the parameters as an Eigen vector (uint64 rows =
  /// num_parameters, uint64 cols = 1, then each value as a little-endian float or double, in the
  /// storage order above). Gradients and workspaces are not saved.
  template <class Ar>
  void io(Ar& ar) {
    std::uint32_t version = format_version;
    std::string kind = layout();
    ar(version, kind);
    loca::detail::require(version == format_version,
                          "loca::nn::Mlp: unsupported save format version " + std::to_string(version));
    loca::detail::require(kind == layout(), "loca::nn::Mlp: the file holds '" + kind + "', not '" + layout() + "'");
    ar(params_);
    loca::detail::require(params_.size() == num_parameters, "loca::nn::Mlp: corrupt parameter count");
    if constexpr (is_loading<Ar>) grads_.setZero(num_parameters);
  }

 private:
  template <int... L>
  void forward_layers(Workspace& ws, std::integer_sequence<int, L...>) const {
    (forward_layer<L>(ws), ...);
  }
  template <int L>
  void forward_layer(Workspace& ws) const {
    const auto& in = std::get<L>(ws.a_);
    auto& out = std::get<L + 1>(ws.a_);
    constexpr Eigen::Index M = sizes[L + 1], K = sizes[L];
    if (ws.own_[L][0])
      detail::layer_product<S>(M, in.cols(), K, params_.data() + offsets[L], M, in.data(), 1, K, out.data(), M, false);
    else
      out.noalias() = weight<L>() * in;
    const auto b = bias<L>();
    if constexpr (L + 1 == num_layers) {
      out.colwise() += b;
    } else {
      // Bias and activation in one pass, column by column: Eigen does not vectorise a
      // transcendental function over a colwise() broadcast.
      for (Eigen::Index j = 0; j < out.cols(); ++j) out.col(j) = Act::f((out.col(j) + b).array()).matrix();
    }
  }
  /// Whether layer L's forward product, weight gradient and input gradient at batch n go to
  /// detail::layer_product: where Eigen would use its blocked kernel for these very operand types.
  template <int L>
  static std::array<bool, 3> own_products(Eigen::Index n) {
    constexpr Eigen::Index out = sizes[L + 1], in = sizes[L];
    constexpr bool forward = detail::eigen_blocked_product<ConstWeightMap<L>, Batch<sizes[L]>>;
    constexpr bool dw = detail::eigen_blocked_product<Batch<sizes[L + 1]>, Eigen::Transpose<const Batch<sizes[L]>>>;
    constexpr bool gi = detail::eigen_blocked_product<Eigen::Transpose<WeightMap<L>>, Batch<sizes[L + 1]>>;
    return {forward && detail::layer_product_applies<S>(out, n, in), dw && detail::layer_product_applies<S>(out, in, n),
            L > 0 && gi && detail::layer_product_applies<S>(in, n, out)};
  }
  template <class D>
  void start_backward(Workspace& ws, const Eigen::MatrixBase<D>& dy) {
    detail::check(ws.batch() >= 1, "loca::nn::Mlp::backward: call forward with this workspace first");
    detail::check(dy.rows() == outputs && dy.cols() == ws.batch(),
                  "loca::nn::Mlp::backward: dy must be outputs x batch of the last forward pass");
    std::get<num_layers>(ws.g_) = dy;  // one small copy: dy may be an expression or alias ws
  }
  template <int L>
  void backward_layer(Workspace& ws, GradMode mode, Input* dx) {
    const auto& g = std::get<L + 1>(ws.g_);
    const auto& a = std::get<L>(ws.a_);
    auto dw = weight_gradient<L>();
    auto db = bias_gradient<L>();
    constexpr Eigen::Index M = sizes[L + 1], N = sizes[L];
    const bool overwrite = mode == GradMode::overwrite;
    if (ws.own_[L][1])  // dw = g a^T: B(k, j) = a(j, k)
      detail::layer_product<S>(M, N, g.cols(), g.data(), M, a.data(), N, 1, dw.data(), M, !overwrite);
    else if (overwrite)
      dw.noalias() = g * a.transpose();
    else
      dw.noalias() += g * a.transpose();
    if (overwrite)
      db = g.rowwise().sum();
    else
      db += g.rowwise().sum();
    if constexpr (L > 0) {
      auto& gi = std::get<L>(ws.g_);
      if (ws.own_[L][2]) {  // gi = W^T g, from a transposed copy of W
        if (ws.transposed_.size() < M * N) ws.transposed_.resize(max_weight_size);  // once per workspace
        detail::transpose_into<S>(params_.data() + offsets[L], M, N, ws.transposed_.data());
        detail::layer_product<S>(N, g.cols(), M, ws.transposed_.data(), N, g.data(), 1, M, gi.data(), N, false);
      } else {
        gi.noalias() = weight<L>().transpose() * g;
      }
      gi.array() *= Act::df(a.array());  // a = output of the hidden layer L - 1's activation
      backward_layer<L - 1>(ws, mode, dx);
    } else {
      if (dx) dx->noalias() = weight<0>().transpose() * g;
    }
  }

  Vector<S> params_, grads_;
};

/// The networks of nonlinear Dyna Q (Appendix C.4): 4 hidden layers of 64 tanh units.
template <int Inputs, int Outputs, class S = float>
using Mlp4x64Tanh = Mlp<S, Tanh, Inputs, 64, 64, 64, 64, Outputs>;

// == loca::nn::Adam ===========================================================================
//
// Adam as torch.optim.Adam (PyTorch 2.x, single-tensor path, amsgrad off), per parameter i at
// step t = 1, 2, ...:
//     g  = grad_i + weight_decay * p_i                  (L2 penalty; weight_decay 0 by default)
//     m  = m + (1 - beta1) (g - m)                      (torch: exp_avg.lerp_(g, 1 - beta1))
//     v  = beta2 v + (1 - beta2) g g
//     p  = p - (lr / (1 - beta1^t)) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
// The bias corrections are computed in double and rounded to S, as PyTorch computes them in
// Python floats. Defaults: lr 1e-3, beta1 0.9, beta2 0.999, eps 1e-8, weight_decay 0.
// Bit-for-bit agreement with PyTorch is not promised (summation order and fused multiply-add
// may differ); the formulas are the same.

struct AdamParams {
  double lr = 1e-3;
  double beta1 = 0.9;
  double beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 0.0;
  static constexpr const char* struct_name = "nn::AdamParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = AdamParams;
    const loca::detail::Range non_negative{0, loca::detail::infinity, false, true};
    f(field("lr", &P::lr, non_negative, "step size"));
    f(field("beta1", &P::beta1, {0, 1, false, true}, "decay of the first moment"));
    f(field("beta2", &P::beta2, {0, 1, false, true}, "decay of the second moment"));
    f(field("eps", &P::eps, non_negative, "added to the second moment's root"));
    f(field("weight_decay", &P::weight_decay, non_negative, "L2 penalty added to the gradient"));
  }
  void validate() const { validate_fields(*this); }
};

template <class S>
class Adam {
  static_assert(detail::is_scalar_v<S>, "loca::nn::Adam: the scalar type must be float or double");

 public:
  using Scalar = S;
  Adam() = default;
  /// An optimiser for n parameters (moments zero, step 0).
  explicit Adam(Eigen::Index n, AdamParams params = {}) : p_(params), m_(Vector<S>::Zero(n)), v_(Vector<S>::Zero(n)) {
    p_.validate();
  }
  template <Trainable T>
  explicit Adam(const T& net, AdamParams params = {}) : Adam(net.parameters().size(), params) {}

  /// One update of `params` with `grads` (flat vectors of this optimiser's size).
  void step(Eigen::Ref<Vector<S>> params, const Eigen::Ref<const Vector<S>>& grads) {
    detail::check(params.size() == m_.size() && grads.size() == m_.size(),
                  "loca::nn::Adam::step: parameter count differs from the optimiser's");
    ++t_;
    const double t = static_cast<double>(t_);
    const S step_size = static_cast<S>(p_.lr / (1.0 - std::pow(p_.beta1, t)));
    const S bc2_sqrt = static_cast<S>(std::sqrt(1.0 - std::pow(p_.beta2, t)));
    const S one_minus_b1 = static_cast<S>(1.0 - p_.beta1), b2 = static_cast<S>(p_.beta2),
            one_minus_b2 = static_cast<S>(1.0 - p_.beta2), eps = static_cast<S>(p_.eps),
            wd = static_cast<S>(p_.weight_decay);
    // In chunks small enough to stay in the L1 cache, so that the three passes (first moment,
    // second moment, parameters) read each value from memory once. The per-element arithmetic is
    // unchanged.
    const Eigen::Index n = m_.size();
    for (Eigen::Index i = 0; i < n; i += adam_chunk) {
      const Eigen::Index len = std::min(adam_chunk, n - i);
      auto m = m_.segment(i, len).array();
      auto v = v_.segment(i, len).array();
      auto p = params.segment(i, len).array();
      const auto g = grads.segment(i, len).array();
      if (p_.weight_decay == 0.0) {
        m += one_minus_b1 * (g - m);
        v = v * b2 + one_minus_b2 * g * g;
      } else {
        m += one_minus_b1 * ((g + wd * p) - m);
        v = v * b2 + one_minus_b2 * (g + wd * p).square();
      }
      p += (-step_size) * (m / (v.sqrt() / bc2_sqrt + eps));
    }
  }
  template <Trainable T>
  void step(T& net) {
    static_assert(std::is_same_v<typename T::Scalar, S>, "loca::nn::Adam::step: network and optimiser scalar types differ");
    step(net.parameters(), net.gradients());
  }

  const AdamParams& params() const { return p_; }
  void set_learning_rate(double lr) {
    p_.lr = lr;
    p_.validate();
  }
  std::int64_t steps() const { return t_; }
  Eigen::Index size() const { return m_.size(); }
  const Vector<S>& first_moment() const { return m_; }
  const Vector<S>& second_moment() const { return v_; }

  /// Save format (format_version 1): uint32 format_version; string "loca::nn::Adam float" (or
  /// double); the five AdamParams as doubles (lr, beta1, beta2, eps, weight_decay); int64 step
  /// count; the first and second moments as Eigen vectors (uint64 rows, uint64 cols = 1,
  /// values). Loading replaces the hyperparameters with the saved ones.
  template <class Ar>
  void io(Ar& ar) {
    std::uint32_t version = format_version;
    const std::string expected = std::string("loca::nn::Adam ") + detail::scalar_name<S>();
    std::string kind = expected;
    ar(version, kind);
    loca::detail::require(version == format_version,
                          "loca::nn::Adam: unsupported save format version " + std::to_string(version));
    loca::detail::require(kind == expected, "loca::nn::Adam: the file holds '" + kind + "', not '" + expected + "'");
    ar(p_.lr, p_.beta1, p_.beta2, p_.eps, p_.weight_decay, t_, m_, v_);
    p_.validate();
    loca::detail::require(m_.size() == v_.size() && t_ >= 0, "loca::nn::Adam: corrupt optimiser state");
  }

 private:
  static constexpr Eigen::Index adam_chunk = 512;  // values per chunk of step(): 4 arrays of 2 KiB (float)
  AdamParams p_;
  std::int64_t t_ = 0;
  Vector<S> m_, v_;
};

// == loca::nn: clipping and target networks ===================================================
//
// clip_grad_norm(max_norm, nets...) as torch.nn.utils.clip_grad_norm_ with norm_type 2: the
// Euclidean norm of all gradients together; if max_norm / (norm + 1e-6) < 1, every gradient is
// multiplied by that factor. Returns the norm before clipping. Choice: the squared norm is
// accumulated in double (PyTorch uses the gradients' type).
// copy_parameters(from, to) copies the parameters (not the gradients), e.g. into a target network.

template <Trainable... T>
double clip_grad_norm(double max_norm, T&... nets) {
  static_assert(sizeof...(T) >= 1, "loca::nn::clip_grad_norm: give at least one network");
  detail::check(max_norm > 0.0, "loca::nn::clip_grad_norm: max_norm must be positive");
  double squared = 0.0;
  ((squared += nets.gradients().template cast<double>().squaredNorm()), ...);
  const double norm = std::sqrt(squared);
  const double coefficient = max_norm / (norm + 1e-6);
  if (coefficient < 1.0) ((nets.gradients() *= static_cast<typename T::Scalar>(coefficient)), ...);
  return norm;
}

template <Trainable T>
void copy_parameters(const T& from, T& to) {
  detail::check(from.parameters().size() == to.parameters().size(),
                "loca::nn::copy_parameters: the networks have different parameter counts");
  to.parameters() = from.parameters();
}

// == loca::nn::Parameters =====================================================================
//
// The parameter store of the tape: named matrices in one flat vector, with a flat gradient
// vector of the same layout (so Adam, clipping, copies and save/load work as for Mlp). add()
// returns an Id; value(id) and grad(id) are Eigen maps into the flat vectors. Register every
// parameter before training: add() may move the storage, which invalidates earlier maps (never
// the Ids). The tape adds gradients into grad(); call zero_grad() before each backward pass
// (as with PyTorch).

template <class S>
class Parameters {
  static_assert(detail::is_scalar_v<S>, "loca::nn::Parameters: the scalar type must be float or double");

 public:
  using Scalar = S;
  struct Id {
    int index = -1;
  };

  /// A new zero matrix parameter of rows x cols.
  Id add(const std::string& name, Eigen::Index rows, Eigen::Index cols) {
    loca::detail::require(rows >= 1 && cols >= 1, "loca::nn::Parameters::add: '" + name + "' has an empty shape");
    const Eigen::Index offset = values_.size();
    entries_.push_back({name, offset, rows, cols});
    values_.conservativeResize(offset + rows * cols);
    values_.tail(rows * cols).setZero();
    grads_.conservativeResize(values_.size());
    grads_.tail(rows * cols).setZero();
    return Id{static_cast<int>(entries_.size()) - 1};
  }

  /// Fills parameter `id` with U(-bound, bound) drawn from rng in column-major order.
  void init_uniform(Id id, double bound, Rng& rng) {
    auto v = value(id);
    for (Eigen::Index i = 0; i < v.size(); ++i) v.data()[i] = static_cast<S>(rng.uniform(-bound, bound));
  }

  Eigen::Map<Matrix<S>> value(Id id) {
    const Entry& e = entry(id);
    return {values_.data() + e.offset, e.rows, e.cols};
  }
  Eigen::Map<const Matrix<S>> value(Id id) const {
    const Entry& e = entry(id);
    return {values_.data() + e.offset, e.rows, e.cols};
  }
  Eigen::Map<Matrix<S>> grad(Id id) {
    const Entry& e = entry(id);
    return {grads_.data() + e.offset, e.rows, e.cols};
  }
  const std::string& name(Id id) const { return entry(id).name; }
  int count() const { return static_cast<int>(entries_.size()); }

  Vector<S>& parameters() { return values_; }
  const Vector<S>& parameters() const { return values_; }
  Vector<S>& gradients() { return grads_; }
  const Vector<S>& gradients() const { return grads_; }
  void zero_grad() { grads_.setZero(); }

  /// "loca::nn::Parameters float; w 3x4; b 3x1; ...": checked when loading.
  std::string layout() const {
    std::string s = std::string("loca::nn::Parameters ") + detail::scalar_name<S>();
    for (const Entry& e : entries_) s += "; " + e.name + ' ' + std::to_string(e.rows) + 'x' + std::to_string(e.cols);
    return s;
  }

  /// Save format (format_version 1): uint32 format_version; the layout() string; the flat
  /// parameter vector (uint64 rows, uint64 cols = 1, values in registration order, each matrix
  /// column-major). Loading needs a store with the same layout (build the model, then load).
  template <class Ar>
  void io(Ar& ar) {
    std::uint32_t version = format_version;
    const std::string expected = layout();
    std::string kind = expected;
    ar(version, kind);
    loca::detail::require(version == format_version,
                          "loca::nn::Parameters: unsupported save format version " + std::to_string(version));
    loca::detail::require(kind == expected, "loca::nn::Parameters: the file holds '" + kind + "', not '" + expected + "'");
    const Eigen::Index n = values_.size();
    ar(values_);
    loca::detail::require(values_.size() == n, "loca::nn::Parameters: corrupt parameter count");
    if constexpr (is_loading<Ar>) grads_.setZero(n);
  }

 private:
  struct Entry {
    std::string name;
    Eigen::Index offset, rows, cols;
  };
  const Entry& entry(Id id) const {
    LOCA_ASSERT(id.index >= 0 && id.index < static_cast<int>(entries_.size()), "unknown parameter id");
    return entries_[static_cast<std::size_t>(id.index)];
  }
  std::vector<Entry> entries_;
  Vector<S> values_, grads_;
};

// == loca::nn::Tape ===========================================================================
//
// Reverse-mode differentiation over Eigen matrices (column = sample). Every operation computes
// its value at once and records itself; backward(loss) then propagates gradients from a 1 x 1
// loss to every recorded node that depends on an input or a parameter.
//
//     loca::nn::Tape<float> tape;
//     auto x = tape.constant(batch);                          // no gradient
//     auto w = tape.param(store, w_id), b = tape.param(store, b_id);
//     auto y = tape.tanh(tape.add_bias(tape.matmul(w, x), b));
//     auto loss = tape.mean(tape.squared_error(y, tape.constant(target)));
//     store.zero_grad();
//     tape.backward(loss);                                    // adds into store.grad(...)
//     adam.step(store);
//     tape.clear();                                           // keeps all buffers for reuse
//
// Operations (shapes: r x c; B = columns):
//   leaves      constant(m), input(m) (gradient readable with grad(v)), param(store, id)
//   linear      matmul(a, b), add(a, b), sub(a, b), mul(a, b) (elementwise), scale(a, s),
//               add_scalar(a, s), add_bias(a, b) (b: r x 1, added to every column),
//               mul_column(a, g) (g: r x 1, per-row gain), mul_row(a, w) (w: 1 x c, per column)
//   pointwise   activation(a, kind), tanh, sigmoid, relu, elu, softplus, exp, log, square
//   structure   concat_rows(a, b), slice_rows(a, begin, n), concat_cols, slice_cols
//   reductions  sum(a), mean(a) (1 x 1); sum_features(a) (1 x c, sums each column);
//               sum_batch(a) (r x 1, sums each row)
//   gradient    stop_gradient(a) (value passes, gradient does not), clamp_min(a, floor)
//               (gradient where a >= floor: free nats)
//   losses      (1 x B, summed over rows) squared_error(p, t), bce_with_logits(x, t),
//               gaussian_nll(mean, std, t), kl_diag_gaussian(m1, s1, m2, s2)
//   categorical rows in groups of `classes` (DreamerV2: 32 groups of 32): log_softmax(x, k),
//               kl_categorical(logits_p, logits_q, k) (1 x B, KL(p || q) summed over groups)
//   latents     sample_gaussian(mean, std, rng): mean + std * eps, eps ~ N(0, 1) drawn in
//               column-major order (reparameterised); sample_onehot(logits, k, rng): one-hot
//               samples per group with straight-through gradients (value onehot, gradient of
//               softmax(logits)), one rng.uniform() per group, columns in order
//   pixels      conv2d(x, w, shape), conv_transpose2d(x, w, shape), add_channel_bias(x, b, ch)
//
// Images are columns in PyTorch's CHW order (channel, row, column); conv2d weights are
// out x (in*k*k) with column index (c*k + ky)*k + kx (PyTorch's (out, in, kh, kw) flattened);
// conv_transpose2d weights are in x (out*k*k), PyTorch's (in, out, kh, kw) flattened. Both use
// im2col (col2im for the transposed one) and one matrix product per chunk of samples: the
// chunk's im2col buffer is bounded (set_conv_scratch_limit, 1 MiB of floats by default, about a
// core's L2 cache, so that a chunk stays in cache between its product and its col2im) and
// recomputed in backward instead of kept, so memory does not grow with the batch. Speed: the
// GEMM plus copies; no Winograd or FFT.
//
// Parameters are read in place when recorded: do not update them (Adam) between recording and
// backward(). A Tape is single-threaded; use one per thread. After an exception, clear() it.

struct Var {
  int index = -1;
};

/// Geometry of a 2-D convolution or transposed convolution (square kernel, same stride and
/// padding in both directions, as the DreamerV2 and PlaNet encoders and decoders use).
struct Conv2dShape {
  int in_channels = 1, out_channels = 1;
  int height = 1, width = 1;  ///< of the input image
  int kernel = 1, stride = 1, padding = 0;
  int output_padding = 0;  ///< transposed convolution only (PyTorch's output_padding)
};
inline int conv2d_output_size(int in, int kernel, int stride, int padding) {
  return (in + 2 * padding - kernel) / stride + 1;
}
inline int conv_transpose2d_output_size(int in, int kernel, int stride, int padding, int output_padding) {
  return (in - 1) * stride - 2 * padding + kernel + output_padding;
}

namespace detail {
// One image of `channels` x height x width (CHW) seen through a kernel at grid_h x grid_w
// positions: im2col writes column col0 + gy*grid_w + gx of `cols` (leading dimension
// channels*k*k) with the pixels under the kernel at that position (0 outside the image);
// col2im adds such columns back into the image.
struct ConvGrid {
  Eigen::Index channels, height, width, kernel, stride, padding, grid_h, grid_w;
};
// Without padding every kernel position lies inside the image (the output sizes guarantee it):
// no bounds checks, and a kernel row of compile-time length K is one short vector copy.
// Add: image += col2im(cols) (Img mutable, Col const); else cols = im2col(image).
template <int K, bool Add, class Img, class Col>
void unpadded_cols(Img* image, const ConvGrid& g, Col* cols, Eigen::Index col0) {
  const Eigen::Index k = K > 0 ? K : g.kernel, plane = g.height * g.width;
  Col* col = cols + col0 * g.channels * k * k;
  for (Eigen::Index gy = 0; gy < g.grid_h; ++gy)
    for (Eigen::Index gx = 0; gx < g.grid_w; ++gx) {
      Img* corner = image + gy * g.stride * g.width + gx * g.stride;
      for (Eigen::Index c = 0; c < g.channels; ++c)
        for (Eigen::Index ky = 0; ky < k; ++ky, col += k) {
          Img* row = corner + c * plane + ky * g.width;
          if constexpr (K > 0) {  // short vector operations at any optimisation level
            using Row = Eigen::Array<std::remove_const_t<Img>, K, 1>;
            if constexpr (Add) Eigen::Map<Row>(row) += Eigen::Map<const Row>(col);
            else std::memcpy(col, row, K * sizeof(Col));
          } else {
            for (Eigen::Index kx = 0; kx < k; ++kx) {
              if constexpr (Add) row[kx] += col[kx];
              else col[kx] = row[kx];
            }
          }
        }
    }
}
template <bool Add, class Img, class Col>
void unpadded_cols_dispatch(Img* image, const ConvGrid& g, Col* cols, Eigen::Index col0) {
  switch (g.kernel) {
    case 4: return unpadded_cols<4, Add>(image, g, cols, col0);
    case 5: return unpadded_cols<5, Add>(image, g, cols, col0);
    case 6: return unpadded_cols<6, Add>(image, g, cols, col0);
    default: return unpadded_cols<0, Add>(image, g, cols, col0);
  }
}
template <class S>
void im2col(const S* image, const ConvGrid& g, S* cols, Eigen::Index col0) {
  if (g.padding == 0) return unpadded_cols_dispatch<false>(image, g, cols, col0);
  const Eigen::Index ld = g.channels * g.kernel * g.kernel;
  for (Eigen::Index gy = 0; gy < g.grid_h; ++gy)
    for (Eigen::Index gx = 0; gx < g.grid_w; ++gx) {
      S* dst = cols + (col0 + gy * g.grid_w + gx) * ld;
      for (Eigen::Index c = 0; c < g.channels; ++c)
        for (Eigen::Index ky = 0; ky < g.kernel; ++ky) {
          const Eigen::Index y = gy * g.stride - g.padding + ky;
          for (Eigen::Index kx = 0; kx < g.kernel; ++kx) {
            const Eigen::Index x = gx * g.stride - g.padding + kx;
            *dst++ = (y >= 0 && y < g.height && x >= 0 && x < g.width) ? image[(c * g.height + y) * g.width + x] : S(0);
          }
        }
    }
}
template <class S>
void col2im(const S* cols, const ConvGrid& g, S* image, Eigen::Index col0) {
  if (g.padding == 0) return unpadded_cols_dispatch<true>(image, g, cols, col0);
  const Eigen::Index ld = g.channels * g.kernel * g.kernel;
  for (Eigen::Index gy = 0; gy < g.grid_h; ++gy)
    for (Eigen::Index gx = 0; gx < g.grid_w; ++gx) {
      const S* src = cols + (col0 + gy * g.grid_w + gx) * ld;
      for (Eigen::Index c = 0; c < g.channels; ++c)
        for (Eigen::Index ky = 0; ky < g.kernel; ++ky) {
          const Eigen::Index y = gy * g.stride - g.padding + ky;
          for (Eigen::Index kx = 0; kx < g.kernel; ++kx, ++src) {
            const Eigen::Index x = gx * g.stride - g.padding + kx;
            if (y >= 0 && y < g.height && x >= 0 && x < g.width) image[(c * g.height + y) * g.width + x] += *src;
          }
        }
    }
}
// Images as columns, (channels*P) x B with sample b's channel c at rows c*P .. c*P + P - 1,
// versus channels x (count*P) for columns b0 .. b0 + count - 1 (the layout of the GEMMs).
template <class In, class Out>
void images_to_channels(const In& x, Eigen::Index b0, Eigen::Index count, Eigen::Index channels, Eigen::Index pixels,
                        Out&& out) {
  for (Eigen::Index b = 0; b < count; ++b)
    for (Eigen::Index p = 0; p < pixels; ++p)
      for (Eigen::Index c = 0; c < channels; ++c) out(c, b * pixels + p) = x(c * pixels + p, b0 + b);
}
template <bool Add, class M, class Out>  // Add: out += the images, else out = them
void channels_to_images(const M& m, Eigen::Index b0, Eigen::Index channels, Eigen::Index pixels, Out& out) {
  const Eigen::Index count = m.cols() / pixels;
  for (Eigen::Index b = 0; b < count; ++b)
    for (Eigen::Index c = 0; c < channels; ++c)
      for (Eigen::Index p = 0; p < pixels; ++p) {
        if constexpr (Add) out(c * pixels + p, b0 + b) += m(c, b * pixels + p);
        else out(c * pixels + p, b0 + b) = m(c, b * pixels + p);
      }
}
inline void check_conv_shape(const Conv2dShape& s, bool transposed) {
  check(s.in_channels >= 1 && s.out_channels >= 1 && s.height >= 1 && s.width >= 1 && s.kernel >= 1 &&
            s.stride >= 1 && s.padding >= 0,
        "loca::nn::Conv2dShape: channels, image size, kernel and stride must be positive, padding >= 0");
  if (transposed) {
    check(s.output_padding >= 0 && s.output_padding < s.stride,
          "loca::nn::Conv2dShape: output_padding must lie in [0, stride)");
    check(conv_transpose2d_output_size(s.height, s.kernel, s.stride, s.padding, s.output_padding) >= 1 &&
              conv_transpose2d_output_size(s.width, s.kernel, s.stride, s.padding, s.output_padding) >= 1,
          "loca::nn::Conv2dShape: the transposed convolution's output would be empty");
  } else {
    check(s.output_padding == 0, "loca::nn::Conv2dShape: output_padding is for transposed convolutions only");
    check(s.height + 2 * s.padding >= s.kernel && s.width + 2 * s.padding >= s.kernel,
          "loca::nn::Conv2dShape: the kernel is larger than the padded image");
  }
}
}  // namespace detail

template <class S>
class Tape {
  static_assert(detail::is_scalar_v<S>, "loca::nn::Tape: the scalar type must be float or double");

 public:
  using Scalar = S;
  using Mat = Matrix<S>;
  using ConstMap = Eigen::Map<const Mat>;
  using ParamId = typename Parameters<S>::Id;

  /// Forgets every node but keeps their buffers, so a tape reused for same-shaped work stops
  /// allocating after its first use.
  void clear() { size_ = 0; }
  int size() const { return size_; }

  /// Convolutions work on chunks of samples whose im2col buffer holds about this many scalars
  /// (default 2^18: 1 MiB in float); memory for convolutions is then bounded whatever the batch.
  void set_conv_scratch_limit(Eigen::Index scalars) {
    loca::detail::require(scalars >= 1, "loca::nn::Tape::set_conv_scratch_limit: the limit must be positive");
    conv_scratch_ = scalars;
  }
  Eigen::Index conv_scratch_limit() const { return conv_scratch_; }

  // -- leaves --------------------------------------------------------------------------------
  template <class D>
  Var constant(const Eigen::MatrixBase<D>& m) {
    const Var r = push(Op::constant, {});
    node(r).value = m;
    return r;
  }
  /// A leaf whose gradient is kept: read it with grad(v) after backward.
  template <class D>
  Var input(const Eigen::MatrixBase<D>& m) {
    const Var r = push(Op::input, {});
    Node& n = node(r);
    n.value = m;
    n.needs_grad = true;
    return r;
  }
  /// A parameter of `store`: its value is read in place, backward adds into store.grad(id).
  Var param(Parameters<S>& store, ParamId id) {
    const Var r = push(Op::param, {});
    Node& n = node(r);
    n.store = &store;
    n.param = id;
    n.needs_grad = true;
    return r;
  }

  /// The value of a node (a map: parameters are read in place).
  ConstMap value(Var v) const { return val(v); }
  /// dL/dv after backward (zero where the loss does not depend on v).
  const Mat& grad(Var v) {
    Node& n = node(v);
    if (!n.has_grad) {
      const auto x = val(v);
      n.grad.setZero(x.rows(), x.cols());
    }
    return n.grad;
  }

  // -- linear --------------------------------------------------------------------------------
  Var matmul(Var a, Var b) {
    detail::check(val(a).cols() == val(b).rows(), "loca::nn::Tape::matmul: inner dimensions differ");
    const Var r = push(Op::matmul, {a, b});
    node(r).value.noalias() = val(a) * val(b);
    return r;
  }
  Var add(Var a, Var b) {
    check_same(a, b, "loca::nn::Tape::add: shapes differ");
    const Var r = push(Op::add, {a, b});
    node(r).value = val(a) + val(b);
    return r;
  }
  Var sub(Var a, Var b) {
    check_same(a, b, "loca::nn::Tape::sub: shapes differ");
    const Var r = push(Op::sub, {a, b});
    node(r).value = val(a) - val(b);
    return r;
  }
  Var mul(Var a, Var b) {
    check_same(a, b, "loca::nn::Tape::mul: shapes differ");
    const Var r = push(Op::mul, {a, b});
    node(r).value = val(a).cwiseProduct(val(b));
    return r;
  }
  Var scale(Var a, S s) {
    const Var r = push(Op::scale, {a});
    node(r).s = s;
    node(r).value = s * val(a);
    return r;
  }
  Var add_scalar(Var a, S s) {
    const Var r = push(Op::add_scalar, {a});
    node(r).value = val(a).array() + s;
    return r;
  }
  Var add_bias(Var a, Var bias) {
    detail::check(val(bias).cols() == 1 && val(bias).rows() == val(a).rows(),
                  "loca::nn::Tape::add_bias: the bias must be a column of the input's height");
    const Var r = push(Op::add_bias, {a, bias});
    node(r).value = val(a).colwise() + val(bias).col(0);
    return r;
  }
  Var mul_column(Var a, Var gain) {
    detail::check(val(gain).cols() == 1 && val(gain).rows() == val(a).rows(),
                  "loca::nn::Tape::mul_column: the gain must be a column of the input's height");
    const Var r = push(Op::mul_column, {a, gain});
    node(r).value = (val(a).array().colwise() * val(gain).col(0).array()).matrix();
    return r;
  }
  Var mul_row(Var a, Var weight) {
    detail::check(val(weight).rows() == 1 && val(weight).cols() == val(a).cols(),
                  "loca::nn::Tape::mul_row: the weight must be a row of the input's width");
    const Var r = push(Op::mul_row, {a, weight});
    node(r).value = (val(a).array().rowwise() * val(weight).row(0).array()).matrix();
    return r;
  }

  // -- pointwise -----------------------------------------------------------------------------
  Var activation(Var a, ActivationKind kind) {
    const Var r = push(Op::activation, {a});
    Node& n = node(r);
    n.kind = kind;
    const auto x = val(a);
    detail::with_activation(kind, [&](auto act) { n.value = decltype(act)::f(x.array()).matrix(); });
    return r;
  }
  Var tanh(Var a) { return activation(a, ActivationKind::tanh); }
  Var sigmoid(Var a) { return activation(a, ActivationKind::sigmoid); }
  Var relu(Var a) { return activation(a, ActivationKind::relu); }
  Var elu(Var a) { return activation(a, ActivationKind::elu); }
  Var softplus(Var a) { return activation(a, ActivationKind::softplus); }
  Var exp(Var a) {
    const Var r = push(Op::exp, {a});
    node(r).value = val(a).array().exp().matrix();
    return r;
  }
  Var log(Var a) {
    const Var r = push(Op::log, {a});
    node(r).value = val(a).array().log().matrix();
    return r;
  }
  Var square(Var a) {
    const Var r = push(Op::square, {a});
    node(r).value = val(a).array().square().matrix();
    return r;
  }

  // -- structure -----------------------------------------------------------------------------
  Var concat_rows(Var a, Var b) {
    detail::check(val(a).cols() == val(b).cols(), "loca::nn::Tape::concat_rows: column counts differ");
    const Var r = push(Op::concat_rows, {a, b});
    Node& n = node(r);
    n.value.resize(val(a).rows() + val(b).rows(), val(a).cols());
    n.value.topRows(val(a).rows()) = val(a);
    n.value.bottomRows(val(b).rows()) = val(b);
    return r;
  }
  Var slice_rows(Var a, Eigen::Index begin, Eigen::Index count) {
    detail::check(begin >= 0 && count >= 1 && begin + count <= val(a).rows(),
                  "loca::nn::Tape::slice_rows: rows out of range");
    const Var r = push(Op::slice_rows, {a});
    node(r).i0 = begin;
    node(r).value = val(a).middleRows(begin, count);
    return r;
  }
  Var concat_cols(Var a, Var b) {
    detail::check(val(a).rows() == val(b).rows(), "loca::nn::Tape::concat_cols: row counts differ");
    const Var r = push(Op::concat_cols, {a, b});
    Node& n = node(r);
    n.value.resize(val(a).rows(), val(a).cols() + val(b).cols());
    n.value.leftCols(val(a).cols()) = val(a);
    n.value.rightCols(val(b).cols()) = val(b);
    return r;
  }
  Var slice_cols(Var a, Eigen::Index begin, Eigen::Index count) {
    detail::check(begin >= 0 && count >= 1 && begin + count <= val(a).cols(),
                  "loca::nn::Tape::slice_cols: columns out of range");
    const Var r = push(Op::slice_cols, {a});
    node(r).i0 = begin;
    node(r).value = val(a).middleCols(begin, count);
    return r;
  }

  // -- reductions ----------------------------------------------------------------------------
  Var sum(Var a) {
    const Var r = push(Op::sum, {a});
    node(r).value.setConstant(1, 1, val(a).sum());
    return r;
  }
  Var mean(Var a) {
    detail::check(val(a).size() > 0, "loca::nn::Tape::mean: empty input");
    const Var r = push(Op::mean, {a});
    node(r).value.setConstant(1, 1, val(a).mean());
    return r;
  }
  Var sum_features(Var a) {
    const Var r = push(Op::sum_features, {a});
    node(r).value = val(a).colwise().sum();
    return r;
  }
  Var sum_batch(Var a) {
    const Var r = push(Op::sum_batch, {a});
    node(r).value = val(a).rowwise().sum();
    return r;
  }

  // -- gradient control ----------------------------------------------------------------------
  Var stop_gradient(Var a) {
    const Var r = push(Op::stop_gradient, {a});
    node(r).value = val(a);
    node(r).needs_grad = false;
    return r;
  }
  Var clamp_min(Var a, S floor) {
    const Var r = push(Op::clamp_min, {a});
    node(r).s = floor;
    node(r).value = val(a).cwiseMax(floor);
    return r;
  }

  // -- losses (one value per column) ---------------------------------------------------------
  Var squared_error(Var prediction, Var target) {
    check_same(prediction, target, "loca::nn::Tape::squared_error: shapes differ");
    const Var r = push(Op::squared_error, {prediction, target});
    node(r).value = S(0.5) * (val(prediction) - val(target)).colwise().squaredNorm();
    return r;
  }
  Var bce_with_logits(Var logits, Var target) {
    check_same(logits, target, "loca::nn::Tape::bce_with_logits: shapes differ");
    const Var r = push(Op::bce_logits, {logits, target});
    const auto x = val(logits), t = val(target);
    Node& n = node(r);
    n.value.setZero(1, x.cols());
    for (Eigen::Index j = 0; j < x.cols(); ++j)
      for (Eigen::Index i = 0; i < x.rows(); ++i) n.value(0, j) += detail::bce_logits_value(x(i, j), t(i, j));
    return r;
  }
  Var gaussian_nll(Var mean, Var stddev, Var target) {
    check_same(mean, stddev, "loca::nn::Tape::gaussian_nll: mean and stddev differ in shape");
    check_same(mean, target, "loca::nn::Tape::gaussian_nll: mean and target differ in shape");
    detail::check((val(stddev).array() > S(0)).all(), "loca::nn::Tape::gaussian_nll: stddev must be positive");
    const Var r = push(Op::gaussian_nll, {mean, stddev, target});
    const auto m = val(mean), s = val(stddev), t = val(target);
    Node& n = node(r);
    n.value.setZero(1, m.cols());
    for (Eigen::Index j = 0; j < m.cols(); ++j)
      for (Eigen::Index i = 0; i < m.rows(); ++i) n.value(0, j) += detail::gaussian_nll_value(m(i, j), s(i, j), t(i, j));
    return r;
  }
  Var kl_diag_gaussian(Var mean1, Var stddev1, Var mean2, Var stddev2) {
    check_same(mean1, stddev1, "loca::nn::Tape::kl_diag_gaussian: shapes differ");
    check_same(mean1, mean2, "loca::nn::Tape::kl_diag_gaussian: shapes differ");
    check_same(mean1, stddev2, "loca::nn::Tape::kl_diag_gaussian: shapes differ");
    detail::check((val(stddev1).array() > S(0)).all() && (val(stddev2).array() > S(0)).all(),
                  "loca::nn::Tape::kl_diag_gaussian: stddevs must be positive");
    const Var r = push(Op::kl_gaussian, {mean1, stddev1, mean2, stddev2});
    const auto m1 = val(mean1), s1 = val(stddev1), m2 = val(mean2), s2 = val(stddev2);
    Node& n = node(r);
    n.value.setZero(1, m1.cols());
    for (Eigen::Index j = 0; j < m1.cols(); ++j)
      for (Eigen::Index i = 0; i < m1.rows(); ++i)
        n.value(0, j) += detail::kl_gauss_value(m1(i, j), s1(i, j), m2(i, j), s2(i, j));
    return r;
  }

  // -- categorical ---------------------------------------------------------------------------
  /// Log-softmax over each group of `classes` consecutive rows.
  Var log_softmax(Var logits, int classes) {
    check_groups(logits, classes, "loca::nn::Tape::log_softmax");
    const Var r = push(Op::log_softmax, {logits});
    node(r).i0 = classes;
    log_softmax_into(val(logits), classes, node(r).value);
    return r;
  }
  /// KL(p || q) of the categoricals softmax(logits_p) and softmax(logits_q), per group, summed
  /// over the groups of each column (1 x B).
  Var kl_categorical(Var logits_p, Var logits_q, int classes) {
    check_same(logits_p, logits_q, "loca::nn::Tape::kl_categorical: shapes differ");
    check_groups(logits_p, classes, "loca::nn::Tape::kl_categorical");
    const Var r = push(Op::kl_categorical, {logits_p, logits_q});
    Node& n = node(r);
    n.i0 = classes;
    log_softmax_into(val(logits_p), classes, n.aux);   // log p
    log_softmax_into(val(logits_q), classes, n.aux2);  // log q
    n.value = (n.aux.array().exp() * (n.aux - n.aux2).array()).matrix().colwise().sum();
    return r;
  }

  // -- latents -------------------------------------------------------------------------------
  /// mean + stddev * eps with eps ~ N(0, 1) from rng (column-major order); gradients flow to
  /// mean and stddev (the reparameterisation trick).
  Var sample_gaussian(Var mean, Var stddev, Rng& rng) {
    check_same(mean, stddev, "loca::nn::Tape::sample_gaussian: mean and stddev differ in shape");
    const Var r = push(Op::sample_gaussian, {mean, stddev});
    Node& n = node(r);
    const auto m = val(mean);
    n.aux.resize(m.rows(), m.cols());
    for (Eigen::Index i = 0; i < n.aux.size(); ++i) n.aux.data()[i] = static_cast<S>(rng.normal());
    n.value = m + val(stddev).cwiseProduct(n.aux);
    return r;
  }
  /// One-hot samples of softmax(logits) per group of `classes` rows; the gradient is that of
  /// softmax(logits) (straight-through: value = onehot + p - stop_gradient(p)). Draws one
  /// rng.uniform() per group, groups in order within a column, columns in order.
  Var sample_onehot(Var logits, int classes, Rng& rng) {
    check_groups(logits, classes, "loca::nn::Tape::sample_onehot");
    const Var r = push(Op::sample_onehot, {logits});
    Node& n = node(r);
    n.i0 = classes;
    log_softmax_into(val(logits), classes, n.aux);
    n.aux = n.aux.array().exp().matrix();  // probabilities
    n.value.setZero(n.aux.rows(), n.aux.cols());
    const Eigen::Index groups = n.aux.rows() / classes;
    for (Eigen::Index j = 0; j < n.aux.cols(); ++j)
      for (Eigen::Index g = 0; g < groups; ++g) {
        const Eigen::Index base = g * classes;
        double total = 0.0;
        for (int k = 0; k < classes; ++k) total += static_cast<double>(n.aux(base + k, j));
        const double u = rng.uniform() * total;
        double acc = 0.0;
        Eigen::Index pick = base + classes - 1;
        for (int k = 0; k < classes; ++k) {
          acc += static_cast<double>(n.aux(base + k, j));
          if (u < acc) {
            pick = base + k;
            break;
          }
        }
        n.value(pick, j) = S(1);
      }
    return r;
  }

  // -- pixels --------------------------------------------------------------------------------
  /// 2-D convolution (cross-correlation, as PyTorch). x: (in_channels*height*width) x B;
  /// w: out_channels x (in_channels*k*k); result: (out_channels*H'*W') x B with
  /// H' = (height + 2 padding - kernel) / stride + 1. No bias (add_channel_bias).
  Var conv2d(Var x, Var w, const Conv2dShape& shape) {
    detail::check_conv_shape(shape, false);
    const Eigen::Index kk = Eigen::Index(shape.kernel) * shape.kernel;
    detail::check(val(x).rows() == Eigen::Index(shape.in_channels) * shape.height * shape.width,
                  "loca::nn::Tape::conv2d: the input's rows are not in_channels*height*width");
    detail::check(val(w).rows() == shape.out_channels && val(w).cols() == shape.in_channels * kk,
                  "loca::nn::Tape::conv2d: the weight must be out_channels x (in_channels*kernel*kernel)");
    const Var r = push(Op::conv2d, {x, w});
    Node& n = node(r);
    n.conv = shape;
    const detail::ConvGrid g = conv_grid(shape);
    const auto X = val(x), W = val(w);
    const Eigen::Index batch = X.cols(), pixels = g.grid_h * g.grid_w, rows = shape.in_channels * kk;
    n.value.resize(shape.out_channels * pixels, batch);
    // The buffers only grow, and the product packs on the stack: a forward pass of the same
    // shapes again (acting from pixels) allocates nothing.
    for (Eigen::Index b0 = 0, step = chunk(rows * pixels); b0 < batch; b0 += step) {
      const Eigen::Index count = std::min(step, batch - b0);
      auto cols = grown(conv_a_, rows, count * pixels);  // (in*k*k) x (count*pixels)
      im2col_into(X, g, b0, count, cols.data());
      auto out = grown(conv_b_, shape.out_channels, count * pixels);
      detail::stack_product(W, cols, out);
      detail::channels_to_images<false>(out, b0, shape.out_channels, pixels, n.value);
    }
    return r;
  }
  /// 2-D transposed convolution (PyTorch's ConvTranspose2d: the gradient of conv2d with respect
  /// to its input). x: (in_channels*height*width) x B; w: in_channels x (out_channels*k*k);
  /// result: (out_channels*H'*W') x B, H' = (height - 1) stride - 2 padding + kernel +
  /// output_padding. No bias (add_channel_bias).
  Var conv_transpose2d(Var x, Var w, const Conv2dShape& shape) {
    detail::check_conv_shape(shape, true);
    const Eigen::Index kk = Eigen::Index(shape.kernel) * shape.kernel;
    detail::check(val(x).rows() == Eigen::Index(shape.in_channels) * shape.height * shape.width,
                  "loca::nn::Tape::conv_transpose2d: the input's rows are not in_channels*height*width");
    detail::check(val(w).rows() == shape.in_channels && val(w).cols() == shape.out_channels * kk,
                  "loca::nn::Tape::conv_transpose2d: the weight must be in_channels x (out_channels*kernel*kernel)");
    const Var r = push(Op::conv_transpose2d, {x, w});
    Node& n = node(r);
    n.conv = shape;
    const detail::ConvGrid g = transposed_grid(shape);
    const auto X = val(x), W = val(w);
    const Eigen::Index batch = X.cols(), in_pixels = Eigen::Index(shape.height) * shape.width;
    n.value.resize(g.channels * g.height * g.width, batch);
    for (Eigen::Index b0 = 0, step = chunk(shape.out_channels * kk * in_pixels); b0 < batch; b0 += step) {
      const Eigen::Index count = std::min(step, batch - b0);
      auto in = grown(conv_a_, shape.in_channels, count * in_pixels);
      detail::images_to_channels(X, b0, count, shape.in_channels, in_pixels, in);
      auto cols = grown(conv_b_, shape.out_channels * kk, count * in_pixels);
      cols.noalias() = W.transpose() * in;
      n.value.middleCols(b0, count).setZero();  // col2im adds
      for (Eigen::Index b = 0; b < count; ++b)
        detail::col2im(cols.data(), g, n.value.col(b0 + b).data(), b * in_pixels);
    }
    return r;
  }
  /// Adds bias[c] to every pixel of channel c: x is (channels*pixels) x B, bias channels x 1.
  Var add_channel_bias(Var x, Var bias, int channels) {
    detail::check(channels >= 1 && val(bias).rows() == channels && val(bias).cols() == 1 &&
                      val(x).rows() % channels == 0,
                  "loca::nn::Tape::add_channel_bias: the bias must be channels x 1 and divide the input's rows");
    const Var r = push(Op::add_channel_bias, {x, bias});
    Node& n = node(r);
    n.i0 = channels;
    const Eigen::Index pixels = val(x).rows() / channels;
    n.value = val(x);
    for (Eigen::Index c = 0; c < channels; ++c) n.value.middleRows(c * pixels, pixels).array() += val(bias)(c, 0);
    return r;
  }

  // -- backward ------------------------------------------------------------------------------
  /// Back-propagates from a 1 x 1 loss: gradients of inputs become readable with grad(), and
  /// parameter gradients are added into their stores.
  void backward(Var loss) {
    detail::check(val(loss).rows() == 1 && val(loss).cols() == 1,
                  "loca::nn::Tape::backward: the loss must be 1 x 1 (use sum or mean)");
    backward(loss, Mat::Ones(1, 1));
  }
  /// Back-propagates a seed gradient dL/d(out) of out's shape.
  template <class D>
  void backward(Var out, const Eigen::MatrixBase<D>& seed) {
    detail::check(seed.rows() == val(out).rows() && seed.cols() == val(out).cols(),
                  "loca::nn::Tape::backward: the seed's shape differs from the node's");
    for (int i = 0; i < size_; ++i) nodes_[static_cast<std::size_t>(i)].has_grad = false;
    Node& n = node(out);
    if (!n.needs_grad) return;
    n.grad = seed;
    n.has_grad = true;
    for (int i = out.index; i >= 0; --i) {
      Node& m = nodes_[static_cast<std::size_t>(i)];
      if (m.needs_grad && m.has_grad) backprop(m);
    }
  }

 private:
  enum class Op : std::uint8_t {
    constant, input, param, matmul, add, sub, mul, scale, add_scalar, add_bias, mul_column, mul_row,
    activation, exp, log, square, concat_rows, slice_rows, concat_cols, slice_cols, sum, mean,
    sum_features, sum_batch, stop_gradient, clamp_min, squared_error, bce_logits, gaussian_nll,
    kl_gaussian, log_softmax, kl_categorical, sample_gaussian, sample_onehot, conv2d,
    conv_transpose2d, add_channel_bias
  };
  struct Node {
    Op op = Op::constant;
    std::array<int, 4> in{-1, -1, -1, -1};
    bool needs_grad = false, has_grad = false;
    ActivationKind kind = ActivationKind::identity;
    S s = 0;
    Eigen::Index i0 = 0;
    Conv2dShape conv{};
    Parameters<S>* store = nullptr;
    ParamId param{};
    Mat value, grad, aux, aux2;
  };

  Node& node(Var v) {
    LOCA_ASSERT(v.index >= 0 && v.index < size_, "Var does not belong to this tape (or the tape was cleared)");
    return nodes_[static_cast<std::size_t>(v.index)];
  }
  const Node& node(Var v) const {
    LOCA_ASSERT(v.index >= 0 && v.index < size_, "Var does not belong to this tape (or the tape was cleared)");
    return nodes_[static_cast<std::size_t>(v.index)];
  }
  ConstMap val(Var v) const {
    const Node& n = node(v);
    if (n.op == Op::param) {
      const Parameters<S>& store = *n.store;
      return store.value(n.param);
    }
    return ConstMap(n.value.data(), n.value.rows(), n.value.cols());
  }
  ConstMap val(int i) const { return val(Var{i}); }

  Var push(Op op, std::initializer_list<Var> inputs) {
    bool needs = false;
    for (Var v : inputs) needs = needs || node(v).needs_grad;  // also checks each v
    if (size_ == static_cast<int>(nodes_.size())) nodes_.emplace_back();
    Node& n = nodes_[static_cast<std::size_t>(size_)];
    n.op = op;
    n.in = {-1, -1, -1, -1};
    std::size_t k = 0;
    for (Var v : inputs) n.in[k++] = v.index;
    n.needs_grad = needs;
    n.has_grad = false;
    n.store = nullptr;
    return Var{size_++};
  }
  /// The gradient buffer of input k of n, zeroed on first use in this backward pass; null when
  /// that input needs no gradient.
  Mat* acc(const Node& n, std::size_t k) {
    bool fresh = false;
    Mat* g = acc_unset(n, k, fresh);
    if (fresh) g->setZero();
    return g;
  }
  /// As acc, but a buffer on its first use is sized and not zeroed (fresh = true): the caller
  /// writes every entry, chunk by chunk while they are in cache.
  Mat* acc_unset(const Node& n, std::size_t k, bool& fresh) {
    const int i = n.in[k];
    Node& m = nodes_[static_cast<std::size_t>(i)];
    fresh = false;
    if (!m.needs_grad) return nullptr;
    if (!m.has_grad) {
      const auto x = val(i);
      m.grad.resize(x.rows(), x.cols());
      m.has_grad = true;
      fresh = true;
    }
    return &m.grad;
  }
  void check_same(Var a, Var b, const char* message) const {
    detail::check(val(a).rows() == val(b).rows() && val(a).cols() == val(b).cols(), message);
  }
  void check_groups(Var a, int classes, const char* who) const {
    detail::check(classes >= 1 && val(a).rows() % classes == 0, who);
  }
  static void log_softmax_into(const ConstMap& x, int classes, Mat& out) {
    out.resize(x.rows(), x.cols());
    const Eigen::Index groups = x.rows() / classes;
    for (Eigen::Index j = 0; j < x.cols(); ++j)
      for (Eigen::Index g = 0; g < groups; ++g) {
        const auto seg = x.col(j).segment(g * classes, classes);
        const S mx = seg.maxCoeff();
        const S lse = mx + std::log((seg.array() - mx).exp().sum());
        out.col(j).segment(g * classes, classes) = seg.array() - lse;
      }
  }
  /// dL/dlogits = p * (G - sum_group(G * p)) for probabilities p (softmax backward).
  static void softmax_backward_add(const Mat& p, const Mat& g, int classes, Mat& out) {
    const Eigen::Index groups = p.rows() / classes;
    for (Eigen::Index j = 0; j < p.cols(); ++j)
      for (Eigen::Index k = 0; k < groups; ++k) {
        const auto ps = p.col(j).segment(k * classes, classes);
        const auto gs = g.col(j).segment(k * classes, classes);
        const S dot = ps.dot(gs);
        out.col(j).segment(k * classes, classes).array() += ps.array() * (gs.array() - dot);
      }
  }
  static detail::ConvGrid conv_grid(const Conv2dShape& s) {
    return {s.in_channels, s.height, s.width, s.kernel, s.stride, s.padding,
            conv2d_output_size(s.height, s.kernel, s.stride, s.padding),
            conv2d_output_size(s.width, s.kernel, s.stride, s.padding)};
  }
  // The transposed convolution's output is the image; its input positions are the grid.
  static detail::ConvGrid transposed_grid(const Conv2dShape& s) {
    return {s.out_channels,
            conv_transpose2d_output_size(s.height, s.kernel, s.stride, s.padding, s.output_padding),
            conv_transpose2d_output_size(s.width, s.kernel, s.stride, s.padding, s.output_padding),
            s.kernel,
            s.stride,
            s.padding,
            s.height,
            s.width};
  }

  void backprop(Node& n) {
    const Mat& G = n.grad;
    switch (n.op) {
      case Op::constant:
      case Op::input:
      case Op::stop_gradient:
        return;
      case Op::param:
        n.store->grad(n.param) += G;
        return;
      case Op::matmul: {
        const auto A = val(n.in[0]), B = val(n.in[1]);
        if (Mat* da = acc(n, 0)) da->noalias() += G * B.transpose();
        if (Mat* db = acc(n, 1)) db->noalias() += A.transpose() * G;
        return;
      }
      case Op::add:
        if (Mat* da = acc(n, 0)) *da += G;
        if (Mat* db = acc(n, 1)) *db += G;
        return;
      case Op::sub:
        if (Mat* da = acc(n, 0)) *da += G;
        if (Mat* db = acc(n, 1)) *db -= G;
        return;
      case Op::mul: {
        const auto A = val(n.in[0]), B = val(n.in[1]);
        if (Mat* da = acc(n, 0)) *da += G.cwiseProduct(B);
        if (Mat* db = acc(n, 1)) *db += G.cwiseProduct(A);
        return;
      }
      case Op::scale:
        if (Mat* da = acc(n, 0)) *da += n.s * G;
        return;
      case Op::add_scalar:
        if (Mat* da = acc(n, 0)) *da += G;
        return;
      case Op::add_bias:
        if (Mat* da = acc(n, 0)) *da += G;
        if (Mat* db = acc(n, 1)) *db += G.rowwise().sum();
        return;
      case Op::mul_column: {
        const auto A = val(n.in[0]), C = val(n.in[1]);
        if (Mat* da = acc(n, 0)) da->array() += G.array().colwise() * C.col(0).array();
        if (Mat* dc = acc(n, 1)) *dc += G.cwiseProduct(A).rowwise().sum();
        return;
      }
      case Op::mul_row: {
        const auto A = val(n.in[0]), W = val(n.in[1]);
        if (Mat* da = acc(n, 0)) da->array() += G.array().rowwise() * W.row(0).array();
        if (Mat* dw = acc(n, 1)) *dw += G.cwiseProduct(A).colwise().sum();
        return;
      }
      case Op::activation:
        if (Mat* da = acc(n, 0))
          detail::with_activation(n.kind, [&](auto act) { da->array() += G.array() * decltype(act)::df(n.value.array()); });
        return;
      case Op::exp:
        if (Mat* da = acc(n, 0)) *da += G.cwiseProduct(n.value);
        return;
      case Op::log:
        if (Mat* da = acc(n, 0)) da->array() += G.array() / val(n.in[0]).array();
        return;
      case Op::square:
        if (Mat* da = acc(n, 0)) da->array() += S(2) * G.array() * val(n.in[0]).array();
        return;
      case Op::concat_rows: {
        const Eigen::Index ra = val(n.in[0]).rows();
        if (Mat* da = acc(n, 0)) *da += G.topRows(ra);
        if (Mat* db = acc(n, 1)) *db += G.bottomRows(G.rows() - ra);
        return;
      }
      case Op::slice_rows:
        if (Mat* da = acc(n, 0)) da->middleRows(n.i0, G.rows()) += G;
        return;
      case Op::concat_cols: {
        const Eigen::Index ca = val(n.in[0]).cols();
        if (Mat* da = acc(n, 0)) *da += G.leftCols(ca);
        if (Mat* db = acc(n, 1)) *db += G.rightCols(G.cols() - ca);
        return;
      }
      case Op::slice_cols:
        if (Mat* da = acc(n, 0)) da->middleCols(n.i0, G.cols()) += G;
        return;
      case Op::sum:
        if (Mat* da = acc(n, 0)) da->array() += G(0, 0);
        return;
      case Op::mean:
        if (Mat* da = acc(n, 0)) da->array() += G(0, 0) / static_cast<S>(da->size());
        return;
      case Op::sum_features:
        if (Mat* da = acc(n, 0)) da->rowwise() += G.row(0);
        return;
      case Op::sum_batch:
        if (Mat* da = acc(n, 0)) da->colwise() += G.col(0);
        return;
      case Op::clamp_min:
        if (Mat* da = acc(n, 0)) da->array() += (val(n.in[0]).array() >= n.s).select(G.array(), S(0));
        return;
      case Op::squared_error: {
        const auto P = val(n.in[0]), T = val(n.in[1]);
        if (Mat* dp = acc(n, 0)) dp->array() += (P - T).array().rowwise() * G.row(0).array();
        if (Mat* dt = acc(n, 1)) dt->array() -= (P - T).array().rowwise() * G.row(0).array();
        return;
      }
      case Op::bce_logits: {
        const auto X = val(n.in[0]), T = val(n.in[1]);
        Mat* dx = acc(n, 0);
        Mat* dt = acc(n, 1);
        for (Eigen::Index j = 0; j < X.cols(); ++j)
          for (Eigen::Index i = 0; i < X.rows(); ++i) {
            if (dx) (*dx)(i, j) += G(0, j) * (detail::sigmoid(X(i, j)) - T(i, j));
            if (dt) (*dt)(i, j) -= G(0, j) * X(i, j);
          }
        return;
      }
      case Op::gaussian_nll: {
        const auto M = val(n.in[0]), D = val(n.in[1]), T = val(n.in[2]);
        Mat* dm = acc(n, 0);
        Mat* ds = acc(n, 1);
        Mat* dt = acc(n, 2);
        S gm, gs, gt;
        for (Eigen::Index j = 0; j < M.cols(); ++j)
          for (Eigen::Index i = 0; i < M.rows(); ++i) {
            detail::gaussian_nll_grad(M(i, j), D(i, j), T(i, j), gm, gs, gt);
            if (dm) (*dm)(i, j) += G(0, j) * gm;
            if (ds) (*ds)(i, j) += G(0, j) * gs;
            if (dt) (*dt)(i, j) += G(0, j) * gt;
          }
        return;
      }
      case Op::kl_gaussian: {
        const auto M1 = val(n.in[0]), S1 = val(n.in[1]), M2 = val(n.in[2]), S2 = val(n.in[3]);
        std::array<Mat*, 4> d{acc(n, 0), acc(n, 1), acc(n, 2), acc(n, 3)};
        std::array<S, 4> g{};
        for (Eigen::Index j = 0; j < M1.cols(); ++j)
          for (Eigen::Index i = 0; i < M1.rows(); ++i) {
            detail::kl_gauss_grad(M1(i, j), S1(i, j), M2(i, j), S2(i, j), g[0], g[1], g[2], g[3]);
            for (std::size_t k = 0; k < 4; ++k)
              if (d[k]) (*d[k])(i, j) += G(0, j) * g[k];
          }
        return;
      }
      case Op::log_softmax:
        if (Mat* da = acc(n, 0)) {
          // d/dx_k sum_c G_c (x_c - lse) = G_k - softmax_k * sum_c G_c
          const int classes = static_cast<int>(n.i0);
          const Eigen::Index groups = G.rows() / classes;
          for (Eigen::Index j = 0; j < G.cols(); ++j)
            for (Eigen::Index k = 0; k < groups; ++k) {
              const S total = G.col(j).segment(k * classes, classes).sum();
              da->col(j).segment(k * classes, classes).array() +=
                  G.col(j).segment(k * classes, classes).array() -
                  n.value.col(j).segment(k * classes, classes).array().exp() * total;
            }
        }
        return;
      case Op::kl_categorical: {
        // KL = sum p (log p - log q): d/dlogits_p = p (d - KL_group), d = log p - log q;
        // d/dlogits_q = q - p.
        const int classes = static_cast<int>(n.i0);
        const Eigen::Index groups = n.aux.rows() / classes;
        scratch_ = n.aux.array().exp().matrix();                                  // p
        scratch2_ = (scratch_.array() * (n.aux - n.aux2).array()).matrix();       // p d
        if (Mat* dq = acc(n, 1)) dq->array() += (n.aux2.array().exp() - scratch_.array()).rowwise() * G.row(0).array();
        if (Mat* dp = acc(n, 0))
          for (Eigen::Index j = 0; j < n.aux.cols(); ++j)
            for (Eigen::Index k = 0; k < groups; ++k) {
              const auto pd = scratch2_.col(j).segment(k * classes, classes);
              const S kl = pd.sum();  // p (d - KL) = p d - p KL
              dp->col(j).segment(k * classes, classes) += G(0, j) * (pd - kl * scratch_.col(j).segment(k * classes, classes));
            }
        return;
      }
      case Op::sample_gaussian:
        if (Mat* dm = acc(n, 0)) *dm += G;
        if (Mat* ds = acc(n, 1)) *ds += G.cwiseProduct(n.aux);
        return;
      case Op::sample_onehot:
        if (Mat* da = acc(n, 0)) softmax_backward_add(n.aux, G, static_cast<int>(n.i0), *da);
        return;
      case Op::conv2d: {
        // Recomputes im2col chunk by chunk instead of keeping it: memory stays bounded.
        const Conv2dShape& s = n.conv;
        const detail::ConvGrid g = conv_grid(s);
        const auto X = val(n.in[0]), W = val(n.in[1]);
        const Eigen::Index pixels = g.grid_h * g.grid_w, batch = G.cols(), rows = W.cols();
        Mat* dw = acc(n, 1);
        bool fresh = false;
        Mat* dx = acc_unset(n, 0, fresh);
        for (Eigen::Index b0 = 0, step = chunk(rows * pixels); b0 < batch; b0 += step) {
          const Eigen::Index count = std::min(step, batch - b0);
          auto gout = grown(conv_a_, s.out_channels, count * pixels);
          detail::images_to_channels(G, b0, count, s.out_channels, pixels, gout);
          auto cols = grown(conv_b_, rows, count * pixels);  // (in*k*k) x (count*pixels)
          if (dw) {
            im2col_into(X, g, b0, count, cols.data());
            dw->noalias() += gout * cols.transpose();
          }
          if (dx) {
            cols.noalias() = W.transpose() * gout;
            if (fresh) dx->middleCols(b0, count).setZero();  // col2im adds
            for (Eigen::Index b = 0; b < count; ++b) detail::col2im(cols.data(), g, dx->col(b0 + b).data(), b * pixels);
          }
        }
        return;
      }
      case Op::conv_transpose2d: {
        const Conv2dShape& s = n.conv;
        const detail::ConvGrid g = transposed_grid(s);
        const auto X = val(n.in[0]), W = val(n.in[1]);
        const Eigen::Index in_pixels = Eigen::Index(s.height) * s.width, batch = G.cols(), rows = W.cols();
        Mat* dw = acc(n, 1);
        bool fresh = false;
        Mat* dx = acc_unset(n, 0, fresh);
        for (Eigen::Index b0 = 0, step = chunk(rows * in_pixels); b0 < batch; b0 += step) {
          const Eigen::Index count = std::min(step, batch - b0);
          auto cols = grown(conv_a_, rows, count * in_pixels);  // (out*k*k) x (count*HW)
          im2col_into(G, g, b0, count, cols.data());
          auto in = grown(conv_b_, s.in_channels, count * in_pixels);
          if (dw) {
            detail::images_to_channels(X, b0, count, s.in_channels, in_pixels, in);
            dw->noalias() += in * cols.transpose();
          }
          if (dx) {
            in.noalias() = W * cols;
            if (fresh) detail::channels_to_images<false>(in, b0, s.in_channels, in_pixels, *dx);
            else detail::channels_to_images<true>(in, b0, s.in_channels, in_pixels, *dx);
          }
        }
        return;
      }
      case Op::add_channel_bias: {
        const Eigen::Index channels = n.i0, pixels = G.rows() / channels;
        if (Mat* dx = acc(n, 0)) *dx += G;
        if (Mat* db = acc(n, 1))
          for (Eigen::Index c = 0; c < channels; ++c) (*db)(c, 0) += G.middleRows(c * pixels, pixels).sum();
        return;
      }
    }
  }

  /// Samples per convolution chunk so that an im2col buffer holds about conv_scratch_ scalars.
  Eigen::Index chunk(Eigen::Index scalars_per_sample) const {
    return std::max<Eigen::Index>(1, conv_scratch_ / std::max<Eigen::Index>(1, scalars_per_sample));
  }
  /// Columns b0 .. b0 + count - 1 of x through im2col, into (channels*k*k) x (count*pixels).
  template <class In>
  static void im2col_into(const In& x, const detail::ConvGrid& g, Eigen::Index b0, Eigen::Index count, S* cols) {
    const Eigen::Index pixels = g.grid_h * g.grid_w;
    for (Eigen::Index b = 0; b < count; ++b) detail::im2col(x.col(b0 + b).data(), g, cols, b * pixels);
  }

  /// buffer seen as a rows x cols matrix, grown (never shrunk) to hold it.
  static Eigen::Map<Mat> grown(std::vector<S>& buffer, Eigen::Index rows, Eigen::Index cols) {
    if (buffer.size() < static_cast<std::size_t>(rows * cols)) buffer.resize(static_cast<std::size_t>(rows * cols));
    return Eigen::Map<Mat>(buffer.data(), rows, cols);
  }

  std::vector<Node> nodes_;
  int size_ = 0;
  Mat scratch_, scratch2_;
  std::vector<S> conv_a_, conv_b_;  // convolutions' chunk buffers (grown, never shrunk)
  Eigen::Index conv_scratch_ = Eigen::Index(1) << 18;
};

// == loca::nn: KL balancing and free nats =====================================================
//
// The KL term of an RSSM between the posterior q(z | h, o) and the prior p(z | h):
//   balance == 0.5:  KL(post || prior) with gradients to both sides (PlaNet);
//   otherwise:       balance * KL(sg(post) || prior) + (1 - balance) * KL(post || sg(prior))
//                    (DreamerV2's KL balancing, balance 0.8: the prior learns faster than the
//                    posterior is regularised); sg = stop_gradient.
// Free nats: free_average (DreamerV2) clamps the batch mean of each term from below,
// max(mean_j KL_j, free_nats); otherwise (PlaNet) each column is clamped first,
// mean_j max(KL_j, free_nats). Either way no gradient flows while the KL is under free_nats.
// The result is a 1 x 1 loss to be scaled by the method's KL weight.

struct KlOptions {
  double balance = 0.8;    ///< weight of the prior's term; 0.5 = no balancing
  double free_nats = 0.0;  ///< floor of the KL (DreamerV2 1, PlaNet 3)
  bool free_average = true;
};

namespace detail {
template <class S, class KlFn>
Var balanced_kl(Tape<S>& t, const KlOptions& o, KlFn&& kl) {
  check(o.balance >= 0.0 && o.balance <= 1.0 && o.free_nats >= 0.0,
        "loca::nn::KlOptions: balance must lie in [0, 1] and free_nats be >= 0");
  const S free = static_cast<S>(o.free_nats);
  auto floor = [&](Var per_column) {
    return o.free_average ? t.clamp_min(t.mean(per_column), free) : t.mean(t.clamp_min(per_column, free));
  };
  if (o.balance == 0.5) return floor(kl(false, false));
  const Var prior_term = floor(kl(true, false));  // posterior stopped: trains the prior
  const Var post_term = floor(kl(false, true));   // prior stopped: regularises the posterior
  return t.add(t.scale(prior_term, static_cast<S>(o.balance)), t.scale(post_term, static_cast<S>(1.0 - o.balance)));
}
}  // namespace detail

/// KL(post || prior) of diagonal Gaussians with balancing and free nats (see above).
template <class S>
Var kl_balanced_gaussian(Tape<S>& t, Var post_mean, Var post_std, Var prior_mean, Var prior_std, const KlOptions& o) {
  return detail::balanced_kl(t, o, [&](bool stop_post, bool stop_prior) {
    const Var pm = stop_post ? t.stop_gradient(post_mean) : post_mean;
    const Var ps = stop_post ? t.stop_gradient(post_std) : post_std;
    const Var qm = stop_prior ? t.stop_gradient(prior_mean) : prior_mean;
    const Var qs = stop_prior ? t.stop_gradient(prior_std) : prior_std;
    return t.kl_diag_gaussian(pm, ps, qm, qs);
  });
}

/// KL(post || prior) of groups of categoricals given by logits, with balancing and free nats.
template <class S>
Var kl_balanced_categorical(Tape<S>& t, Var post_logits, Var prior_logits, int classes, const KlOptions& o) {
  return detail::balanced_kl(t, o, [&](bool stop_post, bool stop_prior) {
    const Var p = stop_post ? t.stop_gradient(post_logits) : post_logits;
    const Var q = stop_prior ? t.stop_gradient(prior_logits) : prior_logits;
    return t.kl_categorical(p, q, classes);
  });
}

// == loca::nn: tape modules ===================================================================
//
// Layers for the tape, each registering its parameters in a Parameters store and initialising
// them as PyTorch does, drawing from the Rng in registration order (weight, then bias):
//   Linear           y = W x + b, W out x in; U(-1/sqrt(in), 1/sqrt(in)) (nn.Linear)
//   DenseStack       Linear layers with an activation between them, linear output
//   GruCell          PyTorch's nn.GRUCell:
//                      r = s(W_ir x + b_ir + W_hr h + b_hr)
//                      z = s(W_iz x + b_iz + W_hz h + b_hz)
//                      n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
//                      h' = (1 - z) * n + z * h
//                    W_ih (3H x I) and W_hh (3H x H) stacked in the order r, z, n; all weights
//                    and biases U(-1/sqrt(H), 1/sqrt(H)). Unroll it over time by calling it once
//                    per step with the previous output: backward() then is BPTT.
//   Conv2d           weight out x (in*k*k), bias out; U(-1/sqrt(in*k*k), ..) (nn.Conv2d)
//   ConvTranspose2d  weight in x (out*k*k), bias out; fan_in = out*k*k as PyTorch computes it
//                    for nn.ConvTranspose2d (from the weight's second dimension)
// Choice: modules keep only Ids; the store is passed to every call, so a module is a plain
// value that can be copied with its store (e.g. for a target network).

template <class S>
class Linear {
 public:
  Linear() = default;
  Linear(Parameters<S>& store, const std::string& name, int inputs, int outputs, Rng& rng)
      : inputs_(inputs), outputs_(outputs) {
    loca::detail::require(inputs >= 1 && outputs >= 1, "loca::nn::Linear: sizes must be positive");
    w_ = store.add(name + ".weight", outputs, inputs);
    b_ = store.add(name + ".bias", outputs, 1);
    const double bound = 1.0 / std::sqrt(static_cast<double>(inputs));
    store.init_uniform(w_, bound, rng);
    store.init_uniform(b_, bound, rng);
  }
  Var operator()(Tape<S>& t, Parameters<S>& store, Var x) const {
    return t.add_bias(t.matmul(t.param(store, w_), x), t.param(store, b_));
  }
  typename Parameters<S>::Id weight() const { return w_; }
  typename Parameters<S>::Id bias() const { return b_; }
  int inputs() const { return inputs_; }
  int outputs() const { return outputs_; }

 private:
  typename Parameters<S>::Id w_, b_;
  int inputs_ = 0, outputs_ = 0;
};

template <class S>
class DenseStack {
 public:
  DenseStack() = default;
  /// sizes = {inputs, hidden..., outputs}; `hidden` between layers, linear output.
  DenseStack(Parameters<S>& store, const std::string& name, const std::vector<int>& sizes, ActivationKind hidden,
             Rng& rng)
      : hidden_(hidden) {
    loca::detail::require(sizes.size() >= 2, "loca::nn::DenseStack: give at least an input and an output size");
    for (std::size_t l = 0; l + 1 < sizes.size(); ++l)
      layers_.emplace_back(store, name + "." + std::to_string(l), sizes[l], sizes[l + 1], rng);
  }
  Var operator()(Tape<S>& t, Parameters<S>& store, Var x) const {
    for (std::size_t l = 0; l < layers_.size(); ++l) {
      x = layers_[l](t, store, x);
      if (l + 1 < layers_.size()) x = t.activation(x, hidden_);
    }
    return x;
  }
  const Linear<S>& layer(int l) const { return layers_[static_cast<std::size_t>(l)]; }

 private:
  std::vector<Linear<S>> layers_;
  ActivationKind hidden_ = ActivationKind::tanh;
};

template <class S>
class GruCell {
 public:
  GruCell() = default;
  GruCell(Parameters<S>& store, const std::string& name, int inputs, int hidden, Rng& rng)
      : inputs_(inputs), hidden_(hidden) {
    loca::detail::require(inputs >= 1 && hidden >= 1, "loca::nn::GruCell: sizes must be positive");
    w_ih_ = store.add(name + ".weight_ih", 3 * hidden, inputs);
    w_hh_ = store.add(name + ".weight_hh", 3 * hidden, hidden);
    b_ih_ = store.add(name + ".bias_ih", 3 * hidden, 1);
    b_hh_ = store.add(name + ".bias_hh", 3 * hidden, 1);
    const double bound = 1.0 / std::sqrt(static_cast<double>(hidden));
    for (auto id : {w_ih_, w_hh_, b_ih_, b_hh_}) store.init_uniform(id, bound, rng);
  }
  /// One step: x (inputs x B), h (hidden x B) -> h' (hidden x B).
  Var operator()(Tape<S>& t, Parameters<S>& store, Var x, Var h) const {
    const Eigen::Index H = hidden_;
    const Var gi = t.add_bias(t.matmul(t.param(store, w_ih_), x), t.param(store, b_ih_));
    const Var gh = t.add_bias(t.matmul(t.param(store, w_hh_), h), t.param(store, b_hh_));
    const Var r = t.sigmoid(t.add(t.slice_rows(gi, 0, H), t.slice_rows(gh, 0, H)));
    const Var z = t.sigmoid(t.add(t.slice_rows(gi, H, H), t.slice_rows(gh, H, H)));
    const Var n = t.tanh(t.add(t.slice_rows(gi, 2 * H, H), t.mul(r, t.slice_rows(gh, 2 * H, H))));
    return t.add(n, t.mul(z, t.sub(h, n)));  // (1 - z) n + z h
  }
  int inputs() const { return inputs_; }
  int hidden() const { return hidden_; }
  typename Parameters<S>::Id weight_ih() const { return w_ih_; }
  typename Parameters<S>::Id weight_hh() const { return w_hh_; }
  typename Parameters<S>::Id bias_ih() const { return b_ih_; }
  typename Parameters<S>::Id bias_hh() const { return b_hh_; }

 private:
  typename Parameters<S>::Id w_ih_, w_hh_, b_ih_, b_hh_;
  int inputs_ = 0, hidden_ = 0;
};

template <class S>
class Conv2d {
 public:
  Conv2d() = default;
  Conv2d(Parameters<S>& store, const std::string& name, const Conv2dShape& shape, Rng& rng) : shape_(shape) {
    detail::check_conv_shape(shape, false);
    const int fan_in = shape.in_channels * shape.kernel * shape.kernel;
    w_ = store.add(name + ".weight", shape.out_channels, fan_in);
    b_ = store.add(name + ".bias", shape.out_channels, 1);
    const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
    store.init_uniform(w_, bound, rng);
    store.init_uniform(b_, bound, rng);
  }
  Var operator()(Tape<S>& t, Parameters<S>& store, Var x) const {
    return t.add_channel_bias(t.conv2d(x, t.param(store, w_), shape_), t.param(store, b_), shape_.out_channels);
  }
  const Conv2dShape& shape() const { return shape_; }
  int output_height() const { return conv2d_output_size(shape_.height, shape_.kernel, shape_.stride, shape_.padding); }
  int output_width() const { return conv2d_output_size(shape_.width, shape_.kernel, shape_.stride, shape_.padding); }

 private:
  Conv2dShape shape_{};
  typename Parameters<S>::Id w_, b_;
};

template <class S>
class ConvTranspose2d {
 public:
  ConvTranspose2d() = default;
  ConvTranspose2d(Parameters<S>& store, const std::string& name, const Conv2dShape& shape, Rng& rng) : shape_(shape) {
    detail::check_conv_shape(shape, true);
    const int fan_in = shape.out_channels * shape.kernel * shape.kernel;  // as PyTorch, from weight.size(1)
    w_ = store.add(name + ".weight", shape.in_channels, fan_in);
    b_ = store.add(name + ".bias", shape.out_channels, 1);
    const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
    store.init_uniform(w_, bound, rng);
    store.init_uniform(b_, bound, rng);
  }
  Var operator()(Tape<S>& t, Parameters<S>& store, Var x) const {
    return t.add_channel_bias(t.conv_transpose2d(x, t.param(store, w_), shape_), t.param(store, b_),
                              shape_.out_channels);
  }
  const Conv2dShape& shape() const { return shape_; }
  int output_height() const {
    return conv_transpose2d_output_size(shape_.height, shape_.kernel, shape_.stride, shape_.padding, shape_.output_padding);
  }
  int output_width() const {
    return conv_transpose2d_output_size(shape_.width, shape_.kernel, shape_.stride, shape_.padding, shape_.output_padding);
  }

 private:
  Conv2dShape shape_{};
  typename Parameters<S>::Id w_, b_;
};

}  // namespace loca::nn

namespace loca {

// == loca::NonlinearDynaQ =====================================================================
//
// Nonlinear Dyna Q (Algorithm 2 in Appendix D, setup in Appendix C.4 of the paper) for
// MountainCarLoCA. Every network has 4 hidden layers of 64 tanh units. The model has no
// parameters shared across actions (Appendix D: "separate networks for different actions ... In
// this way, interference among different actions is removed"): for each action a, a dynamics
// network f_a, a reward network b_a and a termination network t_a (a logit; the probability is
// its sigmoid). The dynamics networks predict the change of the state, s' ≈ s + f_a(s), as the
// paper's code does. The action values, by params.q_network: a single-output network per action
// (QNetwork::per_action, the default, as Appendix D describes), or one network with an output per
// action (QNetwork::shared, as the paper's code has it); either way with a target copy refreshed
// every `target_update` real steps.
// Choice: states are normalised to [−1, 1] before entering the networks (and the dynamics model
// works in normalised states), the usual scaling for tanh networks, which the paper does not
// specify; params.inputs = StateInputs::raw feeds the raw (x, v) instead, as the paper's code does.
// Initialisation: PyTorch's nn.Linear default (params.init = NetInit::pytorch, the default: the
// paper's code is PyTorch), or the Kaiming-uniform scheme of the paper's code for its shared
// network (NetInit::paper_code). The paper code's whole configuration is QNetwork::shared,
// NetInit::paper_code and StateInputs::raw.
// Per real step, after storing (s, a, r, s', z) in the learning buffer and (s, a uniformly drawn)
// in the planning buffer:
//   - `model_steps` model-learning steps on mini-batches of `batch` transitions: the loss of
//     Algorithm 2, mean over the batch of ½ (1 − z) |s' − (s + f_a(s))|² + ½ (r − b_a(s))² and
//     the binary cross-entropy of t_a(s) against z (as the paper's code does), one Adam step of
//     step size β on each of the nine model networks (a network whose action is absent from the
//     batch gets a zero gradient and still steps, as PyTorch's Adam does with zeroed gradients);
//   - `planning_steps` planning steps on mini-batches of `batch` (s, a) from the planning buffer:
//     y = b_a(s) + γ (1 − t_a(s)) max_a' q_target(s + f_a(s), a'), one Adam step of step size α
//     on ½ mean (y − q(s, a))² (with per-action networks, one on each q_a; a q_a whose action is
//     absent from the batch gets a zero gradient and still steps, as the model networks do).
// Learning-buffer sampling: uniform, or reward emphasis (half of each batch from the transitions
// with a non-zero reward). As in the paper's code, the rewarding transitions are kept in a second
// FIFO of the same capacity as the learning buffer; being rare, they stay there much longer than
// in the learning buffer (with a learning buffer shorter than the run, phase-1 rewards are still
// sampled in phase 2). Choice: until that buffer holds a transition, the whole batch is uniform;
// learning starts once the learning buffer holds one batch. (The paper's code samples with
// replacement from its first transitions, and with reward emphasis makes no update at all until
// the first rewarding transition.) Buffers are FIFO and store floats compactly (24 and 12 bytes
// an entry). Each mini-batch is processed ordered by action, so each
// action's networks run once on their block of columns.

enum class BufferSampling : std::uint8_t { uniform, reward_emphasis };
/// How the networks are initialised: PyTorch's nn.Linear default (Mlp::init), or the paper
/// code's Kaiming-uniform scheme (Mlp::init_kaiming_uniform).
enum class NetInit : std::uint8_t { pytorch, paper_code };
constexpr auto enum_names(NetInit) {
  return std::array{Named<NetInit>{NetInit::pytorch, "pytorch"}, Named<NetInit>{NetInit::paper_code, "paper-code"}};
}
constexpr auto enum_names(BufferSampling) {
  return std::array{Named<BufferSampling>{BufferSampling::uniform, "uniform"},
                    Named<BufferSampling>{BufferSampling::reward_emphasis, "reward-emphasis"}};
}
/// How the action values are represented: one network with one output per action (the paper's
/// code), or one network per action (the default: the paper's Appendix D, no parameters shared).
enum class QNetwork : std::uint8_t { shared, per_action };
constexpr auto enum_names(QNetwork) {
  return std::array{Named<QNetwork>{QNetwork::per_action, "per-action"}, Named<QNetwork>{QNetwork::shared, "shared"}};
}
/// What the networks see of a MountainCar state: each variable mapped to [−1, 1] (the default), or the
/// raw (x, v) as the paper's code feeds them (x in [−1.2, 0.5], v in [−0.07, 0.07]). With Adam a
/// weight moves by about its step size whatever the input's scale, so the two are not equivalent:
/// on raw inputs the velocity's first-layer weights act 14 times more weakly.
enum class StateInputs : std::uint8_t { normalised, raw };
constexpr auto enum_names(StateInputs) {
  return std::array{Named<StateInputs>{StateInputs::normalised, "normalised"}, Named<StateInputs>{StateInputs::raw, "raw"}};
}

struct NonlinearDynaParams {
  double alpha = 5e-6;                  ///< value step size (Adam)
  double beta = 5e-5;                   ///< model step size (Adam)
  double epsilon = 0.5;
  std::size_t learning_buffer = 3000000;
  std::size_t planning_buffer = 3000000;
  BufferSampling sampling = BufferSampling::reward_emphasis;
  int batch = 32, model_steps = 5, planning_steps = 5;
  int target_update = 500;              ///< real steps between target-network copies
  NetInit init = NetInit::pytorch;      ///< initialisation of every network
  QNetwork q_network = QNetwork::per_action;  ///< one network per action (Appendix D), or one shared
  StateInputs inputs = StateInputs::normalised;  ///< normalised or raw states into the networks
  static constexpr const char* struct_name = "NonlinearDynaParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = NonlinearDynaParams;
    f(field("alpha", &P::alpha, {0, 1, true, true}, "value step size (Adam)"));
    f(field("beta", &P::beta, {0, 1, true, true}, "model step size (Adam)"));
    f(field("epsilon", &P::epsilon, {0, 1}, "exploration of the epsilon-greedy policy"));
    f(field("learning_buffer", &P::learning_buffer, {1, 1e12}, "learning-buffer capacity"));
    f(field("planning_buffer", &P::planning_buffer, {1, 1e12}, "planning-buffer capacity"));
    f(field("sampling", &P::sampling, "how the learning buffer is sampled"));
    f(field("batch", &P::batch, {1, 1e6}, "mini-batch size of model learning and planning"));
    f(field("model_steps", &P::model_steps, {0, 1e6}, "model-learning steps per real step"));
    f(field("planning_steps", &P::planning_steps, {0, 1e6}, "planning steps per real step"));
    f(field("target_update", &P::target_update, {1, 1e9}, "real steps between target-network copies"));
    f(field("init", &P::init, "initialisation of every network"));
    f(field("q_network", &P::q_network, "one action-value network per action, or one shared"));
    f(field("inputs", &P::inputs, "normalised or raw states into the networks"));
  }
  void validate() const { validate_fields(*this); }
};

/// Table C.5 of the paper: nonlinear Dyna Q runs phases of 1,500,000 steps (and 5 runs).
inline Schedule nonlinear_dyna_schedule() { return mountaincar_schedule(1500000); }

namespace detail {
/// A FIFO ring buffer of fixed capacity, growing up to it.
template <class T>
class Ring {
 public:
  explicit Ring(std::size_t capacity = 1) : capacity_(capacity) {}
  void push(const T& x) {
    if (data_.size() < capacity_) {
      data_.push_back(x);
    } else {
      data_[head_] = x;
      head_ = (head_ + 1) % capacity_;
    }
  }
  std::size_t size() const { return data_.size(); }
  const T& operator[](std::size_t i) const { return data_[i]; }
  void clear() {
    data_.clear();
    head_ = 0;
  }
  template <class Ar>
  void io(Ar& ar) {
    ar(capacity_, head_, data_);
  }

 private:
  std::size_t capacity_, head_ = 0;
  std::vector<T> data_;
};
}  // namespace detail

template <class Scalar = float>
class NonlinearDynaQ {
  static_assert(std::is_same_v<Scalar, float> || std::is_same_v<Scalar, double>,
                "NonlinearDynaQ: Scalar must be float or double");

 public:
  static constexpr int actions = 3;
  using Dynamics = nn::Mlp4x64Tanh<2, 2, Scalar>;       ///< one per action: the state change f(s)
  using Scalar1 = nn::Mlp4x64Tanh<2, 1, Scalar>;        ///< one per action: reward, termination logit
  using Head = nn::Mlp4x64Tanh<2, actions, Scalar>;     ///< action values, one output per action (shared)
  /// QNetwork::per_action: q_a is a Scalar1 network per action.
  using State2 = Eigen::Matrix<Scalar, 2, 1>;
  using Batch2 = Eigen::Matrix<Scalar, 2, Eigen::Dynamic>;

  /// `init` draws the initial weights (dynamics 0..2, reward 0..2, termination 0..2, then q, or
  /// q_0..q_2 with per-action networks; the target starts as a copy) with the scheme of
  /// params.init.
  NonlinearDynaQ(Rng init, double discount, NonlinearDynaParams params = {})
      : gamma_(discount), params_(params), learning_(params.learning_buffer), rewarding_(params.learning_buffer),
        planning_(params.planning_buffer) {
    params_.validate();
    detail::require(discount > 0.0 && discount <= 1.0, "NonlinearDynaQ: discount must lie in (0, 1]");
    const auto draw = [&](auto& net) {
      if (params_.init == NetInit::pytorch) net.init(init);
      else net.init_kaiming_uniform(init);
    };
    for (auto& n : dyn_) draw(n);
    for (auto& n : rew_) draw(n);
    for (auto& n : term_) draw(n);
    if (per_action()) {
      for (auto& n : qa_) draw(n);
      qa_target_ = qa_;
    } else {
      draw(q_);
      q_target_ = q_;
    }
    for (int a = 0; a < actions; ++a) {
      adam_dyn_[static_cast<std::size_t>(a)] = nn::Adam<Scalar>(dyn_[static_cast<std::size_t>(a)], {.lr = params_.beta});
      adam_rew_[static_cast<std::size_t>(a)] = nn::Adam<Scalar>(rew_[static_cast<std::size_t>(a)], {.lr = params_.beta});
      adam_term_[static_cast<std::size_t>(a)] = nn::Adam<Scalar>(term_[static_cast<std::size_t>(a)], {.lr = params_.beta});
    }
    adam_q_ = nn::Adam<Scalar>(q_, {.lr = params_.alpha});
    for (auto& o : adam_qa_) o = nn::Adam<Scalar>(qa_[0], {.lr = params_.alpha});
  }
  const NonlinearDynaParams& params() const { return params_; }
  int num_actions() const { return actions; }

  /// A MountainCar state with each variable mapped to [−1, 1].
  static State2 normalise(const CarState& s) {
    return {static_cast<Scalar>(2.0 * (s.x - MountainCarLoCA::x_min) / (MountainCarLoCA::x_max - MountainCarLoCA::x_min) - 1.0),
            static_cast<Scalar>(2.0 * (s.v - MountainCarLoCA::v_min) / (MountainCarLoCA::v_max - MountainCarLoCA::v_min) - 1.0)};
  }
  /// The network input for a MountainCar state: normalise(s), or (x, v) with params.inputs = raw.
  State2 encode(const CarState& s) const {
    if (params_.inputs == StateInputs::raw) return {static_cast<Scalar>(s.x), static_cast<Scalar>(s.v)};
    return normalise(s);
  }
  /// The MountainCar state of a network input (the inverse of encode).
  CarState decode(const State2& x) const {
    if (params_.inputs == StateInputs::raw) return {static_cast<double>(x(0)), static_cast<double>(x(1))};
    return {MountainCarLoCA::x_min + (static_cast<double>(x(0)) + 1.0) / 2.0 * (MountainCarLoCA::x_max - MountainCarLoCA::x_min),
            MountainCarLoCA::v_min + (static_cast<double>(x(1)) + 1.0) / 2.0 * (MountainCarLoCA::v_max - MountainCarLoCA::v_min)};
  }

  void begin_episode(const CarState&, Rng&) {}

  int act(const CarState& s, Rng& rng) {
    if (params_.epsilon > 0.0 && rng.uniform() < params_.epsilon) return rng.integer(actions);
    return greedy_action(s, rng, act_ws_, act_x_);
  }

  void observe(const Transition<CarState, int>& t, Rng& rng) {
    LearnEntry e;
    const State2 s = encode(t.observation), s2 = encode(t.next_observation);
    e.s = {static_cast<float>(s(0)), static_cast<float>(s(1))};
    e.s2 = {static_cast<float>(s2(0)), static_cast<float>(s2(1))};
    e.r = static_cast<float>(t.reward);
    e.a = static_cast<std::uint8_t>(t.action);
    e.z = t.terminated ? 1 : 0;
    learning_.push(e);
    if (params_.sampling == BufferSampling::reward_emphasis && t.reward != 0.0) rewarding_.push(e);
    planning_.push(PlanEntry{{e.s[0], e.s[1]}, static_cast<std::uint8_t>(rng.integer(actions))});
    if (static_cast<int>(learning_.size()) >= params_.batch) {
      for (int k = 0; k < params_.model_steps; ++k) model_step(rng);
      for (int k = 0; k < params_.planning_steps; ++k) planning_step(rng);
    }
    if (++steps_ % params_.target_update == 0) {
      if (per_action()) {
        for (std::size_t a = 0; a < actions; ++a) nn::copy_parameters(qa_[a], qa_target_[a]);
      } else {
        nn::copy_parameters(q_, q_target_);
      }
    }
  }

  /// Workspaces for acting on one state: the shared network's, or the per-action networks'.
  struct ActWorkspace {
    typename Head::Workspace shared;
    typename Scalar1::Workspace one;
  };
  /// Greedy on q with uniform tie-breaking; a const view for evaluation with its own workspace.
  struct GreedyPolicy {
    const NonlinearDynaQ* agent;
    mutable ActWorkspace ws;
    mutable Batch2 x{2, 1};
    int operator()(const CarState& s, Rng& rng) const { return agent->greedy_action(s, rng, ws, x); }
  };
  GreedyPolicy evaluation_policy() const { return GreedyPolicy{this, {}, Batch2(2, 1)}; }

  int greedy_action(const CarState& s, Rng& rng) const {
    ActWorkspace ws;
    Batch2 x(2, 1);
    return greedy_action(s, rng, ws, x);
  }
  // -- inspection (heatmaps, tests) --
  double value(const CarState& s) const { return q_values(encode(s)).maxCoeff(); }
  double reward_model(const CarState& s, int a) const { return output_at(rew_[index(a)], s)(0); }
  double termination_probability(const CarState& s, int a) const {
    return 1.0 / (1.0 + std::exp(-static_cast<double>(output_at(term_[index(a)], s)(0))));
  }
  /// The model's predicted next state encode(s) + f_a(s), in the networks' coordinates
  /// (normalised, or raw with params.inputs = raw; decode() gives the MountainCar state).
  State2 predicted_next(const CarState& s, int a) const { return encode(s) + output_at(dyn_[index(a)], s); }
  /// (1 − t(s, a)) max_a' q(s + f_a(s), a'): the value the model expects after a from s.
  double expected_next_value(const CarState& s, int a) const {
    return (1.0 - termination_probability(s, a)) * static_cast<double>(q_values(predicted_next(s, a)).maxCoeff());
  }
  double q_value(const CarState& s, int a) const { return q_values(encode(s))(index(a)); }
  std::size_t learning_size() const { return learning_.size(); }
  std::size_t rewarding_size() const { return rewarding_.size(); }
  std::size_t planning_size() const { return planning_.size(); }
  const Dynamics& dynamics_network(int a) const { return dyn_[index(a)]; }
  const Scalar1& reward_network(int a) const { return rew_[index(a)]; }
  const Scalar1& termination_network(int a) const { return term_[index(a)]; }
  /// The shared action-value network and its target (QNetwork::shared; with per-action networks
  /// they are unused and all zero).
  const Head& q_network() const { return q_; }
  const Head& target_network() const { return q_target_; }
  /// Action a's value network and its target (QNetwork::per_action; all zero with the shared
  /// network).
  const Scalar1& q_network(int a) const { return qa_[index(a)]; }
  const Scalar1& target_network(int a) const { return qa_target_[index(a)]; }
  /// The rewards of the last model-learning mini-batch (tests of the sampling strategies).
  const Eigen::Matrix<Scalar, 1, Eigen::Dynamic>& last_batch_rewards() const { return R_; }

  /// The layout of the saved state; a state of another version (an earlier build) is refused.
  /// Version 3 added params.inputs; a version-2 state (normalised inputs, the only ones then) loads.
  static constexpr std::uint32_t state_version = 3;
  template <class Ar>
  void io(Ar& ar) {
    std::uint32_t version = state_version;
    ar(version);
    detail::require(version == 2 || version == state_version,
                    "NonlinearDynaQ: the saved agent is not of state version 2 or " + std::to_string(state_version) +
                        " (saved by an earlier build of loca.hpp, before per-action value networks); it cannot be loaded");
    ar(gamma_, params_.alpha, params_.beta, params_.epsilon, params_.learning_buffer, params_.planning_buffer,
       params_.sampling, params_.batch, params_.model_steps, params_.planning_steps, params_.target_update, dyn_, rew_,
       term_, q_, q_target_, adam_dyn_, adam_rew_, adam_term_, adam_q_, learning_, rewarding_, planning_, steps_,
       params_.q_network);
    // Loading takes the layout of the file, as it takes its step sizes.
    detail::require(params_.q_network == QNetwork::shared || params_.q_network == QNetwork::per_action,
                    "NonlinearDynaQ: corrupt state (unknown action-value layout)");
    if (per_action()) ar(qa_, qa_target_, adam_qa_);
    if (version >= 3) {
      ar(params_.inputs);
      detail::require(params_.inputs == StateInputs::normalised || params_.inputs == StateInputs::raw,
                      "NonlinearDynaQ: corrupt state (unknown state inputs)");
    } else {
      params_.inputs = StateInputs::normalised;
    }
  }

 private:
  struct LearnEntry {
    std::array<float, 2> s{}, s2{};
    float r = 0;
    std::uint8_t a = 0, z = 0;
    template <class Ar>
    void io(Ar& ar) {
      ar(s, s2, r, a, z);
    }
  };
  struct PlanEntry {
    std::array<float, 2> s{};
    std::uint8_t a = 0;
    template <class Ar>
    void io(Ar& ar) {
      ar(s, a);
    }
  };
  using Row = Eigen::Matrix<Scalar, 1, Eigen::Dynamic>;
  /// Workspaces of one network type by batch size: the per-action parts of a mini-batch vary in
  /// size, and a workspace allocates only when it first sees its size.
  template <class Net>
  struct Workspaces {
    std::vector<typename Net::Workspace> by_size;
    typename Net::Workspace& operator()(Eigen::Index n) {
      if (static_cast<std::size_t>(n) >= by_size.size()) by_size.resize(static_cast<std::size_t>(n) + 1);
      return by_size[static_cast<std::size_t>(n)];
    }
  };

  static std::size_t index(int a) {
    detail::require(a >= 0 && a < actions, "NonlinearDynaQ: the action must be 0, 1 or 2");
    return static_cast<std::size_t>(a);
  }
  bool per_action() const { return params_.q_network == QNetwork::per_action; }
  /// q(x, ·) at one network input x (encode(s)).
  Eigen::Matrix<Scalar, actions, 1> q_values(const State2& x) const {
    Batch2 in(2, 1);
    in.col(0) = x;
    ActWorkspace ws;
    return q_values(in, ws);
  }
  Eigen::Matrix<Scalar, actions, 1> q_values(const Batch2& in, ActWorkspace& ws) const {
    if (!per_action()) return q_.forward(in, ws.shared).col(0);
    Eigen::Matrix<Scalar, actions, 1> q;
    for (std::size_t a = 0; a < actions; ++a) q(static_cast<Eigen::Index>(a)) = qa_[a].forward(in, ws.one)(0, 0);
    return q;
  }
  template <class Net>
  Eigen::Matrix<Scalar, Net::outputs, 1> output_at(const Net& net, const CarState& s) const {
    Batch2 x(2, 1);
    x.col(0) = encode(s);
    typename Net::Workspace ws;
    return net.forward(x, ws).col(0);
  }
  /// x: a 2 x 1 scratch input (kept by the caller, so acting allocates nothing).
  int greedy_action(const CarState& s, Rng& rng, ActWorkspace& ws, Batch2& x) const {
    x.resize(2, 1);
    x.col(0) = encode(s);
    const Eigen::Matrix<Scalar, actions, 1> y = q_values(x, ws);
    return detail::argmax_random_ties(actions, rng, [&](int a) { return y(a); });
  }
  /// Orders the drawn mini-batch by action (a stable counting sort of the draw order): the
  /// columns of action a are [first_[a], first_[a] + count_[a]). The losses are means over the
  /// batch, so the order changes nothing but lets each action's networks see one block.
  template <class Entry>
  void order_by_action(const std::vector<const Entry*>& drawn) {
    count_.fill(0);
    for (const Entry* e : drawn) ++count_[e->a];
    first_[0] = 0;
    for (int a = 1; a < actions; ++a) first_[index(a)] = first_[index(a - 1)] + count_[index(a - 1)];
    auto next = first_;
    sorted_.resize(drawn.size());
    for (std::size_t j = 0; j < drawn.size(); ++j) sorted_[static_cast<std::size_t>(next[drawn[j]->a]++)] = j;
  }

  void model_step(Rng& rng) {
    const int B = params_.batch;
    const bool emphasis = params_.sampling == BufferSampling::reward_emphasis && rewarding_.size() > 0;
    drawn_learn_.resize(static_cast<std::size_t>(B));
    for (int j = 0; j < B; ++j) {
      const auto& src = emphasis && j >= B / 2 ? rewarding_ : learning_;
      drawn_learn_[static_cast<std::size_t>(j)] = &src[static_cast<std::size_t>(rng.integer(static_cast<std::uint64_t>(src.size())))];
    }
    order_by_action(drawn_learn_);
    S_.resize(2, B), S2_.resize(2, B), R_.resize(1, B), Z_.resize(1, B), G2_.resize(2, B), G1_.resize(1, B);
    for (int c = 0; c < B; ++c) {
      const LearnEntry& e = *drawn_learn_[sorted_[static_cast<std::size_t>(c)]];
      S_.col(c) << e.s[0], e.s[1];
      S2_.col(c) << e.s2[0], e.s2[1];
      R_(c) = e.r;
      Z_(c) = e.z;
    }
    const auto w = static_cast<Scalar>(1.0 / B);
    for (std::size_t a = 0; a < actions; ++a) {
      const Eigen::Index c0 = first_[a], n = count_[a];
      if (n == 0) {  // no sample of this action: a zero gradient (Adam still steps, as PyTorch's)
        dyn_[a].zero_grad(), rew_[a].zero_grad(), term_[a].zero_grad();
      } else {
        const auto s = S_.middleCols(c0, n);
        // dynamics: ½ (1 − z) |s' − (s + f(s))|², mean over the batch
        auto& wd = ws_dyn_(n);
        const auto& f = dyn_[a].forward(s, wd);
        for (Eigen::Index j = 0; j < n; ++j)
          G2_.col(c0 + j) = (w * (Scalar(1) - Z_(c0 + j))) * (s.col(j) + f.col(j) - S2_.col(c0 + j));
        dyn_[a].backward(wd, G2_.middleCols(c0, n));
        // reward: ½ (r − b(s))²
        auto& w1 = ws_one_(n);
        const auto& b = rew_[a].forward(s, w1);
        for (Eigen::Index j = 0; j < n; ++j) G1_(c0 + j) = w * (b(0, j) - R_(c0 + j));
        rew_[a].backward(w1, G1_.middleCols(c0, n));
        // termination: binary cross-entropy of sigmoid(t(s)) against z
        const auto& t = term_[a].forward(s, w1);
        for (Eigen::Index j = 0; j < n; ++j) G1_(c0 + j) = w * (Scalar(1) / (Scalar(1) + std::exp(-t(0, j))) - Z_(c0 + j));
        term_[a].backward(w1, G1_.middleCols(c0, n));
      }
      adam_dyn_[a].step(dyn_[a]);
      adam_rew_[a].step(rew_[a]);
      adam_term_[a].step(term_[a]);
    }
  }

  void planning_step(Rng& rng) {
    const int B = params_.batch;
    drawn_plan_.resize(static_cast<std::size_t>(B));
    for (int j = 0; j < B; ++j)
      drawn_plan_[static_cast<std::size_t>(j)] =
          &planning_[static_cast<std::size_t>(rng.integer(static_cast<std::uint64_t>(planning_.size())))];
    order_by_action(drawn_plan_);
    S_.resize(2, B), S2_.resize(2, B), Y_.resize(1, B), T_.resize(1, B), W_.resize(1, B);
    a_.resize(static_cast<std::size_t>(B));
    for (int c = 0; c < B; ++c) {
      const PlanEntry& e = *drawn_plan_[sorted_[static_cast<std::size_t>(c)]];
      S_.col(c) << e.s[0], e.s[1];
      a_[static_cast<std::size_t>(c)] = e.a;
    }
    // The model's prediction for (s, a) and the target network's value after it.
    for (std::size_t a = 0; a < actions; ++a) {
      const Eigen::Index c0 = first_[a], n = count_[a];
      if (n == 0) continue;
      const auto s = S_.middleCols(c0, n);
      S2_.middleCols(c0, n) = s + dyn_[a].forward(s, ws_dyn_(n));
      auto& w1 = ws_one_(n);
      Y_.middleCols(c0, n) = rew_[a].forward(s, w1);
      T_.middleCols(c0, n) = term_[a].forward(s, w1);
    }
    const auto g = static_cast<Scalar>(gamma_);
    const auto& next_q = per_action() ? per_action_targets(B) : q_target_.forward(S2_, target_ws_);
    for (int j = 0; j < B; ++j) Y_(j) += g * (Scalar(1) - Scalar(1) / (Scalar(1) + std::exp(-T_(j)))) * next_q.col(j).maxCoeff();
    if (per_action()) {
      per_action_value_update(B);
      return;
    }
    W_.setConstant(static_cast<Scalar>(1.0 / B));
    nn::gather_heads(q_.forward(S_, q_ws_), a_, 1, pred1_);
    nn::squared_error(pred1_, Y_, W_, grad1_);
    nn::scatter_heads(grad1_, a_, actions, head_grad_);
    q_.backward(q_ws_, head_grad_);
    adam_q_.step(q_);
  }
  /// With one network per action: the three target networks' values at the model's next states
  /// S2_, one row per action (as the shared target network's outputs).
  const typename Head::Output& per_action_targets(int B) {
    NextQ_.resize(actions, B);
    for (std::size_t a = 0; a < actions; ++a)
      NextQ_.row(static_cast<Eigen::Index>(a)) = qa_target_[a].forward(S2_, ws_q_(B));
    return NextQ_;
  }
  /// With one network per action: each q_a trained towards Y_ on its block of the batch.
  void per_action_value_update(int B) {
    G1_.resize(1, B);
    const auto w = static_cast<Scalar>(1.0 / B);
    for (std::size_t a = 0; a < actions; ++a) {
      const Eigen::Index c0 = first_[a], n = count_[a];
      if (n == 0) {
        qa_[a].zero_grad();
      } else {
        auto& wq = ws_q_(n);
        const auto& q = qa_[a].forward(S_.middleCols(c0, n), wq);
        for (Eigen::Index j = 0; j < n; ++j) G1_(c0 + j) = w * (q(0, j) - Y_(c0 + j));
        qa_[a].backward(wq, G1_.middleCols(c0, n));
      }
      adam_qa_[a].step(qa_[a]);
    }
  }

  double gamma_;
  NonlinearDynaParams params_;
  std::array<Dynamics, actions> dyn_;
  std::array<Scalar1, actions> rew_, term_;
  Head q_, q_target_;
  std::array<Scalar1, actions> qa_, qa_target_;  // QNetwork::per_action
  std::array<nn::Adam<Scalar>, actions> adam_dyn_, adam_rew_, adam_term_, adam_qa_;
  nn::Adam<Scalar> adam_q_;
  detail::Ring<LearnEntry> learning_, rewarding_;
  detail::Ring<PlanEntry> planning_;
  std::int64_t steps_ = 0;
  // workspaces and batch matrices (no allocation once every batch size has been seen)
  Workspaces<Dynamics> ws_dyn_;
  Workspaces<Scalar1> ws_one_, ws_q_;
  typename Head::Workspace q_ws_, target_ws_;
  ActWorkspace act_ws_;
  Batch2 act_x_{2, 1};
  std::vector<const LearnEntry*> drawn_learn_;
  std::vector<const PlanEntry*> drawn_plan_;
  std::vector<std::size_t> sorted_;
  std::array<Eigen::Index, actions> first_{}, count_{};
  Batch2 S_, S2_, G2_;
  Row R_, Z_, G1_, W_, Y_, T_, pred1_, grad1_;
  Eigen::Matrix<Scalar, actions, Eigen::Dynamic> head_grad_;
  // The per-action targets take the shared target network's output type, so that the planning
  // step's `per_action() ? per_action_targets(B) : q_target_.forward(...)` binds one reference to
  // either without a copy.
  typename Head::Output NextQ_;
  std::vector<int> a_;
};

// == loca::Rssm ===============================================================================
//
// The recurrent state-space model of PlaNet (Hafner et al. 2019) and DreamerV2 (Hafner et al.
// 2021; Section 4 and Appendix B of the paper): a deterministic path h (a GRU) and a stochastic
// latent z. With u = act(W_in [z; a] + b):
//     h_t = GRU(u(z_{t-1}, a_{t-1}), h_{t-1})
//     prior      p(z_t | h_t)       from MLP_p(h_t)
//     posterior  q(z_t | h_t, e_t)  from MLP_q([h_t; e_t]),  e_t = encoder(o_t)
//     decoder    o_t ~ N(dec([h_t; z_t]), 1),   reward  r_{t-1} ~ N(rew([h_t; z_t]), 1)
// Config::latent picks the latent:
//   gaussian (PlaNet): z of `stochastic` numbers, N(m, s) with [m; s'] = MLP(.) and
//     s = softplus(s') + 0.1 (PlaNet's minimum standard deviation);
//   categorical (DreamerV2): `stochastic` variables of `classes` classes each, z their one-hot
//     samples concatenated (stochastic * classes numbers) with straight-through gradients, the
//     MLPs giving the logits.
// MLP_p and MLP_q have one hidden layer of Config::hidden units, `act` is Config::activation
// (PlaNet relu, DreamerV2 elu). The reward head, the vector encoder and decoder have
// Config::head_layers hidden layers of Config::head_units (0: hidden) units, as the two methods'
// heads (PlaNet: 2 of hidden; DreamerV2: 4 of 400). The encoder and decoder follow the observation,
// fixed at compile time:
//   vector (Inputs numbers):  encoder Inputs -> units ... -> embedding, act after every layer;
//                             decoder [h; z] -> units ... -> Inputs (linear output);
//   image (3 x 64 x 64, CHW): 4 convolutions of kernel 4 and stride 2 with d, 2d, 4d, 8d
//                             channels (d = Config::cnn_depth: PlaNet 32, DreamerV2 48; act) to
//                             32 d numbers (then a linear layer when embedding != 32 d), and the
//                             decoder, a linear layer to 32 d and transposed convolutions of
//                             kernels 5, 5, 6, 6, stride 2, with 4d, 2d, d and 3 channels.
// Choice: the GRU is PyTorch's GRUCell for both latents (PlaNet's cell; DreamerV2's own, which
// the authors' code runs, normalises its gates' input by a layer norm and adds a -1 bias to its
// update gate): one tested cell for both agents, whose differences are the latent and the heads.
//
// Time alignment: step t of a sequence holds (a_{t-1}, r_{t-1}, o_t), the action that led to o_t
// and the reward it paid (a zero action and reward at an episode's first step). A sequence of L
// steps starts from h = 0, z = 0, as PlaNet's training does, and at step t: h_t from (z_{t-1},
// a_{t-1}); z_t sampled from the posterior given o_t; o_t and r_{t-1} reconstructed from (h_t, z_t).
// The same recursion tracks the belief while acting, so an episode's first decision sees exactly
// what a sequence that starts at the episode's first step trains on. Choice: a sequence that
// starts within an episode keeps its first step's action a_{t-1} (DreamerV2's replay marks every
// sampled sequence `is_first`, which zeroes it); only the state starts at zero, for both agents.
//
// Loss, averaged over the B x L steps:
//     1/2 |o - dec|^2 + 1/2 (r - rew)^2 + beta KL term
// Gaussian (PlaNet, Hafner et al. 2019, eq. 3 without overshooting): max(KL(q || p), free_nats)
// per step (PlaNet: 3), the KL summed over the latent dimensions. Choice: no latent overshooting
// (PlaNet's final agent used none for its results on the reacher with the KL term above; it is
// not part of the paper's description).
// Categorical (DreamerV2): KL balancing, 0.8 max(mean KL(sg(q) || p), free) + 0.2 max(mean
// KL(q || sg(p)), free), the means over all B x L steps and the KL summed over the variables
// (DreamerV2: free 1, `free_avg`).
//
// Two forward paths: the tape (training, gradients, DreamerV2's imagination) and imagine(), a
// fused forward pass of the Gaussian prior for the planner that advances J candidate action
// sequences as the columns of one matrix per layer (one matrix product per layer per step) and
// allocates nothing after its first use. Both compute the same numbers (tests/test_planet.cpp
// checks it in double).
//
//     loca::Rssm<loca::PlaNetCpuConfig, 10> model(rng);
//     loca::nn::Tape<float> tape;
//     auto terms = model.loss(tape, batch, {}, rng);   // terms.total is a tape node
//     tape.backward(terms.total);

enum class RssmLatent : std::uint8_t { gaussian = 0, categorical = 1 };

/// PlaNet's sizes (Hafner et al. 2019, Appendix A): h 200, z 30, hidden 200, embedding 1024.
struct RssmDefaults {
  using Scalar = float;
  static constexpr int deterministic = 200;  ///< size of h
  static constexpr int stochastic = 30;      ///< Gaussian: size of z; categorical: its variables
  static constexpr int classes = 0;          ///< categorical: classes per variable (0 for Gaussian)
  static constexpr int hidden = 200;         ///< width of the RSSM's hidden layers
  static constexpr int embedding = 1024;     ///< size of the observation embedding e
  static constexpr int actions = 2;          ///< action size (ReacherLoCA: two motors)
  static constexpr int head_layers = 2;      ///< hidden layers of the reward head and vector coders
  static constexpr int head_units = 0;       ///< their width (0: hidden)
  static constexpr int cnn_depth = 32;       ///< image coders' first channel count d
  static constexpr nn::ActivationKind activation = nn::ActivationKind::relu;
  static constexpr RssmLatent latent = RssmLatent::gaussian;
};

/// One training batch of B sequences of L steps, time-major: column t * B + b is step t of
/// sequence b. observations: Inputs x (L B); actions: actions x (L B) (a_{t-1}); rewards: 1 x (L B)
/// (r_{t-1}).
template <class S>
struct SequenceBatch {
  int batch = 0, length = 0;
  nn::Matrix<S> observations, actions, rewards;
};

struct RssmLossOptions {
  double kl_scale = 1.0;       ///< beta
  double free_nats = 3.0;      ///< PlaNet 3 (per step); DreamerV2 1 (of the mean)
  double kl_balance = 0.8;     ///< categorical: the prior's share of the KL gradient (DreamerV2)
};

template <class Config, int Inputs, int ImageSize = 0>
class Rssm {
  using S = typename Config::Scalar;
  static constexpr bool categorical = Config::latent == RssmLatent::categorical;
  static_assert(std::is_same_v<S, float> || std::is_same_v<S, double>,
                "loca::Rssm: Config::Scalar must be float or double");
  static_assert(Config::deterministic >= 1 && Config::stochastic >= 1 && Config::hidden >= 1 &&
                    Config::embedding >= 1 && Config::actions >= 1 && Config::head_layers >= 1 &&
                    Config::head_units >= 0 && Config::cnn_depth >= 1,
                "loca::Rssm: Config's deterministic, stochastic, hidden, embedding, actions, head_layers and "
                "cnn_depth must be positive (head_units >= 0)");
  static_assert(Config::latent == RssmLatent::gaussian || Config::latent == RssmLatent::categorical,
                "loca::Rssm: Config::latent must be RssmLatent::gaussian or RssmLatent::categorical");
  static_assert(categorical ? Config::classes >= 2 : Config::classes == 0,
                "loca::Rssm: a categorical latent needs Config::classes >= 2; a Gaussian one classes = 0");
  static_assert(ImageSize == 0 || ImageSize == 64,
                "loca::Rssm: image observations must be 64 x 64 (PlaNet's and DreamerV2's coders); use 0 for vectors");
  static_assert(ImageSize == 0 || Inputs == 3 * ImageSize * ImageSize,
                "loca::Rssm: an image observation has Inputs = 3 * ImageSize * ImageSize numbers");
  static_assert(Inputs >= 1, "loca::Rssm: Inputs must be positive");

 public:
  using Scalar = S;
  using Mat = nn::Matrix<S>;
  /// Z: the latent's size (categorical: variables x classes); K: classes (1 for Gaussian).
  static constexpr int H = Config::deterministic, K = categorical ? Config::classes : 1, Z = Config::stochastic * K,
                       U = Config::hidden, E = Config::embedding, A = Config::actions, inputs = Inputs,
                       head_units = Config::head_units > 0 ? Config::head_units : Config::hidden,
                       stats = categorical ? Z : 2 * Z, flat = 32 * Config::cnn_depth;
  static constexpr bool image = ImageSize > 0;
  static constexpr RssmLatent latent = Config::latent;
  static constexpr nn::ActivationKind act = Config::activation;
  static constexpr double min_std = 0.1;

  /// Builds every layer, drawing its initial weights from `init` (PyTorch's default schemes).
  explicit Rssm(Rng& init) {
    in_ = nn::Linear<S>(store_, "rssm.in", Z + A, U, init);
    gru_ = nn::GruCell<S>(store_, "rssm.gru", U, H, init);
    prior_ = nn::DenseStack<S>(store_, "rssm.prior", {H, U, stats}, act, init);
    post_ = nn::DenseStack<S>(store_, "rssm.posterior", {H + E, U, stats}, act, init);
    reward_ = nn::DenseStack<S>(store_, "rssm.reward", head_sizes(H + Z, 1), act, init);
    if constexpr (image) {
      constexpr int d = Config::cnn_depth;
      int size = ImageSize, channels = 3;
      for (int k = 0; k < 4; ++k) {
        const int out = d << k;
        conv_[k] = nn::Conv2d<S>(store_, "rssm.encoder.conv" + std::to_string(k), {channels, out, size, size, 4, 2, 0, 0},
                                 init);
        size = conv_[k].output_height();
        channels = out;
      }
      if constexpr (E != flat) enc_fc_ = nn::Linear<S>(store_, "rssm.encoder.fc", flat, E, init);
      dec_fc_ = nn::Linear<S>(store_, "rssm.decoder.fc", H + Z, flat, init);
      const int kernels[4] = {5, 5, 6, 6}, outs[4] = {4 * d, 2 * d, d, 3};
      size = 1;
      channels = flat;
      for (int k = 0; k < 4; ++k) {
        deconv_[k] = nn::ConvTranspose2d<S>(store_, "rssm.decoder.deconv" + std::to_string(k),
                                            {channels, outs[k], size, size, kernels[k], 2, 0, 0}, init);
        size = deconv_[k].output_height();
        channels = outs[k];
      }
      LOCA_ASSERT(size == ImageSize, "the image decoder must end at 64 x 64");
    } else {
      std::vector<int> enc = head_sizes(Inputs, E);
      enc.erase(enc.end() - 2);  // head_layers layers in all, the last one to E
      enc_ = nn::DenseStack<S>(store_, "rssm.encoder", enc, act, init);
      dec_ = nn::DenseStack<S>(store_, "rssm.decoder", head_sizes(H + Z, Inputs), act, init);
    }
  }

  nn::Parameters<S>& parameters() { return store_; }
  const nn::Parameters<S>& parameters() const { return store_; }
  /// The image coders' layers (pixels only; their shapes, for benchmarks).
  const std::array<nn::Conv2d<S>, 4>& encoder_convolutions() const { return conv_; }
  const std::array<nn::ConvTranspose2d<S>, 4>& decoder_convolutions() const { return deconv_; }

  // -- the tape path ------------------------------------------------------------------------
  /// e = encoder(o) for every column of x (Inputs x n).
  nn::Var encode(nn::Tape<S>& t, nn::Var x) {
    if constexpr (image) {
      for (int k = 0; k < 4; ++k) x = t.activation(conv_[k](t, store_, x), act);
      if constexpr (E != flat) x = enc_fc_(t, store_, x);
      return x;
    } else {
      return t.activation(enc_(t, store_, x), act);
    }
  }
  nn::Var decode(nn::Tape<S>& t, nn::Var hz) {
    if constexpr (image) {
      nn::Var x = dec_fc_(t, store_, hz);
      for (int k = 0; k < 4; ++k) {
        x = deconv_[k](t, store_, x);
        if (k < 3) x = t.activation(x, act);
      }
      return x;
    } else {
      return dec_(t, store_, hz);
    }
  }
  nn::Var predict_reward(nn::Tape<S>& t, nn::Var hz) { return reward_(t, store_, hz); }
  /// h' from (h, z, a).
  nn::Var transition(nn::Tape<S>& t, nn::Var h, nn::Var z, nn::Var a) {
    return gru_(t, store_, t.activation(in_(t, store_, t.concat_rows(z, a)), act), h);
  }
  /// The prior's statistics given h, the posterior's given [h; e]: [mean; s'] (Gaussian) or
  /// logits (categorical), `stats` rows.
  nn::Var prior_stats(nn::Tape<S>& t, nn::Var h) { return prior_(t, store_, h); }
  nn::Var posterior_stats(nn::Tape<S>& t, nn::Var h, nn::Var e) { return post_(t, store_, t.concat_rows(h, e)); }
  /// A sample of z from statistics: reparameterised (Gaussian) or one-hot, straight-through.
  nn::Var sample(nn::Tape<S>& t, nn::Var stats, Rng& rng) {
    if constexpr (categorical) {
      return t.sample_onehot(stats, K, rng);
    } else {
      const auto [m, s] = gaussian(t, stats);
      return t.sample_gaussian(m, s, rng);
    }
  }
  /// (mean, std) of the Gaussian prior given h, or of the posterior given [h; e].
  std::pair<nn::Var, nn::Var> prior(nn::Tape<S>& t, nn::Var h)
    requires(!categorical)
  {
    return gaussian(t, prior_stats(t, h));
  }
  std::pair<nn::Var, nn::Var> posterior(nn::Tape<S>& t, nn::Var h, nn::Var e)
    requires(!categorical)
  {
    return gaussian(t, posterior_stats(t, h, e));
  }

  struct LossTerms {
    nn::Var total, observation, reward, kl;  ///< 1 x 1 nodes, each averaged over the B x L steps
    std::vector<nn::Var> h, z;               ///< the posterior states of each step (H x B, Z x B)
  };
  /// Records the world-model loss of `batch` on `t` (samples z from `rng`).
  LossTerms loss(nn::Tape<S>& t, const SequenceBatch<S>& batch, const RssmLossOptions& o, Rng& rng) {
    const int B = batch.batch, L = batch.length;
    loca::detail::require(B >= 1 && L >= 1 && batch.observations.rows() == Inputs &&
                              batch.observations.cols() == Eigen::Index(B) * L && batch.actions.rows() == A &&
                              batch.actions.cols() == batch.observations.cols() && batch.rewards.rows() == 1 &&
                              batch.rewards.cols() == batch.observations.cols(),
                          "loca::Rssm::loss: the batch's matrices do not match its batch and length");
    loca::detail::require(o.kl_balance >= 0.0 && o.kl_balance <= 1.0 && o.free_nats >= 0.0,
                          "loca::Rssm::loss: kl_balance must lie in [0, 1] and free_nats be >= 0");
    const nn::KlOptions kl{0.5, o.free_nats, false};
    const nn::Var obs = t.constant(batch.observations), act_v = t.constant(batch.actions),
                  rew = t.constant(batch.rewards);
    const nn::Var e = encode(t, obs);
    nn::Var h = t.constant(Mat::Zero(H, B)), z = t.constant(Mat::Zero(Z, B));
    nn::Var lo{}, lr{}, lk{};
    std::vector<nn::Var> post_logits, prior_logits;  // categorical: per step, for the KL below
    LossTerms out;
    for (int s = 0; s < L; ++s) {
      const Eigen::Index c = Eigen::Index(s) * B;
      h = transition(t, h, z, t.slice_cols(act_v, c, B));
      nn::Var pm, pd, qm, qd;  // Gaussian: mean and std; categorical: logits in pm and qm
      if constexpr (categorical) {
        pm = prior_stats(t, h);
        qm = posterior_stats(t, h, t.slice_cols(e, c, B));
        z = t.sample_onehot(qm, K, rng);
      } else {
        const auto pr = prior(t, h);
        const auto po = posterior(t, h, t.slice_cols(e, c, B));
        pm = pr.first;
        pd = pr.second;
        qm = po.first;
        qd = po.second;
        z = t.sample_gaussian(qm, qd, rng);
      }
      const nn::Var hz = t.concat_rows(h, z);
      const nn::Var so = t.mean(t.squared_error(decode(t, hz), t.slice_cols(obs, c, B)));
      const nn::Var sr = t.mean(t.squared_error(predict_reward(t, hz), t.slice_cols(rew, c, B)));
      if constexpr (categorical) {  // balanced and floored after the mean over all steps, below
        post_logits.push_back(qm);
        prior_logits.push_back(pm);
      } else {
        const nn::Var sk = nn::kl_balanced_gaussian(t, qm, qd, pm, pd, kl);
        lk = s == 0 ? sk : t.add(lk, sk);
      }
      lo = s == 0 ? so : t.add(lo, so);
      lr = s == 0 ? sr : t.add(lr, sr);
      out.h.push_back(h);
      out.z.push_back(z);
    }
    const S inv = S(1) / static_cast<S>(L);
    out.observation = t.scale(lo, inv);
    out.reward = t.scale(lr, inv);
    if constexpr (categorical) {
      // The KL of all B x L steps as one 1 x 1 mean (the steps' batch means averaged), balanced
      // and floored by nn::detail::balanced_kl as a single column.
      out.kl = nn::detail::balanced_kl(t, {o.kl_balance, o.free_nats, true}, [&](bool stop_post, bool stop_prior) {
        nn::Var sum{};
        for (int s = 0; s < L; ++s) {
          const auto k = static_cast<std::size_t>(s);
          const nn::Var q = stop_post ? t.stop_gradient(post_logits[k]) : post_logits[k];
          const nn::Var p = stop_prior ? t.stop_gradient(prior_logits[k]) : prior_logits[k];
          const nn::Var m = t.mean(t.kl_categorical(q, p, K));
          sum = s == 0 ? m : t.add(sum, m);
        }
        return t.scale(sum, inv);
      });
    } else {
      out.kl = t.scale(lk, inv);
    }
    out.total = t.add(t.add(out.observation, out.reward), t.scale(out.kl, static_cast<S>(o.kl_scale)));
    return out;
  }

  // -- the fused path (planning) --------------------------------------------------------------
  /// Buffers of imagine(); sized at first use, reused after.
  struct Workspace {
    Mat za, u, gi, gh, hz, hz_next, p, stats, q1, q2, r, eps;
  };

  /// Rolls the Gaussian prior forward from belief (h0, z0) under J action sequences: actions is
  /// (A * horizon) x J, rows k*A .. k*A+A-1 holding the action of step k. Adds each sequence's
  /// predicted rewards into returns (J). z is sampled from the prior (one rng.normal() per
  /// entry, column-major, step by step: the tape's sample_gaussian order). PlaNet's networks:
  /// relu, and a reward head of two hidden layers.
  template <class DA, class DR>
  void imagine(const Eigen::Ref<const nn::Vector<S>>& h0, const Eigen::Ref<const nn::Vector<S>>& z0,
               const Eigen::MatrixBase<DA>& actions, int horizon, Eigen::MatrixBase<DR>& returns, Workspace& w,
               Rng& rng) const
    requires(!categorical && act == nn::ActivationKind::relu && Config::head_layers == 2)
  {
    const Eigen::Index J = actions.cols();
    LOCA_ASSERT(actions.rows() == Eigen::Index(A) * horizon && returns.size() == J, "imagine: shapes");
    w.hz.resize(H + Z, J);
    w.hz.topRows(H).colwise() = h0;
    w.hz.bottomRows(Z).colwise() = z0;
    w.za.resize(Z + A, J);
    w.eps.resize(Z, J);
    using nn::Relu, nn::Sigmoid, nn::Softplus;
    const auto W = [&](typename nn::Parameters<S>::Id id) { return store_.value(id); };
    for (int k = 0; k < horizon; ++k) {
      w.za.topRows(Z) = w.hz.bottomRows(Z);
      w.za.bottomRows(A) = actions.middleRows(Eigen::Index(k) * A, A);
      product(W(in_.weight()), w.za, w.u);
      w.u.colwise() += W(in_.bias()).col(0);
      w.u = Relu::f(w.u.array()).matrix();
      // GRU (PyTorch's gate order r, z, n).
      product(W(gru_.weight_ih()), w.u, w.gi);
      w.gi.colwise() += W(gru_.bias_ih()).col(0);
      product(W(gru_.weight_hh()), w.hz.topRows(H), w.gh);
      w.gh.colwise() += W(gru_.bias_hh()).col(0);
      auto h = w.hz.topRows(H).array();
      const auto r = Sigmoid::f(w.gi.topRows(H).array() + w.gh.topRows(H).array());
      w.gi.middleRows(H, H) = Sigmoid::f(w.gi.middleRows(H, H).array() + w.gh.middleRows(H, H).array()).matrix();
      w.gi.bottomRows(H) = (w.gi.bottomRows(H).array() + r * w.gh.bottomRows(H).array()).tanh().matrix();
      const auto n = w.gi.bottomRows(H).array();
      h = n + w.gi.middleRows(H, H).array() * (h - n);
      // Prior, sampled.
      dense(prior_, 0, w.hz.topRows(H), w.p, true);
      dense(prior_, 1, w.p, w.stats, false);
      for (Eigen::Index i = 0; i < w.eps.size(); ++i) w.eps.data()[i] = static_cast<S>(rng.normal());
      w.hz.bottomRows(Z) =
          (w.stats.topRows(Z).array() + (Softplus::f(w.stats.bottomRows(Z).array()) + S(min_std)) * w.eps.array())
              .matrix();
      // Reward.
      dense(reward_, 0, w.hz, w.q1, true);
      dense(reward_, 1, w.q1, w.q2, true);
      dense(reward_, 2, w.q2, w.r, false);
      returns += w.r.row(0).transpose();
    }
  }

  /// One belief update while acting: h' = transition(h, z, a), z' = a posterior sample given
  /// the observation's features x (Inputs numbers). Records on `t` (cleared first).
  void update_belief(nn::Tape<S>& t, nn::Vector<S>& h, nn::Vector<S>& z, const nn::Vector<S>& a,
                     const Eigen::Ref<const nn::Vector<S>>& x, Rng& rng) {
    t.clear();
    const nn::Var hn = transition(t, t.constant(h), t.constant(z), t.constant(a));
    const nn::Var zn = sample(t, posterior_stats(t, hn, encode(t, t.constant(x))), rng);
    h = t.value(hn);
    z = t.value(zn);
  }

  /// One step of imagination: h' = transition(h, z, a), z' = a sample of the prior given h'.
  /// Records on `t` (cleared first).
  void prior_step(nn::Tape<S>& t, nn::Vector<S>& h, nn::Vector<S>& z, const nn::Vector<S>& a, Rng& rng) {
    t.clear();
    const nn::Var hn = transition(t, t.constant(h), t.constant(z), t.constant(a));
    const nn::Var zn = sample(t, prior_stats(t, hn), rng);
    h = t.value(hn);
    z = t.value(zn);
  }

  /// The reward head at (h, z) (1 number).
  S reward_at(nn::Tape<S>& t, const nn::Vector<S>& h, const nn::Vector<S>& z) {
    t.clear();
    Mat hz(H + Z, 1);
    hz << h, z;
    return t.value(predict_reward(t, t.constant(hz)))(0, 0);
  }
  /// The posterior's most likely (h, z) after the first step of an episode that starts at
  /// features x: its mean (Gaussian) or the one-hot of each variable's likeliest class.
  std::pair<nn::Vector<S>, nn::Vector<S>> first_belief_mean(nn::Tape<S>& t, const Eigen::Ref<const nn::Vector<S>>& x) {
    t.clear();
    const nn::Var h = transition(t, t.constant(nn::Vector<S>::Zero(H)), t.constant(nn::Vector<S>::Zero(Z)),
                                 t.constant(nn::Vector<S>::Zero(A)));
    const nn::Var q = posterior_stats(t, h, encode(t, t.constant(x)));
    const auto qv = t.value(q);
    nn::Vector<S> z(Z);
    if constexpr (categorical) {
      z.setZero();
      for (int v = 0; v < Config::stochastic; ++v) {
        Eigen::Index best = 0;
        qv.col(0).segment(v * K, K).maxCoeff(&best);  // the first of equal logits
        z(v * K + best) = S(1);
      }
    } else {
      z = qv.col(0).head(Z);
    }
    return {t.value(h), z};
  }

  template <class Ar>
  void io(Ar& ar) {
    ar(store_);
  }

 private:
  /// {in, units x head_layers, out}.
  static std::vector<int> head_sizes(int in, int out) {
    std::vector<int> s{in};
    s.insert(s.end(), Config::head_layers, head_units);
    s.push_back(out);
    return s;
  }
  std::pair<nn::Var, nn::Var> gaussian(nn::Tape<S>& t, nn::Var stats) {
    return {t.slice_rows(stats, 0, Z), t.add_scalar(t.softplus(t.slice_rows(stats, Z, Z)), static_cast<S>(min_std))};
  }
  /// out = a b, allocation-free once out has its shape (nn::detail::stack_product).
  template <class X, class Y>
  static void product(const X& a, const Y& b, Mat& out) {
    out.resize(a.rows(), b.cols());
    nn::detail::stack_product(a, b, out);
  }
  /// out = act(W_l x + b_l) for layer l of a DenseStack (relu when `relu`).
  template <class X>
  void dense(const nn::DenseStack<S>& stack, int l, const X& x, Mat& out, bool relu) const {
    const auto& layer = stack.layer(l);
    product(store_.value(layer.weight()), x, out);
    out.colwise() += store_.value(layer.bias()).col(0);
    if (relu) out = nn::Relu::f(out.array()).matrix();
  }

  nn::Parameters<S> store_;
  nn::Linear<S> in_;
  nn::GruCell<S> gru_;
  nn::DenseStack<S> prior_, post_, reward_, enc_, dec_;
  std::array<nn::Conv2d<S>, 4> conv_{};
  std::array<nn::ConvTranspose2d<S>, 4> deconv_{};
  nn::Linear<S> enc_fc_, dec_fc_;
};

// == loca::CemPlanner =========================================================================
//
// The cross-entropy method over action sequences (PlaNet, Hafner et al. 2019, Section 3): a
// diagonal Gaussian over `horizon` actions, mean 0 and standard deviation 1 at first; each of
// `iterations` rounds draws `candidates` sequences, clips them to [-1, 1], scores each by the sum
// of rewards a model predicts along it, and refits mean and standard deviation (population,
// PyTorch's unbiased=False) to the `top` best. The plan is the mean's first action.
// Choice: ties between scores are broken by the lower candidate index, so the elite set does not
// depend on the standard library's partial_sort. `warm_start` starts a decision from the previous
// mean shifted by one step (the last action 0) instead of 0; the standard deviation always
// restarts at 1.
// The model is any callable score(actions, horizon, returns, rng) that adds the predicted return of
// each column of actions ((A * horizon) x J) into returns (J), for example Rssm::imagine from a
// belief. After the first decision, plan() allocates nothing.

struct CemParams {
  int horizon = 12;      ///< H (PlaNet 12; the paper 50)
  int iterations = 10;   ///< I (PlaNet 10; the paper 25)
  int candidates = 1000; ///< J (PlaNet 1000; the paper 4000)
  int top = 100;         ///< K, the elite (PlaNet 100)
  bool warm_start = false;
  static constexpr const char* struct_name = "CemParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = CemParams;
    f(field("horizon", &P::horizon, {1, 1000}, "CEM horizon in model steps"));
    f(field("iterations", &P::iterations, {1, 1000}, "CEM iterations"));
    f(field("candidates", &P::candidates, {2, 1e6}, "CEM candidates"));
    f(field("top", &P::top, {1, 1e6}, "CEM elite size (at most the candidates)"));
    f(field("warm_start", &P::warm_start, "start each plan from the last one's mean, shifted"));
  }
  void validate() const {
    validate_fields(*this);
    detail::require_in(top, {1, static_cast<double>(candidates)}, struct_name, "top");
  }
};

template <class S, int A>
class CemPlanner {
 public:
  using Mat = nn::Matrix<S>;
  explicit CemPlanner(const CemParams& p = {}) : p_(p) {
    p_.validate();
    mean_.setZero(A * p_.horizon);
  }
  const CemParams& params() const { return p_; }
  /// Forgets the warm start (call at each episode's start).
  void reset() { mean_.setZero(A * p_.horizon); }

  template <class Score>
  Eigen::Matrix<S, A, 1> plan(Score&& score, Rng& rng) {
    const int n = A * p_.horizon, J = p_.candidates, K = p_.top;
    if (p_.warm_start) {
      for (int i = 0; i + A < n; ++i) mean_(i) = mean_(i + A);  // in place: no temporary
      mean_.tail(A).setZero();
    } else {
      mean_.setZero(n);
    }
    std_.setOnes(n);
    actions_.resize(n, J);
    returns_.resize(J);
    order_.resize(static_cast<std::size_t>(J));
    for (int it = 0; it < p_.iterations; ++it) {
      for (Eigen::Index j = 0; j < J; ++j)
        for (Eigen::Index i = 0; i < n; ++i)
          actions_(i, j) = std::clamp(static_cast<S>(mean_(i) + std_(i) * static_cast<S>(rng.normal())), S(-1), S(1));
      returns_.setZero();
      score(actions_, p_.horizon, returns_, rng);
      for (int j = 0; j < J; ++j) order_[static_cast<std::size_t>(j)] = j;
      std::partial_sort(order_.begin(), order_.begin() + K, order_.end(), [&](int a, int b) {
        return returns_(a) > returns_(b) || (returns_(a) == returns_(b) && a < b);
      });
      mean_.setZero();
      for (int k = 0; k < K; ++k) mean_ += actions_.col(order_[static_cast<std::size_t>(k)]);
      mean_ /= static_cast<S>(K);
      std_.setZero();
      for (int k = 0; k < K; ++k) std_.array() += (actions_.col(order_[static_cast<std::size_t>(k)]) - mean_).array().square();
      std_ = (std_ / static_cast<S>(K)).cwiseSqrt();
    }
    return mean_.template head<A>();
  }
  /// The mean sequence after the last plan() ((A * horizon) numbers).
  const nn::Vector<S>& mean() const { return mean_; }
  /// Its standard deviation after the last plan() (the last refit's).
  const nn::Vector<S>& deviation() const { return std_; }

  template <class Ar>
  void io(Ar& ar) {
    ar(mean_);
  }

 private:
  CemParams p_;
  nn::Vector<S> mean_, std_, returns_;
  Mat actions_;
  std::vector<int> order_;
};

// == loca::PlaNet =============================================================================
//
// PlaNet (Hafner et al. 2019) as the paper runs it on ReacherLoCA (Section 4, Appendix B): an
// Rssm learned from whole episodes in a replay buffer, a CemPlanner acting in it, exploration
// noise N(0, 0.3^2) on the executed action (clipped to [-1, 1]). An episode is stored when it
// ends (or is cut); the buffer starts with `seed_episodes` (50) episodes of the uniform random
// policy, and after every stored episode once the buffer is seeded the model takes
// `updates_per_episode` (100) Adam steps (1e-3, eps 1e-4; gradient norm clipped at 1000) on
// batches of B = 50 sequences of L = 50 steps, each from an episode drawn uniformly and a start
// drawn uniformly in it. Two replay variants (Appendix B of the paper): ReplayMode::keep keeps the
// buffer across phases; ReplayMode::reset clears it at the start of phases 2 and 3 and refills it
// with `seed_episodes` random episodes. The random episodes are acted in the real environment and
// count as training steps of their phase (the paper says "50 random episodes (50000 steps)";
// the authors' DreamerV2 code counts a phase's steps from its new buffer's size), so every
// variant sees the same number of environment steps per phase.
//
// Observations. State (ReacherLoCA's 8 numbers q1, q2, q1', q2', finger-to-T1, finger-to-T2):
// the model sees 10 features (3 cos q1, 3 sin q1, 3 cos q2, 3 sin q2, 0.3 q1', 0.3 q2', 15 x the
// four distances). Choice: the angles are not wrapped by the simulator, so they enter as cosine
// and sine. The scales matter because the decoder's likelihood has unit variance (PlaNet's): with
// features in [-1, 1] the model found reconstruction too cheap to keep more than the free nats
// (a trained model's one-step error was 0.35 of a constant predictor's, against 0.10 with these
// scales and 0.27 with three times larger ones; tests/test_planet.cpp). Pixels: bytes / 255 - 0.5
// in CHW order (PlaNet's preprocessing without its 5-bit quantisation and noise); the buffer
// keeps the bytes.
//
// Action repeat. ReacherLoCA repeats each action for 2 physics steps (the paper's setting). On top
// of that, PlaNetParams::action_repeat = k holds each planned (or random) action for k decisions:
// the model then steps once per k decisions, a stored step holding the action, the k rewards'
// sum and the last observation (fewer at an episode's end). The paper's configuration has k = 2,
// the CPU configuration k = 4, which makes plans rarer and the horizon longer in time. Choice:
// k = 2 (4 physics steps per model step) for the paper's: where Appendix B names no value the
// paper keeps the original papers' best settings (Section 4), and PlaNet's for the reacher
// repeats each action 4 physics steps; the environment's repeat of 2 is DreamerV2's.
//
// The evaluation policy plans without exploration noise from its own belief, reset at each
// evaluation episode (an EpisodicPolicy); it reads the agent's model and never changes it.
//
// Configurations: PlaNetPaperConfig (PlaNet's sizes) with planet_paper_params(replay) is what the
// paper ran; PlaNetCpuConfig with planet_cpu_params(replay) is the default that fits a CPU (see
// planet_cpu_params for how it was chosen).

enum class ReplayMode : std::uint8_t { keep = 0, reset = 1 };
constexpr auto enum_names(ReplayMode) {
  return std::array{Named<ReplayMode>{ReplayMode::keep, "keep"}, Named<ReplayMode>{ReplayMode::reset, "reset"}};
}

struct PlaNetPaperConfig : RssmDefaults {};

struct PlaNetParams {
  double learning_rate = 1e-3;     ///< Adam (PlaNet; the paper's grid: 1e-4, 3e-4, 1e-3)
  double adam_epsilon = 1e-4;      ///< PlaNet
  double grad_clip = 1000.0;       ///< gradient-norm clipping (PlaNet)
  double kl_scale = 1.0;           ///< beta (the paper's grid: 0, 1, 3, 10; its pick: 1 with the reset, 0 without)
  double free_nats = 3.0;          ///< PlaNet
  int batch = 50;                  ///< B sequences per update
  int length = 50;                 ///< L steps per sequence
  int updates_per_episode = 100;   ///< Adam steps after each stored episode (PlaNet's C)
  int seed_episodes = 50;          ///< random episodes that seed (and, with reset, refill) the buffer
  double exploration_noise = 0.3;  ///< standard deviation of the noise on executed actions
  int action_repeat = 2;           ///< decisions per model step (each planned action is held so long)
  ReplayMode replay = ReplayMode::keep;
  CemParams cem{50, 25, 4000, 100, false};  ///< the paper's H, I, J (Appendix B), PlaNet's K

  /// The hyperparameters (the replay variant is the experiment's, not one of them).
  static constexpr const char* struct_name = "PlaNetParams";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = PlaNetParams;
    f(field("kl_scale", &P::kl_scale, {0, 1000}, "KL weight beta"));
    f(field("learning_rate", &P::learning_rate, {0, 1e6, true}, "the world model's Adam step size"));
    f(field("adam_epsilon", &P::adam_epsilon, {0, 1, true}, "Adam's epsilon"));
    f(field("grad_clip", &P::grad_clip, {0, 1e12, true}, "gradient-norm clipping"));
    f(field("free_nats", &P::free_nats, {0, 1000}, "the KL's floor per step"));
    f(field("batch", &P::batch, {1, 10000}, "sequences per update"));
    f(field("length", &P::length, {1, 10000}, "model steps per sequence"));
    f(field("updates_per_episode", &P::updates_per_episode, {0, 100000}, "world-model updates after each episode"));
    f(field("seed_episodes", &P::seed_episodes, {1, 100000}, "random episodes that seed (with the reset, refill) the buffer"));
    f(field("exploration_noise", &P::exploration_noise, {0, 10}, "standard deviation of the noise on executed actions"));
    f(field("action_repeat", &P::action_repeat, {1, 100}, "decisions each planned action is held (the model steps once per k)"));
    f(nested(&P::cem));
  }
  void validate() const {
    validate_fields(*this);
    cem.validate();
  }
};

/// PlaNet as the paper ran it (Appendix B) for replay variant `replay`: each variant's curve in
/// Figure 3c is its own best setting of the grid, with the buffer reset KL scale 1 and step size
/// 1e-3 (the defaults), and without it KL scale 0 and 1e-3 (see planet_cpu_params for what KL
/// scale 0 does to this implementation's planner).
inline PlaNetParams planet_paper_params(ReplayMode replay) {
  PlaNetParams p;
  p.replay = replay;
  p.kl_scale = replay == ReplayMode::reset ? 1.0 : 0.0;
  return p;
}

/// The CPU configuration's networks: state observations, h 32, z 4, hidden 32, embedding 32.
struct PlaNetCpuConfig : RssmDefaults {
  static constexpr int deterministic = 32, stochastic = 4, hidden = 32, embedding = 32;
};

/// The CPU configuration (the `loca` driver's default) for replay variant `replay`, chosen by
/// measurement on one core of a 2-core AMD EPYC (Zen 3), where the paper's planner (H 50 x I 25
/// x J 4000: 5 million model steps per decision) takes 73 s a decision. Planning dominates the
/// cost, so:
///   - networks of 32 (h 32, z 4): 1.6 million prior steps/s in imagine();
///   - each planned action held for 4 decisions (8 physics steps): one plan per 4 decisions, and
///     a horizon of 15 model steps looks 2.4 s ahead. Tried first at 1 decision per model step,
///     in four configurations (h 32 or 64, CEM up to H 20, I 6, J 200): 10-20 s per episode, and
///     phase 1's last evaluation at 0.49-0.87 of the oracle after 40,000 decisions. A diagnosis
///     after 30,000 found the plans settled at T2 in every episode: its reward (2) comes within
///     0.6 s of lookahead, T1's (4) often does not;
///   - CEM with H 15, I 5, J 150, K 15, warm-started; 100 updates of 16 x 32 sequences per
///     episode; the paper's 50 random seed (and refill) episodes.
/// Each variant's setting by the paper's rule (Appendix B), step size 1e-3: with the reset the
/// paper's pick, KL scale 1; without it KL scale 1 too, the best phase 3 of KL scale {0, 1} when
/// neither exceeds 80 % in phase 3. The paper's pick, 0, multiplies the whole KL term by 0 here,
/// so the prior, which only the KL term trains, stays as initialised and CEM plans in noise: 2
/// runs at this configuration ended phases 1, 2 and 3 at 0.015, 0.021 and 0.017 of the oracle
/// (whether the authors' PlaNet scaled another KL term by it is not stated). A run cost about 2.3 ms per
/// decision on Zen 3, evaluations and updates included. With phase 1 as long as the paper's
/// (150,000 decisions; then 20 seed episodes) it ended phase 1 at 0.92-0.96 of the oracle in 3
/// runs on Zen 3, but at 0.86 (0.81-0.93) in 5 runs on Zen 5, short of the 90 % the verdict needs;
/// the same 5 runs trained on to 300,000 decisions ended at 0.915 (200,000), 0.961 with every run
/// past 0.92 (250,000) and 0.920 (300,000), so planet_cpu_schedule's phase 1 is 250,000 decisions.
inline PlaNetParams planet_cpu_params(ReplayMode replay) {
  PlaNetParams p = planet_paper_params(replay);
  p.kl_scale = 1.0;
  p.batch = 16;
  p.length = 32;
  p.updates_per_episode = 100;
  p.action_repeat = 4;
  p.cem = {15, 5, 150, 15, true};
  return p;
}

/// The pixel configuration's networks: 64 x 64 x 3 frames (at 32 x 32 the finger and T2 share a
/// few pixels) through Rssm's image coders of depth 8, and h 64, z 16, hidden 64; run it with
/// planet_cpu_params(replay) and planet_pixel_schedule(). Chosen by cost, then by runs (results
/// document, "From pixels"): depth 8 costs 1.4 times depth 4's per update; behind it
/// PlaNetCpuConfig's h 32, z 4 held run 0 at 0.10-0.30 of the oracle at 80,000-100,000
/// decisions, the wider RSSM at 0.56-0.89, for 4 % more per update (the coders are 98 % of it).
/// Its 2 keep runs ended planet_cpu_schedule's phase 1 of 250,000 decisions at 0.923 and 0.833
/// of the oracle (0.878), so, the cheapest candidate next, the same networks went on under longer
/// phases 1: 0.888 at 300,000, 0.930 at 350,000 (0.924 and 0.937), hence planet_pixel_schedule.
struct PlaNetPixelConfig : PlaNetCpuConfig {
  static constexpr int deterministic = 64, stochastic = 16, hidden = 64;
  static constexpr int cnn_depth = 8, embedding = 32 * cnn_depth;
};

/// The paper's PlaNet schedule (Appendix B, Table B.1) in decisions, the protocol's steps: 3e5,
/// 2.5e5 and 2.5e5 environment (physics) steps at an action repeat of 2, 5 evaluation episodes
/// every 1e4 physics steps, and before training.
inline Schedule planet_schedule() {
  Schedule s;
  s.phases = loca_phases(150000, 125000, 125000);
  s.eval_interval = 5000;
  s.eval_episodes = 5;
  s.top_terminal_episodes = 0;
  return s;
}

/// The CPU configuration's schedule, in decisions (500 per episode): phase 1 of 250,000 (the
/// paper: 150,000; the shortest measured that ends it near-optimal, see planet_cpu_params),
/// phases 2 and 3 of 210,000 each (the paper's proportion to phase 1, 125 : 150, rounded up to
/// whole evaluation intervals), and the paper's 5 evaluation episodes every 5,000 decisions and
/// before training (so that a phase's last 5 evaluations span its last 20,000 decisions, as in
/// the paper).
inline Schedule planet_cpu_schedule() {
  Schedule s = planet_schedule();
  s.phases = loca_phases(250000, 210000, 210000);
  return s;
}

/// The pixel configuration's schedule: planet_cpu_schedule's with a phase 1 of 350,000 decisions,
/// the shortest measured that PlaNetPixelConfig's 2 runs end near-optimal (250,000 and 300,000
/// did not), and phases 2 and 3 of 295,000 (125 : 150 of it, rounded up to whole evaluation intervals).
inline Schedule planet_pixel_schedule() {
  Schedule s = planet_cpu_schedule();
  s.phases = loca_phases(350000, 295000, 295000);
  return s;
}

/// A frame of N bytes stored as its differences from a reference frame: records of (bytes alike,
/// bytes that differ, those bytes), the counts as LEB128 varints; exact, decode(encode(f)) == f.
/// A ReacherLoCA frame differs from the scene without the arm only where the arm is: 274 of
/// 12,288 bytes on average at 64 x 64 (bench_reacher), so a pixel replay buffer is some 40 times
/// smaller than with whole frames.
template <std::size_t N>
struct FrameDiff {
  static_assert(N >= 1 && N < (std::size_t{1} << 28), "loca::FrameDiff: a frame holds 1 to 2^28 - 1 bytes");
  /// Opens each stored episode, so that a state whose frames were stored whole is refused.
  static constexpr std::uint32_t archive_tag = 0x46444946;  // "FIDF"
  static constexpr std::uint64_t archive_min_bytes = 8;  // the size of `data`
  std::vector<std::uint8_t> data;

  static FrameDiff encode(const std::uint8_t* frame, const std::uint8_t* reference) {
    std::vector<std::uint8_t> out;
    const auto put = [&out](std::size_t v) {
      for (; v >= 0x80; v >>= 7) out.push_back(static_cast<std::uint8_t>(v | 0x80));
      out.push_back(static_cast<std::uint8_t>(v));
    };
    for (std::size_t i = 0; i < N;) {
      std::size_t j = i;
      while (j < N && frame[j] == reference[j]) ++j;
      if (j == N) break;  // alike to the end: no record
      std::size_t k = j;
      while (k < N && frame[k] != reference[k]) ++k;
      put(j - i);
      put(k - j);
      out.insert(out.end(), frame + j, frame + k);
      i = k;
    }
    FrameDiff d;
    d.data.assign(out.begin(), out.end());  // exactly its size: a buffer holds millions
    return d;
  }
  /// Writes the frame into `frame` (N bytes); with `frame` null, only checks the records.
  void decode(const std::uint8_t* reference, std::uint8_t* frame) const {
    if (frame != nullptr) std::memcpy(frame, reference, N);
    std::size_t at = 0, p = 0;
    const auto get = [&] {
      std::size_t v = 0;
      for (int shift = 0;; shift += 7) {
        detail::require(p < data.size() && shift < 28, "loca::FrameDiff: a corrupt frame record");
        const std::uint8_t b = data[p++];
        v |= static_cast<std::size_t>(b & 0x7F) << shift;
        if (b < 0x80) return v;
      }
    };
    while (p < data.size()) {
      at += get();
      const std::size_t n = get();
      detail::require(at <= N && n <= N - at && n <= data.size() - p, "loca::FrameDiff: a corrupt frame record");
      if (frame != nullptr) std::memcpy(frame + at, data.data() + p, n);
      at += n;
      p += n;
    }
  }
  bool operator==(const FrameDiff&) const = default;
  template <class Ar>
  void io(Ar& ar) {
    ar(data);
    if constexpr (is_loading<Ar>) decode(nullptr, nullptr);  // sampling never meets a bad record
  }
};

/// The replay buffer: whole episodes, step t holding (a_{t-1}, r_{t-1}, o_t) (see Rssm).
template <class Stored, int A>
struct EpisodeReplay {
  struct Episode {
    static constexpr bool tagged = requires { Stored::archive_tag; };
    static constexpr std::uint64_t archive_min_bytes = (tagged ? 4 : 0) + 3 * 8;  // the tag, three sizes
    std::vector<Stored> observations;
    std::vector<float> actions;  ///< A per step
    std::vector<float> rewards;  ///< 1 per step
    std::size_t steps() const { return observations.size(); }
    template <class Ar>
    void io(Ar& ar) {
      if constexpr (tagged) {
        std::uint32_t tag = Stored::archive_tag;
        ar(tag);
        detail::require(tag == Stored::archive_tag,
                        "loca::EpisodeReplay: this state's replay buffer holds whole frames, as loca.hpp stored them "
                        "before FrameDiff; continue it with the build that wrote it");
      }
      ar(observations, actions, rewards);
      if constexpr (is_loading<Ar>)  // sampling indexes all three by step
        detail::require(actions.size() == static_cast<std::size_t>(A) * steps() && rewards.size() == steps(),
                        "loca::EpisodeReplay: an episode's actions or rewards do not match its steps");
    }
  };
  std::vector<Episode> episodes;
  template <class Ar>
  void io(Ar& ar) {
    ar(episodes);
  }
};

namespace detail {
/// ReacherLoCA's observation as a model's input, shared by PlaNet and DreamerV2: pixels scaled
/// to [-0.5, 0.5] (CHW), or the state's angles as (cos, sin) and its other numbers scaled to
/// about unit size (10 numbers). Replay stores a frame as its FrameDiff from the scene without
/// the arm, a state as the 10 floats.
template <class S, class Env>
struct ReacherCoding {
  static constexpr bool pixels = Env::pixels;
  static constexpr int inputs = pixels ? 3 * 64 * 64 : 10;
  using Observation = typename Env::Observation;
  using Frame = typename Env::Frame;
  using Stored = std::conditional_t<pixels, FrameDiff<sizeof(Frame)>, std::array<float, 10>>;
  using Vec = nn::Vector<S>;
  /// The renderer's static layers (floor, walls, targets, base): what a stored frame differs from.
  static const Frame& reference() {
    static const Frame f = [] {
      const typename Env::Renderer renderer;
      const image::View v = renderer.background();
      Frame r{};
      for (int y = 0; y < v.height; ++y)
        std::memcpy(r.data() + static_cast<std::size_t>(y) * 3 * v.width, v.row(y), 3 * static_cast<std::size_t>(v.width));
      return r;
    }();
    return f;
  }
  static void features(const Observation& o, Eigen::Ref<Vec> x) {
    if constexpr (pixels) {
      constexpr int n = 64 * 64;
      for (int i = 0; i < n; ++i)
        for (int c = 0; c < 3; ++c) x(c * n + i) = static_cast<S>(o[static_cast<std::size_t>(i * 3 + c)]) / S(255) - S(0.5);
    } else {
      const double f[10] = {3.0 * std::cos(o(0)), 3.0 * std::sin(o(0)), 3.0 * std::cos(o(1)), 3.0 * std::sin(o(1)),
                            0.3 * o(2),           0.3 * o(3),           15.0 * o(4),          15.0 * o(5),
                            15.0 * o(6),          15.0 * o(7)};
      for (int i = 0; i < 10; ++i) x(i) = static_cast<S>(f[i]);
    }
  }
  static Stored store(const Observation& o) {
    if constexpr (pixels) {
      return Stored::encode(o.data(), reference().data());
    } else {
      Stored s;
      Vec x(10);
      features(o, x);
      for (int i = 0; i < 10; ++i) s[static_cast<std::size_t>(i)] = static_cast<float>(x(i));
      return s;
    }
  }
  static void load(const Stored& s, Eigen::Ref<Vec> x) {
    if constexpr (pixels) {
      Frame f;
      s.decode(reference().data(), f.data());
      features(f, x);
    } else {
      for (int i = 0; i < 10; ++i) x(i) = static_cast<S>(s[static_cast<std::size_t>(i)]);
    }
  }
};

/// Fills `batch` with B sequences of L steps from `replay`'s episodes `eligible` (each at least
/// L steps): per sequence an episode uniformly, then a start uniformly.
template <class Coding, class Replay, class S>
void sample_sequences(const Replay& replay, const std::vector<std::size_t>& eligible, int B, int L, int A,
                      SequenceBatch<S>& batch, Rng& rng) {
  batch.batch = B;
  batch.length = L;
  batch.observations.resize(Coding::inputs, Eigen::Index(B) * L);
  batch.actions.resize(A, Eigen::Index(B) * L);
  batch.rewards.resize(1, Eigen::Index(B) * L);
  for (int b = 0; b < B; ++b) {
    const auto& ep = replay.episodes[eligible[static_cast<std::size_t>(rng.integer(static_cast<std::uint64_t>(eligible.size())))]];
    const std::size_t start = static_cast<std::size_t>(rng.integer(static_cast<std::uint64_t>(ep.steps() - static_cast<std::size_t>(L) + 1)));
    for (int s = 0; s < L; ++s) {
      const Eigen::Index c = Eigen::Index(s) * B + b;
      const std::size_t k = start + static_cast<std::size_t>(s);
      Coding::load(ep.observations[k], batch.observations.col(c));
      for (int i = 0; i < A; ++i) batch.actions(i, c) = static_cast<S>(ep.actions[k * static_cast<std::size_t>(A) + static_cast<std::size_t>(i)]);
      batch.rewards(0, c) = static_cast<S>(ep.rewards[k]);
    }
  }
}

/// The episodes of `replay` with at least L steps (an error naming `who` when there is none).
template <class Replay>
void eligible_episodes(const Replay& replay, int L, std::vector<std::size_t>& out, const char* who, const char* param) {
  out.clear();
  for (std::size_t e = 0; e < replay.episodes.size(); ++e)
    if (static_cast<int>(replay.episodes[e].steps()) >= L) out.push_back(e);
  if (out.empty())
    throw Error(std::string(who) + ": no episode in the buffer holds " + std::to_string(L) + " steps (lower " + param + ")");
}
}  // namespace detail

/// PlaNet for ReacherLoCA<EnvConfig> (state or pixel observations, from EnvConfig).
template <class Config, class Env>
class PlaNet {
  static constexpr bool pixels = Env::pixels;
  static_assert(!pixels || Env::image_size == 64, "loca::PlaNet: pixel observations must be 64 x 64 (PlaNet's networks)");
  static_assert(Config::actions == 2, "loca::PlaNet: ReacherLoCA has two actions; set Config::actions = 2");

 public:
  using S = typename Config::Scalar;
  static constexpr int A = Config::actions;
  using Coding = detail::ReacherCoding<S, Env>;
  static constexpr int inputs = Coding::inputs;
  using Model = Rssm<Config, inputs, pixels ? 64 : 0>;
  using Observation = typename Env::Observation;
  using Stored = typename Coding::Stored;
  using Replay = EpisodeReplay<Stored, A>;
  using Action = typename Env::Action;
  using Vec = nn::Vector<S>;

  PlaNet(Rng init, PlaNetParams params = {}) : p_(params), model_((params.validate(), init)), planner_(params.cem) {
    nn::AdamParams ap;
    ap.lr = p_.learning_rate;
    ap.eps = p_.adam_epsilon;
    adam_ = nn::Adam<S>(model_.parameters().parameters().size(), ap);
    random_left_ = p_.seed_episodes;
  }

  /// The model's input for one observation (detail::ReacherCoding).
  static void features(const Observation& o, Eigen::Ref<Vec> x) { Coding::features(o, x); }

  // -- the Agent interface ------------------------------------------------------------------
  void begin_episode(const Observation& o, Rng&) {
    current_ = {};
    current_.observations.push_back(store(o));
    current_.actions.insert(current_.actions.end(), A, 0.0f);
    current_.rewards.push_back(0.0f);
    belief_.reset(planner_);
    block_reward_ = 0.0;
    block_decisions_ = 0;
  }
  Action act(const Observation& o, Rng& rng) {
    if (belief_.hold > 0) {  // within a model step of action_repeat decisions
      --belief_.hold;
      return belief_.held;
    }
    Action a;
    if (random_left_ > 0) {
      for (int i = 0; i < A; ++i) a(i) = rng.uniform(-1.0, 1.0);
    } else {
      const auto plan = decide(model_, planner_, act_tape_, scratch_, belief_, o, rng);
      for (int i = 0; i < A; ++i)
        a(i) = std::clamp(static_cast<double>(plan(i)) + p_.exploration_noise * rng.normal(), -1.0, 1.0);
    }
    return belief_.take(a, p_.action_repeat);
  }
  void observe(const Transition<Observation, Action>& t, Rng& rng) {
    const bool end = t.terminated || t.truncated;
    block_reward_ += t.reward;
    if (++block_decisions_ == p_.action_repeat || end) {  // a model step: its action, summed reward, last observation
      for (int i = 0; i < A; ++i) current_.actions.push_back(static_cast<float>(t.action(i)));
      current_.rewards.push_back(static_cast<float>(block_reward_));
      current_.observations.push_back(store(t.next_observation));
      block_reward_ = 0.0;
      block_decisions_ = 0;
    }
    if (!end) return;
    replay_.episodes.push_back(std::move(current_));
    current_ = {};
    if (random_left_ > 0) --random_left_;
    if (random_left_ == 0) train(p_.updates_per_episode, rng);
  }
  /// Called by the protocol when phase `phase` (1-based) begins.
  void begin_phase(int phase, Rng&) {
    if (!phase_start_changes_nothing(phase)) {
      replay_.episodes.clear();
      random_left_ = p_.seed_episodes;
    }
  }
  /// Whether begin_phase(phase) leaves the agent as it was (a kept replay's; Experiment::reschedule).
  bool phase_start_changes_nothing(int phase) const { return phase <= 1 || p_.replay != ReplayMode::reset; }

 private:
  /// What acting carries through an episode (the agent's own, and each evaluation policy's).
  struct Belief {
    Vec h, z, previous;  ///< the latent state and the last model step's action
    Action held = Action::Zero();  ///< the action held for the rest of a model step
    int hold = 0;                  ///< decisions it is still held
    void reset(CemPlanner<S, A>& planner) {
      h.setZero(Model::H);
      z.setZero(Model::Z);
      previous.setZero(A);
      hold = 0;
      planner.reset();
    }
    /// Starts a model step with action a, held for `repeat` decisions.
    const Action& take(const Action& a, int repeat) {
      for (int i = 0; i < A; ++i) previous(i) = static_cast<S>(a(i));  // element by element: copying a
      held = a;  // 2-vector whole across scalar types trips g++'s -Warray-bounds in Eigen's AVX code
      hold = repeat - 1;
      return held;
    }
  };
  /// Buffers of a decision (the agent's own, and each evaluation policy's).
  struct Scratch {
    Vec x;
    typename Model::Workspace work;
  };

 public:
  /// The frozen planner: its own belief and CEM state, the agent's model read only.
  class Policy {
   public:
    explicit Policy(const PlaNet& agent) : agent_(&agent), planner_(agent.p_.cem), model_(agent.model_) {}
    void begin_episode(const Observation&, Rng&) { belief_.reset(planner_); }
    Action operator()(const Observation& o, Rng& rng) {
      if (belief_.hold > 0) {
        --belief_.hold;
        return belief_.held;
      }
      const auto plan = decide(model_, planner_, tape_, scratch_, belief_, o, rng);
      Action a;
      for (int i = 0; i < A; ++i) a(i) = static_cast<double>(plan(i));
      return belief_.take(a, agent_->p_.action_repeat);
    }

   private:
    const PlaNet* agent_;
    CemPlanner<S, A> planner_;
    Model model_;  // a copy: the tape records on a non-const model
    nn::Tape<S> tape_;
    Scratch scratch_;
    Belief belief_;
  };
  Policy evaluation_policy() const { return Policy(*this); }

  // -- training -----------------------------------------------------------------------------
  struct UpdateStats {
    double total = 0, observation = 0, reward = 0, kl = 0, grad_norm = 0;
  };
  /// `n` world-model updates on batches from the buffer. A non-finite loss or gradient throws
  /// loca::Error naming the update and the loss term, before the parameters change.
  UpdateStats train(int n, Rng& rng) {
    UpdateStats last;
    if (n <= 0) return last;
    // the buffer does not change during the n updates
    detail::eligible_episodes(replay_, p_.length, eligible_, "PlaNet", "PlaNetParams::length");
    for (int i = 0; i < n; ++i) last = update(rng);
    return last;
  }

  const Replay& replay() const { return replay_; }
  const Model& model() const { return model_; }
  Model& model() { return model_; }
  const PlaNetParams& params() const { return p_; }
  std::int64_t updates() const { return updates_; }
  int random_episodes_left() const { return random_left_; }
  /// The reward model at the belief of an episode's first step in observation o, per decision
  /// (a model step's prediction over action_repeat); for heatmaps.
  double predicted_reward(const Observation& o) {
    Vec x(inputs);
    features(o, x);
    const auto [h, z] = model_.first_belief_mean(act_tape_, x);
    return static_cast<double>(model_.reward_at(act_tape_, h, z)) / p_.action_repeat;
  }

  template <class Ar>
  void io(Ar& ar) {
    ar(model_, adam_, replay_, current_, random_left_, updates_, belief_.h, belief_.z, belief_.previous,
       belief_.held, belief_.hold, block_reward_, block_decisions_);
    planner_.io(ar);
  }

 private:

  static Stored store(const Observation& o) { return Coding::store(o); }

  /// One plan: the belief updated with observation o, then CEM from it (the agent's or a policy's).
  static Eigen::Matrix<S, A, 1> decide(Model& model, CemPlanner<S, A>& planner, nn::Tape<S>& tape, Scratch& scratch,
                                       Belief& b, const Observation& o, Rng& rng) {
    scratch.x.resize(inputs);
    features(o, scratch.x);
    model.update_belief(tape, b.h, b.z, b.previous, scratch.x, rng);
    return planner.plan(
        [&](const auto& actions, int horizon, auto& returns, Rng& r) {
          model.imagine(b.h, b.z, actions, horizon, returns, scratch.work, r);
        },
        rng);
  }

  UpdateStats update(Rng& rng) {
    detail::sample_sequences<Coding>(replay_, eligible_, p_.batch, p_.length, A, batch_, rng);
    tape_.clear();
    ++updates_;
    typename Model::LossTerms terms;
    try {
      terms = model_.loss(tape_, batch_, {p_.kl_scale, p_.free_nats}, rng);
    } catch (const Error& e) {  // a non-finite standard deviation, from weights that diverged
      tape_.clear();
      throw Error("PlaNet: non-finite values in the world model at world-model update " + std::to_string(updates_) +
                  " (" + e.what() + ")");
    }
    UpdateStats st;
    st.total = static_cast<double>(tape_.value(terms.total)(0, 0));
    st.observation = static_cast<double>(tape_.value(terms.observation)(0, 0));
    st.reward = static_cast<double>(tape_.value(terms.reward)(0, 0));
    st.kl = static_cast<double>(tape_.value(terms.kl)(0, 0));
    const auto fail = [&](const std::string& what) {
      throw Error("PlaNet: non-finite " + what + " at world-model update " + std::to_string(updates_) +
                  " (loss: observation " + detail::shortest(st.observation) + ", reward " +
                  detail::shortest(st.reward) + ", KL " + detail::shortest(st.kl) + ")");
    };
    if (!std::isfinite(st.observation)) fail("observation loss");
    if (!std::isfinite(st.reward)) fail("reward loss");
    if (!std::isfinite(st.kl)) fail("KL loss");
    auto& store = model_.parameters();
    store.zero_grad();
    tape_.backward(terms.total);
    st.grad_norm = nn::clip_grad_norm(p_.grad_clip, store);
    if (!std::isfinite(st.grad_norm)) fail("gradient");
    adam_.step(store);
    if (!store.parameters().allFinite()) fail("parameter");
    return st;
  }

  PlaNetParams p_;
  Model model_;
  CemPlanner<S, A> planner_;
  nn::Adam<S> adam_;
  // The world model's tape and acting's, apart so that each keeps its nodes' shapes (from pixels a
  // world-model node holds B x L frames; recorded over acting's one-column nodes it would be
  // reallocated at the first update of every episode).
  nn::Tape<S> tape_, act_tape_;
  Replay replay_;
  typename Replay::Episode current_;
  Belief belief_;
  int random_left_ = 0;
  double block_reward_ = 0.0;  // reward of the model step under way
  int block_decisions_ = 0;    // its decisions so far
  std::int64_t updates_ = 0;
  SequenceBatch<S> batch_;
  std::vector<std::size_t> eligible_;
  Scratch scratch_;
};

// == loca::DreamerV2 ==========================================================================
//
// DreamerV2 (Hafner et al. 2021; Section 4 and Appendix B of the paper) on ReacherLoCA: the RSSM
// above with the categorical latent as world model, and an actor and a critic learned in
// imagination. The replay, the seed episodes and the two replay variants are PlaNet's.
//
// Training: after the seed episodes, `pretrain` updates, then one update every `train_every`
// decisions, each on B sequences of L steps drawn uniformly (episode, then start):
//   1. the world-model loss (Rssm::loss, categorical), Adam;
//   2. imagination of `horizon` steps from every posterior state of that batch (B x L starts,
//      the model as just updated, the starts' gradients stopped): at state k the actor samples
//      a_k from stop_gradient(feature_k), the prior samples the next z (straight-through);
//   3. rewards r_k = reward head at feature k and values v_k = the target critic's, and the
//      lambda-returns (DreamerV2's, with discount gamma at every step; no discount head)
//          R_{H-1} = r_{H-1} + gamma v_H,  R_k = r_k + gamma ((1 - lambda) v_{k+1} + lambda R_{k+1});
//   4. the actor loss, by backpropagation through the learned dynamics (DreamerV2's `dynamics`
//      gradient for continuous actions) with weights w_k = gamma^k:
//          - mean_{k < H-1} w_k (R_{k+1} + eta entropy_k)
//      only the actor's parameters are stepped;
//   5. the critic loss mean_{k < H} w_k (v(sg(feature_k)) - sg(R_k))^2 / 2; the target critic is
//      a copy of the critic taken before the first update and every `target_every` updates.
// Choice: the actor is a tanh-transformed normal (DreamerV1's `tanh_normal`, one of the forms
// DreamerV2 offers; its default for continuous actions, which the paper ran, is a truncated
// normal): pre-tanh mean 5 tanh(m / 5) (DreamerV1's), standard deviation 2 sigmoid(s / 2) + 0.1
// (the scale of DreamerV2's truncated normal, minimum 0.1); its entropy is estimated from the
// imagined sample, -log p(a) (DreamerV1 averages such estimates over samples; one sample has the
// same expectation). Acting samples from it; the evaluation policy takes tanh of the mean.
// Choice: the optimisers' weight decay is decoupled, every parameter scaled by (1 - decay)
// before each Adam step. Pretraining happens once, after the first fill of the buffer: in the
// authors' code a later phase loads the weights and optimisers and goes straight on, so the
// reset variant's refill is followed by the usual update every `train_every` decisions.
//
// Configurations: DreamerV2PaperConfig with dreamerv2_paper_params(replay) is the paper's (its
// DreamerV2 settings for the reacher); DreamerV2CpuConfig with dreamerv2_cpu_params(replay) the
// default that fits a CPU (see dreamerv2_cpu_params).

/// DreamerV2's sizes for images (its `dmc_vision` settings, which the paper used): h 200,
/// 32 x 32 classes, hidden 200, CNN depth 48 (embedding 32 x 48), heads of 4 x 400, ELU.
struct DreamerV2PaperConfig : RssmDefaults {
  static constexpr int deterministic = 200, stochastic = 32, classes = 32, hidden = 200, embedding = 1536,
                       head_layers = 4, head_units = 400, cnn_depth = 48;
  static constexpr nn::ActivationKind activation = nn::ActivationKind::elu;
  static constexpr RssmLatent latent = RssmLatent::categorical;
  static constexpr int behaviour_layers = 4, behaviour_units = 400;  ///< actor and critic MLPs
};

struct DreamerV2Params {
  double model_learning_rate = 3e-4;   ///< DreamerV2
  double behaviour_learning_rate = 8e-5;  ///< actor and critic (DreamerV2)
  double adam_epsilon = 1e-5;
  double grad_clip = 100.0;
  double weight_decay = 1e-6;
  double kl_scale = 1.0;      ///< beta (the paper's grid: 0.1, 0.3, 1, 3; DreamerV2's default)
  double free_nats = 1.0;
  double kl_balance = 0.8;
  double actor_entropy = 1e-4;  ///< eta (the paper's grid: 1e-5, 1e-4, 3e-4, 1e-3)
  double discount = 0.99;       ///< gamma (the paper's grid: 0.99, 0.999)
  double lambda = 0.95;
  int horizon = 15;
  int target_every = 100;  ///< updates between copies of the critic into its target
  int batch = 16;
  int length = 50;
  int train_every = 5;      ///< decisions between updates
  int pretrain = 100;       ///< updates after the first fill of the buffer
  int seed_episodes = 50;
  ReplayMode replay = ReplayMode::keep;

  /// The hyperparameters (the replay variant is the experiment's, not one of them).
  static constexpr const char* struct_name = "DreamerV2Params";
  template <class F>
  static constexpr void fields(F&& f) {
    using P = DreamerV2Params;
    f(field("model_learning_rate", &P::model_learning_rate, {0, 1e6, true}, "the world model's Adam step size"));
    f(field("behaviour_learning_rate", &P::behaviour_learning_rate, {0, 1e6, true}, "the actor's and critic's Adam step size"));
    f(field("adam_epsilon", &P::adam_epsilon, {0, 1, true}, "Adam's epsilon"));
    f(field("grad_clip", &P::grad_clip, {0, 1e12, true}, "gradient-norm clipping"));
    f(field("weight_decay", &P::weight_decay, {0, 1}, "decoupled weight decay per step"));
    f(field("kl_scale", &P::kl_scale, {0, 1000}, "KL weight beta"));
    f(field("free_nats", &P::free_nats, {0, 1000}, "the KL's floor (after the mean)"));
    f(field("kl_balance", &P::kl_balance, {0, 1}, "KL balancing: the prior's share"));
    f(field("actor_entropy", &P::actor_entropy, {0, 100}, "the actor's entropy weight eta"));
    f(field("discount", &P::discount, {0, 1}, "the discount gamma of imagined returns"));
    f(field("lambda", &P::lambda, {0, 1}, "lambda of the lambda-returns"));
    f(field("horizon", &P::horizon, {2, 10000}, "imagination horizon"));
    f(field("target_every", &P::target_every, {1, 1e6}, "updates between copies of the critic into its target"));
    f(field("batch", &P::batch, {1, 10000}, "sequences per update"));
    f(field("length", &P::length, {1, 10000}, "steps per sequence"));
    f(field("train_every", &P::train_every, {1, 100000}, "decisions between updates"));
    f(field("pretrain", &P::pretrain, {0, 1e6}, "updates after the first fill of the buffer"));
    f(field("seed_episodes", &P::seed_episodes, {1, 100000}, "random episodes that seed (with the reset, refill) the buffer"));
  }
  void validate() const { validate_fields(*this); }
};

/// DreamerV2 as the paper ran it (Appendix B) for replay variant `replay`: each variant's curve
/// in Figure 3b is its own best setting of the grid, with the buffer reset KL scale 0.1, eta 1e-4
/// and gamma 0.99, and without it KL scale 1, eta 3e-4 and gamma 0.99; the other defaults are
/// DreamerV2's own.
inline DreamerV2Params dreamerv2_paper_params(ReplayMode replay) {
  DreamerV2Params p;
  p.replay = replay;
  p.kl_scale = replay == ReplayMode::reset ? 0.1 : 1.0;
  p.actor_entropy = replay == ReplayMode::reset ? 1e-4 : 3e-4;
  p.discount = 0.99;
  return p;
}

/// The CPU configuration's networks: state observations, h 64, 8 x 8 classes, hidden 64,
/// embedding 64, heads, actor and critic of 2 x 64, ELU.
struct DreamerV2CpuConfig : RssmDefaults {
  static constexpr int deterministic = 64, stochastic = 8, classes = 8, hidden = 64, embedding = 64, head_layers = 2,
                       head_units = 64;
  static constexpr nn::ActivationKind activation = nn::ActivationKind::elu;
  static constexpr RssmLatent latent = RssmLatent::categorical;
  static constexpr int behaviour_layers = 2, behaviour_units = 64;
};

/// The CPU configuration (the `loca` driver's default) for replay variant `replay`, chosen by
/// measurement on a 2-core AMD EPYC (Zen 5): the paper's setting for the variant
/// (dreamerv2_paper_params) with sequences of 16 x 16 steps, so 256 imagination starts per
/// update instead of 800. An update's cost is mostly imagination (its
/// tape touches some 200 MB at 256 columns); timed beside another job on the second core, an
/// update took 166 ms at 16 x 50 and 42 ms at 16 x 16 with these networks (60 and 16 ms with
/// h 32 and 4 x 4 classes). At 16 x 16 one run of phase 1 alone (100,000 decisions, seed 1)
/// reached 0.37, 0.55, 0.98, 0.57, 0.70, 0.88, 0.87, 0.97 of the reacher oracle at 30,000 ..
/// 100,000 decisions, hence dreamerv2_cpu_schedule's phase 1 of 150,000. Measured then with KL
/// scale 1 and eta 1e-4 for both variants (5 runs ended phase 1 at 0.96-0.99 of the oracle);
/// with each variant's own setting, as here, the keep runs end it at 0.99 and the reset runs at
/// 0.88 (README).
inline DreamerV2Params dreamerv2_cpu_params(ReplayMode replay) {
  DreamerV2Params p = dreamerv2_paper_params(replay);
  p.batch = 16;
  p.length = 16;
  return p;
}

/// The pixel configuration's networks: DreamerV2CpuConfig's with PlaNetPixelConfig's image
/// coders (64 x 64 x 3 pixels, depth 8, embedding 256); run it with dreamerv2_cpu_params(replay)
/// and dreamerv2_pixel_schedule().
struct DreamerV2PixelConfig : DreamerV2CpuConfig {
  static constexpr int cnn_depth = 8, embedding = 32 * cnn_depth;
};

/// The paper's DreamerV2 schedule (Appendix B, Table B.1) in decisions: 1e6, 5e5 and 1e6
/// environment steps at an action repeat of 2, 5 evaluation episodes every 5e4 environment steps,
/// and before training.
inline Schedule dreamerv2_schedule() {
  Schedule s;
  s.phases = loca_phases(500000, 250000, 500000);
  s.eval_interval = 25000;
  s.eval_episodes = 5;
  s.top_terminal_episodes = 0;
  return s;
}

/// The CPU configuration's DreamerV2 schedule, in decisions: phases of 150,000, 75,000 and
/// 150,000 (the paper's proportions, 2 : 1 : 2; see dreamerv2_cpu_params for phase 1),
/// evaluations every 5,000 decisions.
inline Schedule dreamerv2_cpu_schedule() {
  Schedule s = dreamerv2_schedule();
  s.phases = loca_phases(150000, 75000, 150000);
  s.eval_interval = 5000;
  return s;
}

/// DreamerV2PixelConfig's schedule: dreamerv2_cpu_schedule's with phases of 250,000, 125,000
/// and 250,000 decisions (the same 2 : 1 : 2). Measured from pixels (kept buffer, seed 1): with
/// phase 1 of 150,000, two runs first reached 0.5 of the reacher oracle at 65,000 and 105,000
/// decisions (from state observations: 30,000-50,000) and ended phase 1 at 0.87 and 0.65; the
/// same runs, lengthened to 250,000, ended it at 0.85 and 0.97 (0.91 on average). Chosen before
/// the image coders of depth 16, which double the cost of an update.
inline Schedule dreamerv2_pixel_schedule() {
  Schedule s = dreamerv2_cpu_schedule();
  s.phases = loca_phases(250000, 125000, 250000);
  return s;
}

/// lambda-returns (DreamerV2): rewards r_0 .. r_{n-1} and values v_0 .. v_n (1 x N nodes each)
/// give R_0 .. R_{n-1}, R_{n-1} = r_{n-1} + gamma v_n and
/// R_k = r_k + gamma ((1 - lambda) v_{k+1} + lambda R_{k+1}).
template <class S>
std::vector<nn::Var> lambda_returns(nn::Tape<S>& t, const std::vector<nn::Var>& rewards,
                                    const std::vector<nn::Var>& values, double gamma, double lambda) {
  detail::require(!rewards.empty() && values.size() == rewards.size() + 1,
                  "loca::lambda_returns: give n rewards and n + 1 values");
  const std::size_t n = rewards.size();
  std::vector<nn::Var> R(n);
  nn::Var next = values[n];
  for (std::size_t k = n; k-- > 0;) {
    // (1 - lambda) v_{k+1} + lambda R_{k+1}, with R_n = v_n
    const nn::Var mix = k + 1 == n ? next : t.add(t.scale(values[k + 1], static_cast<S>(1.0 - lambda)),
                                                  t.scale(next, static_cast<S>(lambda)));
    R[k] = t.add(rewards[k], t.scale(mix, static_cast<S>(gamma)));
    next = R[k];
  }
  return R;
}


template <class Config, class Env>
class DreamerV2 {
  static constexpr bool pixels = Env::pixels;
  static_assert(Config::latent == RssmLatent::categorical,
                "loca::DreamerV2: the world model's latent must be RssmLatent::categorical");
  static_assert(!pixels || Env::image_size == 64, "loca::DreamerV2: pixel observations must be 64 x 64");
  static_assert(Config::actions == 2, "loca::DreamerV2: ReacherLoCA has two actions; set Config::actions = 2");
  static_assert(Config::behaviour_layers >= 1 && Config::behaviour_units >= 1,
                "loca::DreamerV2: Config::behaviour_layers and behaviour_units must be positive");

 public:
  using S = typename Config::Scalar;
  using Coding = detail::ReacherCoding<S, Env>;
  static constexpr int A = Config::actions, inputs = Coding::inputs;
  using Model = Rssm<Config, inputs, pixels ? 64 : 0>;
  static constexpr int F = Model::H + Model::Z;  ///< the feature [h; z]
  using Observation = typename Env::Observation;
  using Stored = typename Coding::Stored;
  using Replay = EpisodeReplay<Stored, A>;
  using Action = typename Env::Action;
  using Vec = nn::Vector<S>;
  using Mat = nn::Matrix<S>;

  DreamerV2(Rng init, DreamerV2Params params = {}) : p_(params), model_((params.validate(), init)) {
    std::vector<int> sizes{F};
    sizes.insert(sizes.end(), Config::behaviour_layers, Config::behaviour_units);
    std::vector<int> actor_sizes = sizes, critic_sizes = sizes;
    actor_sizes.push_back(2 * A);
    critic_sizes.push_back(1);
    actor_ = nn::DenseStack<S>(actor_store_, "actor", actor_sizes, Config::activation, init);
    critic_ = nn::DenseStack<S>(critic_store_, "critic", critic_sizes, Config::activation, init);
    target_store_ = critic_store_;
    const auto adam = [&](const nn::Parameters<S>& store, double lr) {
      nn::AdamParams ap;
      ap.lr = lr;
      ap.eps = p_.adam_epsilon;
      return nn::Adam<S>(store.parameters().size(), ap);
    };
    model_adam_ = adam(model_.parameters(), p_.model_learning_rate);
    actor_adam_ = adam(actor_store_, p_.behaviour_learning_rate);
    critic_adam_ = adam(critic_store_, p_.behaviour_learning_rate);
    random_left_ = p_.seed_episodes;
  }

  static void features(const Observation& o, Eigen::Ref<Vec> x) { Coding::features(o, x); }

  // -- the Agent interface ------------------------------------------------------------------
  void begin_episode(const Observation& o, Rng&) {
    current_ = opened(o);
    belief_.reset();
  }
  Action act(const Observation& o, Rng& rng) {
    Action a;
    if (random_left_ > 0) {
      for (int i = 0; i < A; ++i) a(i) = rng.uniform(-1.0, 1.0);
    } else {
      a = decide(model_, actor_, actor_store_, act_tape_, x_, belief_, o, true, rng);
    }
    for (int i = 0; i < A; ++i) belief_.previous(i) = static_cast<S>(a(i));
    return a;
  }
  void observe(const Transition<Observation, Action>& t, Rng& rng) {
    record(current_, t.action, t.reward, t.next_observation);
    const bool end = t.terminated || t.truncated;
    if (random_left_ == 0 && ++since_update_ == p_.train_every) {
      since_update_ = 0;
      train(1, rng);
    }
    if (!end) return;
    replay_.episodes.push_back(std::move(current_));
    current_ = {};
    if (random_left_ > 0 && --random_left_ == 0) {
      since_update_ = 0;
      if (updates_ == 0) train(p_.pretrain, rng);  // the first fill only
    }
  }
  /// Called by the protocol when phase `phase` (1-based) begins.
  void begin_phase(int phase, Rng&) {
    if (!phase_start_changes_nothing(phase)) {
      replay_.episodes.clear();
      random_left_ = p_.seed_episodes;
    }
  }
  /// Whether begin_phase(phase) leaves the agent as it was (a kept replay's; Experiment::reschedule).
  bool phase_start_changes_nothing(int phase) const { return phase <= 1 || p_.replay != ReplayMode::reset; }

  /// Sets the actor's entropy weight eta from the next update on (an intervention: a run that goes
  /// on with another eta); the range of DreamerV2Params::actor_entropy.
  void set_actor_entropy(double eta) {
    DreamerV2Params p = p_;
    p.actor_entropy = eta;
    p.validate();
    p_ = p;
  }
  /// Adds an episode that another behaviour lived to the replay buffer, stored as the agent
  /// stores its own: observations o_0 .. o_n, and the actions a_0 .. a_{n-1} and rewards
  /// r_0 .. r_{n-1} between them. For interventions (the oracle's episodes in the buffer).
  void remember(const std::vector<Observation>& observations, const std::vector<Action>& actions,
                const std::vector<double>& rewards) {
    detail::require(!actions.empty() && observations.size() == actions.size() + 1 && rewards.size() == actions.size(),
                    "loca::DreamerV2::remember: give n + 1 observations, n actions and n rewards (n >= 1)");
    typename Replay::Episode e = opened(observations[0]);
    for (std::size_t k = 0; k < actions.size(); ++k) record(e, actions[k], rewards[k], observations[k + 1]);
    replay_.episodes.push_back(std::move(e));
  }

 private:
  /// A stored episode begun at o: its observation, with a zero action and reward before it.
  static typename Replay::Episode opened(const Observation& o) {
    typename Replay::Episode e;
    e.observations.push_back(Coding::store(o));
    e.actions.insert(e.actions.end(), A, 0.0f);
    e.rewards.push_back(0.0f);
    return e;
  }
  /// Appends a step to a stored episode: the action taken, its reward and the next observation.
  static void record(typename Replay::Episode& e, const Action& a, double reward, const Observation& next) {
    for (int i = 0; i < A; ++i) e.actions.push_back(static_cast<float>(a(i)));
    e.rewards.push_back(static_cast<float>(reward));
    e.observations.push_back(Coding::store(next));
  }

  /// What acting carries through an episode.
  struct Belief {
    Vec h, z, previous;  ///< the latent state and the last action
    void reset() {
      h.setZero(Model::H);
      z.setZero(Model::Z);
      previous.setZero(A);
    }
    template <class Ar>
    void io(Ar& ar) {
      ar(h, z, previous);
    }
  };

 public:
  /// The frozen actor: its own belief, the agent's model and actor read only; acts with tanh
  /// of the actor's mean.
  class Policy {
   public:
    explicit Policy(const DreamerV2& agent)
        : model_(agent.model_), actor_(agent.actor_), actor_store_(agent.actor_store_) {}
    void begin_episode(const Observation&, Rng&) { belief_.reset(); }
    Action operator()(const Observation& o, Rng& rng) {
      const Action a = decide(model_, actor_, actor_store_, tape_, x_, belief_, o, false, rng);
      for (int i = 0; i < A; ++i) belief_.previous(i) = static_cast<S>(a(i));
      return a;
    }

   private:
    Model model_;  // copies: the tape records on non-const modules
    nn::DenseStack<S> actor_;
    nn::Parameters<S> actor_store_;
    nn::Tape<S> tape_;
    Vec x_;
    Belief belief_;
  };
  Policy evaluation_policy() const { return Policy(*this); }

  // -- training -----------------------------------------------------------------------------
  struct UpdateStats {
    double total = 0, observation = 0, reward = 0, kl = 0, model_grad_norm = 0;
    double actor = 0, critic = 0, entropy = 0, imagined_return = 0;
  };
  /// `n` updates (world model, then actor and critic) on batches from the buffer. A non-finite
  /// loss, gradient or parameter throws loca::Error naming the update and the loss term.
  UpdateStats train(int n, Rng& rng) {
    UpdateStats last;
    if (n <= 0) return last;
    detail::eligible_episodes(replay_, p_.length, eligible_, "DreamerV2", "DreamerV2Params::length");
    for (int i = 0; i < n; ++i) last = update(rng);
    return last;
  }

  const Replay& replay() const { return replay_; }
  const Model& model() const { return model_; }
  Model& model() { return model_; }
  const DreamerV2Params& params() const { return p_; }
  std::int64_t updates() const { return updates_; }
  int random_episodes_left() const { return random_left_; }
  /// The reward model at the belief of an episode's first step in observation o (a decision's
  /// reward); for heatmaps.
  double predicted_reward(const Observation& o) {
    Vec x(inputs);
    Coding::features(o, x);
    const auto [h, z] = model_.first_belief_mean(act_tape_, x);
    return static_cast<double>(model_.reward_at(act_tape_, h, z));
  }
  /// What the behaviour makes of belief (h, z): the critic's value and the actor's pre-tanh mean
  /// and standard deviation (the policy acts with tanh of the mean, or of a sample); for probes.
  struct BehaviourAt {
    double value = 0;
    Eigen::Matrix<double, A, 1> mean, sd;
  };
  BehaviourAt behaviour_at(const Vec& h, const Vec& z) {
    act_tape_.clear();
    Mat f(F, 1);
    f << h, z;
    const nn::Var feature = act_tape_.constant(f);
    const auto [mean, sd] = actor_distribution(act_tape_, actor_, actor_store_, feature);
    BehaviourAt out;
    out.value = static_cast<double>(act_tape_.value(critic_(act_tape_, critic_store_, feature))(0, 0));
    out.mean = act_tape_.value(mean).col(0).template cast<double>();
    out.sd = act_tape_.value(sd).col(0).template cast<double>();
    return out;
  }
  /// The actor's pre-tanh mean and standard deviation at features [h; z] (F x N) on `t`.
  static std::pair<nn::Var, nn::Var> actor_distribution(nn::Tape<S>& t, const nn::DenseStack<S>& actor,
                                                        nn::Parameters<S>& store, nn::Var feature) {
    const nn::Var out = actor(t, store, feature);
    const nn::Var mean = t.scale(t.tanh(t.scale(t.slice_rows(out, 0, A), S(0.2))), S(5));
    const nn::Var sd = t.add_scalar(t.scale(t.sigmoid(t.scale(t.slice_rows(out, A, A), S(0.5))), S(2)), S(0.1));
    return {mean, sd};
  }

  /// The behaviour losses from starts (h0: H x N, z0: Z x N), recorded on `t` (the actor's
  /// on the model's, actor's and target critic's modules; the critic's on the critic's):
  /// the quantities of steps 2-5 above. The actor's inputs are the imagined features with their
  /// gradient stopped; `record` receives their values, and `fixed` replaces them by given
  /// values (the stop made explicit, so that finite differences can check the gradient).
  struct BehaviourTerms {
    nn::Var actor, critic;                    ///< 1 x 1
    double entropy = 0, imagined_return = 0;  ///< mean entropy estimate and mean R_0
    /// 1 x N nodes per step: r_0..r_{H-1}, target values v_0..v_H, entropy estimates
    /// e_0..e_{H-1}, returns R_0..R_{H-1} and the critic's values at steps 0..H-1.
    std::vector<nn::Var> rewards, values, entropies, returns, critic_values;
  };
  BehaviourTerms behaviour_loss(nn::Tape<S>& t, const Mat& h0, const Mat& z0, Rng& rng,
                                std::vector<Mat>* record = nullptr, const std::vector<Mat>* fixed = nullptr) {
    const int Hz = p_.horizon;
    const Eigen::Index N = h0.cols();
    std::vector<nn::Var> feats, rewards, values, entropies;
    nn::Var h = t.constant(h0), z = t.constant(z0);
    feats.push_back(t.concat_rows(h, z));
    constexpr double half_log_2pi = 0.91893853320467274178;
    for (int k = 0; k < Hz; ++k) {
      if (record) record->push_back(t.value(feats.back()));
      const nn::Var in = fixed ? t.constant((*fixed)[static_cast<std::size_t>(k)]) : t.stop_gradient(feats.back());
      const auto [mean, sd] = actor_distribution(t, actor_, actor_store_, in);
      const nn::Var u = t.sample_gaussian(mean, sd, rng);
      const nn::Var a = t.tanh(u);
      // -log p(a) = sum_i log s_i + eps_i^2 / 2 + log(2 pi) / 2 + log(1 - tanh(u_i)^2), with
      // log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u)); eps = (u - mean) / s is constant.
      const auto eps = ((t.value(u) - t.value(mean)).array() / t.value(sd).array()).matrix();
      const Mat c = (S(0.5) * eps.array().square() + static_cast<S>(half_log_2pi + 2 * std::log(2.0))).matrix();
      const nn::Var log_jac = t.scale(t.add(u, t.softplus(t.scale(u, S(-2)))), S(-2));
      entropies.push_back(t.sum_features(t.add(t.add(t.log(sd), log_jac), t.constant(c))));
      h = model_.transition(t, h, z, a);
      z = model_.sample(t, model_.prior_stats(t, h), rng);
      feats.push_back(t.concat_rows(h, z));
    }
    for (int k = 0; k <= Hz; ++k) {
      if (k < Hz) rewards.push_back(model_.predict_reward(t, feats[static_cast<std::size_t>(k)]));
      values.push_back(critic_(t, target_store_, feats[static_cast<std::size_t>(k)]));
    }
    const std::vector<nn::Var> R = lambda_returns(t, rewards, values, p_.discount, p_.lambda);
    BehaviourTerms out;
    nn::Var objective{};
    double w = 1.0, entropy = 0.0;
    const S eta = static_cast<S>(p_.actor_entropy);
    for (int k = 0; k + 1 < Hz; ++k) {
      const nn::Var term = t.scale(t.sum(t.add(R[static_cast<std::size_t>(k) + 1], t.scale(entropies[static_cast<std::size_t>(k)], eta))),
                                   static_cast<S>(w));
      objective = k == 0 ? term : t.add(objective, term);
      entropy += static_cast<double>(t.value(entropies[static_cast<std::size_t>(k)]).mean());
      w *= p_.discount;
    }
    out.actor = t.scale(objective, static_cast<S>(-1.0 / (static_cast<double>(Hz - 1) * static_cast<double>(N))));
    out.entropy = entropy / (Hz - 1);
    out.imagined_return = static_cast<double>(t.value(R[0]).mean());
    // The critic on the stopped features, against the stopped returns.
    nn::Var critic{};
    w = 1.0;
    for (int k = 0; k < Hz; ++k) {
      const nn::Var v = critic_(t, critic_store_, t.stop_gradient(feats[static_cast<std::size_t>(k)]));
      out.critic_values.push_back(v);
      const nn::Var term = t.scale(t.sum(t.squared_error(v, t.stop_gradient(R[static_cast<std::size_t>(k)]))), static_cast<S>(w));
      critic = k == 0 ? term : t.add(critic, term);
      w *= p_.discount;
    }
    out.critic = t.scale(critic, static_cast<S>(1.0 / (static_cast<double>(Hz) * static_cast<double>(N))));
    out.rewards = std::move(rewards);
    out.values = std::move(values);
    out.entropies = std::move(entropies);
    out.returns = R;
    return out;
  }

  const nn::DenseStack<S>& actor() const { return actor_; }
  nn::Parameters<S>& actor_parameters() { return actor_store_; }
  nn::Parameters<S>& critic_parameters() { return critic_store_; }
  nn::Parameters<S>& target_critic_parameters() { return target_store_; }

  template <class Ar>
  void io(Ar& ar) {
    ar(model_, actor_store_, critic_store_, target_store_, model_adam_, actor_adam_, critic_adam_, replay_, current_,
       random_left_, updates_, since_update_, belief_);
  }

 private:
  /// One action from observation o: the belief updated, then the actor at [h; z]: a sample
  /// (training) or tanh of its mean (evaluation).
  static Action decide(Model& model, const nn::DenseStack<S>& actor, nn::Parameters<S>& store, nn::Tape<S>& tape,
                       Vec& x, Belief& b, const Observation& o, bool sample, Rng& rng) {
    x.resize(inputs);
    Coding::features(o, x);
    model.update_belief(tape, b.h, b.z, b.previous, x, rng);
    tape.clear();
    Mat f(F, 1);
    f << b.h, b.z;
    const auto [mean, sd] = actor_distribution(tape, actor, store, tape.constant(f));
    Action a;
    for (int i = 0; i < A; ++i) {
      const double m = static_cast<double>(tape.value(mean)(i, 0)), s = static_cast<double>(tape.value(sd)(i, 0));
      a(i) = std::tanh(sample ? m + s * rng.normal() : m);
    }
    return a;
  }

  /// Adam on `store` with DreamerV2's clipping and decoupled weight decay; the gradient norm.
  double step(nn::Parameters<S>& store, nn::Adam<S>& adam) {
    const double norm = nn::clip_grad_norm(p_.grad_clip, store);
    if (!std::isfinite(norm)) return norm;
    if (p_.weight_decay > 0) store.parameters() *= static_cast<S>(1.0 - p_.weight_decay);
    adam.step(store);
    return norm;
  }

  UpdateStats update(Rng& rng) {
    detail::sample_sequences<Coding>(replay_, eligible_, p_.batch, p_.length, A, batch_, rng);
    ++updates_;
    UpdateStats st;
    const auto fail = [&](const std::string& what) {
      throw Error("DreamerV2: non-finite " + what + " at update " + std::to_string(updates_) + " (loss: observation " +
                  detail::shortest(st.observation) + ", reward " + detail::shortest(st.reward) + ", KL " +
                  detail::shortest(st.kl) + ", actor " + detail::shortest(st.actor) + ", critic " +
                  detail::shortest(st.critic) + ")");
    };
    // 1. The world model.
    tape_.clear();
    typename Model::LossTerms terms;
    try {
      terms = model_.loss(tape_, batch_, {p_.kl_scale, p_.free_nats, p_.kl_balance}, rng);
    } catch (const Error& e) {
      tape_.clear();
      throw Error("DreamerV2: non-finite values in the world model at update " + std::to_string(updates_) + " (" +
                  e.what() + ")");
    }
    st.total = static_cast<double>(tape_.value(terms.total)(0, 0));
    st.observation = static_cast<double>(tape_.value(terms.observation)(0, 0));
    st.reward = static_cast<double>(tape_.value(terms.reward)(0, 0));
    st.kl = static_cast<double>(tape_.value(terms.kl)(0, 0));
    if (!std::isfinite(st.observation)) fail("observation loss");
    if (!std::isfinite(st.reward)) fail("reward loss");
    if (!std::isfinite(st.kl)) fail("KL loss");
    const Eigen::Index N = Eigen::Index(p_.batch) * p_.length;
    starts_h_.resize(Model::H, N);
    starts_z_.resize(Model::Z, N);
    for (int s = 0; s < p_.length; ++s) {
      starts_h_.middleCols(Eigen::Index(s) * p_.batch, p_.batch) = tape_.value(terms.h[static_cast<std::size_t>(s)]);
      starts_z_.middleCols(Eigen::Index(s) * p_.batch, p_.batch) = tape_.value(terms.z[static_cast<std::size_t>(s)]);
    }
    model_.parameters().zero_grad();
    tape_.backward(terms.total);
    st.model_grad_norm = step(model_.parameters(), model_adam_);
    if (!std::isfinite(st.model_grad_norm)) fail("world-model gradient");
    if (!model_.parameters().parameters().allFinite()) fail("world-model parameter");
    // 2-5. Behaviour. The target critic is copied before updates 1, 1 + k, ... (DreamerV2 copies
    // after them, so its first update uses an independently initialised target).
    if ((updates_ - 1) % p_.target_every == 0) target_store_.parameters() = critic_store_.parameters();
    behaviour_tape_.clear();
    BehaviourTerms b;
    try {
      b = behaviour_loss(behaviour_tape_, starts_h_, starts_z_, rng);
    } catch (const Error& e) {
      behaviour_tape_.clear();
      throw Error("DreamerV2: non-finite values in imagination at update " + std::to_string(updates_) + " (" + e.what() +
                  ")");
    }
    st.actor = static_cast<double>(behaviour_tape_.value(b.actor)(0, 0));
    st.critic = static_cast<double>(behaviour_tape_.value(b.critic)(0, 0));
    st.entropy = b.entropy;
    st.imagined_return = b.imagined_return;
    if (!std::isfinite(st.actor)) fail("actor loss");
    if (!std::isfinite(st.critic)) fail("critic loss");
    actor_store_.zero_grad();
    critic_store_.zero_grad();
    behaviour_tape_.backward(b.actor);  // also into the model's and the target's gradients, never used
    target_store_.zero_grad();
    behaviour_tape_.backward(b.critic);  // reaches only the critic (its inputs and targets are stopped)
    if (!std::isfinite(step(actor_store_, actor_adam_))) fail("actor gradient");
    if (!std::isfinite(step(critic_store_, critic_adam_))) fail("critic gradient");
    if (!actor_store_.parameters().allFinite()) fail("actor parameter");
    if (!critic_store_.parameters().allFinite()) fail("critic parameter");
    return st;
  }

  DreamerV2Params p_;
  Model model_;
  nn::Parameters<S> actor_store_, critic_store_, target_store_;
  nn::DenseStack<S> actor_, critic_;
  nn::Adam<S> model_adam_, actor_adam_, critic_adam_;
  // One tape per kind of work, so that each keeps its nodes' shapes and stops allocating: the
  // world model's, the behaviour's and acting's (from pixels a world-model node holds B x L
  // frames; recorded over acting's one-column nodes it would be reallocated every update).
  nn::Tape<S> tape_, behaviour_tape_, act_tape_;
  Replay replay_;
  typename Replay::Episode current_;
  Belief belief_;
  int random_left_ = 0;
  int since_update_ = 0;  // decisions since the last update
  std::int64_t updates_ = 0;
  SequenceBatch<S> batch_;
  std::vector<std::size_t> eligible_;
  Mat starts_h_, starts_z_;
  Vec x_;
};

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
// 0.1.0  the LoCA protocol, GridWorldLoCA, the tabular methods, CSV/JSON/SVG output;
//        MountainCarLoCA with its DP optimum, tile coding, linear Sarsa(lambda), linear Dyna and
//        adaptive linear Dyna; ReacherLoCA's physics, rasteriser and oracle; the neural core
//        (Mlp, Adam, tape) and nonlinear Dyna Q; sweeps, resume and aggregation
