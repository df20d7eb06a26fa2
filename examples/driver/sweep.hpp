// sweep.hpp - the `loca` driver's sweeps at the paper's scale: hyperparameter grids, stable run
// ids, per-run result files and records (read back by aggregate.hpp). Part of the driver, not of
// the library.
#ifndef LOCA_DRIVER_SWEEP_HPP
#define LOCA_DRIVER_SWEEP_HPP

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "files.hpp"
#include "json.hpp"
#include "reacher_study.hpp"
#include "studies.hpp"

namespace driver {

// == driver::sweep ============================================================================
//
// Sweeps at the paper's scale, of MountainCarLoCA's methods (`loca mountaincar --sweep`) or of
// the two replay variants of PlaNet or DreamerV2 on ReacherLoCA (`loca reacher --method
// planet|dreamerv2 --sweep`); one sweep holds the methods of one study. A sweep is a list of
// grids, one per method block; a grid is the Cartesian product of its axes (the last axis varies
// fastest); an axis lists alternatives of one parameter, or of several parameters that vary
// together ("tilings/tiles = 3/18, 5/14"). Every (setting, run) pair has a stable id:
//     id = setting * runs + run,  settings numbered block after block in file order.
// Run r of every setting uses the streams of (seed, r), as `loca mountaincar` does, so a sweep's
// run of a setting is the same run as the study's. Parameters a block does not name keep the
// paper's best value for the method and stochasticity (ReacherLoCA: the replay variant's value
// in the study with the same flags).
//
// Sweep files (text; '#' starts a comment; blank lines are ignored):
//     runs = 10                       # optional, default 10; before the first block
//     [adaptive-linear-dyna]          # a block: the method
//     stochasticity = 0, 0.3, 0.5
//     tilings/tiles = 3/18, 5/14, 10/10
//     alpha = 0.001, 0.005, 0.01, 0.05, 0.1
// Parameters: stochasticity, tilings, tiles, alpha, beta, epsilon, lambda, trace, buffer (which
// apply depends on the method); for planet-keep and planet-reset, kl_scale and learning_rate; for
// dreamerv2-keep and dreamerv2-reset, kl_scale, actor_entropy and discount (the rest is the run's
// configuration, `--config` and the agent flags). Errors name the file, line and parameter.
//
// Each run writes, under the output folder, `<method>/p<p>/<setting key>/run<r>.csv` (ReacherLoCA:
// `<method>/<setting key>/run<r>.csv`; the learning curve, CSV as the study's --csv) and then
// `run<r>.json` (settings, seed, id, version, wall time); both go through a temporary file and a
// rename, and a run counts as done when its JSON exists. With checkpoints, `run<r>.state` holds the whole experiment state.

struct SweepAxis {
  std::vector<std::string> names;
  std::vector<std::vector<std::string>> alternatives;  ///< each has one value per name
  int line = 0;
};
struct SweepBlock {
  std::string method;
  std::vector<SweepAxis> axes;
  int runs = 0;                     ///< runs per setting (the sweep's `runs` unless set in the block)
  std::int64_t steps_per_phase = 0; ///< 0: the method's default schedule
  std::size_t settings() const {
    std::size_t n = 1;
    for (const auto& a : axes) n *= a.alternatives.size();
    return n;
  }
};

/// A ReacherLoCA sweep run's configuration and parameters: a sweep sets the agent's swept
/// parameters (reacher_swept_parameters), the run options (`--config` and the agent flags) the
/// rest. Only the parameters of the point's agent are used.
struct ReacherSweepSettings {
  DeepConfig config = DeepConfig::cpu;
  PlaNetParams planet = planet_cpu_params(ReplayMode::keep);         ///< replay is the method's
  DreamerV2Params dreamer = dreamerv2_cpu_params(ReplayMode::keep);  ///< replay is the method's
};

// What a sweep needs of a ReacherLoCA agent, one description per agent: the method names of its
// replay variants, the parameters a grid may set, and every other field a run records.

/// Every ReacherLoCA sweep method with its agent and replay variant: "planet-keep", ...,
/// "dreamerv2-reset".
inline const std::vector<std::pair<std::string, std::pair<DeepMethod, ReplayMode>>>& reacher_sweep_methods() {
  static const auto methods = [] {
    std::vector<std::pair<std::string, std::pair<DeepMethod, ReplayMode>>> v;
    for (const DeepMethod d : {DeepMethod::planet, DeepMethod::dreamerv2})
      for (const ReplayMode r : {ReplayMode::keep, ReplayMode::reset}) v.push_back({reacher_method_name(d, r), {d, r}});
    return v;
  }();
  return methods;
}
/// The agent and replay variant of ReacherLoCA sweep method `m`; nullopt for any other name.
inline std::optional<std::pair<DeepMethod, ReplayMode>> reacher_sweep_method(const std::string& m) {
  for (const auto& [name, agent_replay] : reacher_sweep_methods())
    if (m == name) return agent_replay;
  return std::nullopt;
}
inline bool is_reacher_method(const std::string& m) { return reacher_sweep_method(m).has_value(); }
/// The parameters a sweep of `agent` may set (Appendix B's grids).
inline const std::vector<std::string>& reacher_swept_parameters(DeepMethod agent) {
  static const std::vector<std::string> planet{"kl_scale", "learning_rate"};
  static const std::vector<std::string> dreamer{"kl_scale", "actor_entropy", "discount"};
  return agent == DeepMethod::dreamerv2 ? dreamer : planet;
}
/// The field of swept parameter `name` (one of reacher_swept_parameters(agent)); Settings is
/// ReacherSweepSettings, const or not.
template <class Settings>
auto& reacher_swept_field(Settings& s, DeepMethod agent, const std::string& name) {
  using D = std::conditional_t<std::is_const_v<Settings>, const double, double>;
  D* found = nullptr;
  const auto find = [&](auto& q) {
    hyperparameters(q, [&](const char* n, auto& v) {
      if constexpr (std::is_same_v<std::remove_cvref_t<decltype(v)>, double>)
        if (n == name) found = &v;
    });
  };
  const auto& swept = reacher_swept_parameters(agent);
  if (std::find(swept.begin(), swept.end(), name) != swept.end()) {
    if (agent == DeepMethod::dreamerv2) find(s.dreamer);
    else find(s.planet);
  }
  if (!found) throw Error("sweep: '" + name + "' is not a swept parameter of " + to_string(agent));
  return *found;
}
/// Calls f(name, field) for every field of `agent`'s parameters that a run records but the
/// sweep does not set (f takes double&, int& or bool&).
template <class Settings, class F>
void reacher_fixed_fields(Settings& s, DeepMethod agent, F&& f) {
  const auto& swept = reacher_swept_parameters(agent);
  const auto fixed = [&](const char* name, auto& v) {
    if (std::find(swept.begin(), swept.end(), name) == swept.end()) f(name, v);
  };
  if (agent == DeepMethod::planet) hyperparameters(s.planet, fixed);
  else hyperparameters(s.dreamer, fixed);
}
inline void reacher_validate(const ReacherSweepSettings& s, DeepMethod agent) {
  if (agent == DeepMethod::dreamerv2) s.dreamer.validate();
  else s.planet.validate();
}
/// The agent of a ReacherLoCA sweep method (its name checked by is_reacher_method).
inline DeepMethod reacher_agent(const std::string& m) { return reacher_sweep_method(m).value().first; }

/// One (setting, run) pair of a sweep.
struct SweepPoint {
  std::size_t id = 0, setting = 0;
  int run = 0;
  int runs = 0;  ///< runs per setting of the point's block
  std::string method;
  double stochasticity = 0.0;
  LinearMethod settings;                                   ///< the linear methods
  NonlinearDynaParams nonlinear;                           ///< nonlinear-dyna-q
  ReacherSweepSettings reacher;                            ///< ReacherLoCA's methods
  std::int64_t steps_per_phase = 0;                        ///< the block's schedule (0: the method's default)
  std::vector<std::pair<std::string, std::string>> swept;  ///< the values the grid chose
  std::string key() const;                                 ///< the folder of the setting
};

struct Sweep {
  std::string name = "sweep";
  int runs = 10;
  std::vector<SweepBlock> blocks;
  std::size_t settings() const {
    std::size_t n = 0;
    for (const auto& b : blocks) n += b.settings();
    return n;
  }
  std::size_t count() const {
    std::size_t n = 0;
    for (const auto& b : blocks) n += b.settings() * static_cast<std::size_t>(b.runs > 0 ? b.runs : runs);
    return n;
  }
  SweepPoint point(std::size_t id) const;
};

namespace detail {
inline std::string trim(std::string_view s) {
  std::size_t a = 0, b = s.size();
  while (a < b && std::isspace(static_cast<unsigned char>(s[a]))) ++a;
  while (b > a && std::isspace(static_cast<unsigned char>(s[b - 1]))) --b;
  return std::string(s.substr(a, b - a));
}
inline std::vector<std::string> split(std::string_view s, char sep) {
  std::vector<std::string> out;
  std::size_t start = 0;
  for (std::size_t i = 0; i <= s.size(); ++i)
    if (i == s.size() || s[i] == sep) {
      out.push_back(trim(s.substr(start, i - start)));
      start = i + 1;
    }
  return out;
}
/// What a sweep may set for `method`: the stochasticity, a linear method's tile coding, and every
/// field of the method's parameter struct (its fields()).
inline const std::vector<std::string>& sweep_parameters(const std::string& method) {
  if (is_reacher_method(method)) return reacher_swept_parameters(reacher_agent(method));
  static const auto lists = [] {
    std::vector<std::vector<std::string>> out;
    for (const auto& m : mountaincar_all_methods()) {
      std::vector<std::string> names{"stochasticity"};
      if (mountaincar_method(m) != MountainCarMethod::nonlinear_dyna_q) names.insert(names.end(), {"tilings", "tiles"});
      LinearMethod s;
      NonlinearDynaParams n;
      with_method_params(m, s, n, [&](const auto& q) {
        for_each_field(q, [&](const FieldInfo& i, const auto&) { names.emplace_back(i.name); });
      });
      out.push_back(std::move(names));
    }
    return out;
  }();
  return lists[static_cast<std::size_t>(mountaincar_method(method))];
}
/// The fields that name a MountainCarLoCA setting's folder, in order, each with its label in the
/// folder's name (empty: the value alone, for an enumeration); a linear method's folder starts
/// with its tile coding.
inline const std::vector<std::pair<std::string, std::string>>& mountaincar_key_fields(MountainCarMethod m) {
  using L = std::vector<std::pair<std::string, std::string>>;
  static const L sarsa{{"alpha", "alpha"}, {"epsilon", "epsilon"}, {"lambda", "lambda"}, {"trace", ""}};
  static const L dyna{{"alpha", "alpha"}, {"epsilon", "epsilon"}, {"beta", "beta"}};
  static const L adaptive{{"alpha", "alpha"}, {"epsilon", "epsilon"}, {"beta", "beta"}, {"buffer", "buffer"}};
  static const L nonlinear{{"alpha", "alpha"}, {"beta", "beta"}, {"epsilon", "epsilon"}, {"learning_buffer", "learning"},
                           {"planning_buffer", "planning"}, {"sampling", ""}};
  switch (m) {
    case MountainCarMethod::sarsa_lambda: return sarsa;
    case MountainCarMethod::adaptive_linear_dyna: return adaptive;
    case MountainCarMethod::nonlinear_dyna_q: return nonlinear;
    default: return dyna;
  }
}
/// Sets field `name` of q from the text of a sweep file or a record, by the field's type;
/// false when q has no such field. Throws with `where` on a value of the wrong kind.
template <class P>
bool set_field_from_text(P& q, const std::string& where, const std::string& name, const std::string& value);
/// A finite number; its range is checked by the struct that holds the parameter.
inline double parse_sweep_number(const std::string& where, const std::string& name, const std::string& text) {
  double v = 0.0;
  const auto r = std::from_chars(text.data(), text.data() + text.size(), v);
  require(r.ec == std::errc() && r.ptr == text.data() + text.size() && std::isfinite(v),
          where + ": parameter '" + name + "' needs a number, got '" + text + "'");
  return v;
}
/// A whole number in [lo, hi] (a count: runs, steps, a buffer's or a tile coding's size).
inline double parse_sweep_whole(const std::string& where, const std::string& name, const std::string& text, double lo,
                               double hi) {
  const double v = parse_sweep_number(where, name, text);
  require(v == std::floor(v) && v >= lo && v <= hi,
          where + ": parameter '" + name + "' needs a whole number in [" + std::to_string(static_cast<long long>(lo)) + ", " +
              std::to_string(static_cast<long long>(hi)) + "], got '" + text + "'");
  return v;
}
template <class P>
bool set_field_from_text(P& q, const std::string& where, const std::string& name, const std::string& value) {
  bool found = false;
  for_each_field(q, [&](const FieldInfo& i, auto& v) {
    using V = std::decay_t<decltype(v)>;
    if (i.name != name) return;
    found = true;
    const std::string what = where + ": parameter '" + name + "'";
    if constexpr (std::is_same_v<V, bool>) {
      require(value == "true" || value == "false", what + " needs true or false, got '" + value + "'");
      v = value == "true";
    } else if constexpr (NamedEnum<V>) {
      v = parse_name<V>(value, what);
    } else if constexpr (std::is_integral_v<V>) {
      v = static_cast<V>(parse_sweep_whole(where, name, value, std::is_signed_v<V> ? -1e15 : 0, 1e15));
    } else {
      v = parse_sweep_number(where, name, value);
    }
  });
  return found;
}
/// Applies name = value to settings (and p); throws with `where` on a bad value.
inline void apply_sweep_value(const std::string& where, const std::string& method, const std::string& name,
                              const std::string& value, SweepPoint& pt) {
  const auto& allowed = sweep_parameters(method);
  require(std::find(allowed.begin(), allowed.end(), name) != allowed.end(),
          where + ": unknown parameter '" + name + "' for " + method + " (allowed: " + join(allowed, ", ") + ")");
  const std::string what = where + ": parameter '" + name + "'";
  if (is_reacher_method(method)) {
    const DeepMethod agent = reacher_agent(method);
    reacher_swept_field(pt.reacher, agent, name) = parse_sweep_number(where, name, value);
    try {
      reacher_validate(pt.reacher, agent);
    } catch (const Error& e) {
      throw Error(what + ": " + e.what());
    }
    return;
  }
  LinearMethod& s = pt.settings;
  NonlinearDynaParams& n = pt.nonlinear;
  if (name == "stochasticity") pt.stochasticity = parse_sweep_number(where, name, value);
  else if (name == "tilings") s.coding.tilings = static_cast<int>(parse_sweep_whole(where, name, value, 1, 1000));
  else if (name == "tiles") s.coding.tiles = static_cast<int>(parse_sweep_whole(where, name, value, 1, 1000));
  else with_method_params(method, s, n, [&](auto& q) { set_field_from_text(q, where, name, value); });
  // The range is the parameter struct's (and the environment's, for the stochasticity).
  try {
    if (name == "stochasticity") MountainCarLoCA(pt.stochasticity);
    validate_method_settings(method, s, n);
  } catch (const Error& e) {
    throw Error(what + ": " + e.what());
  }
}
}  // namespace detail

inline std::string SweepPoint::key() const {
  std::ostringstream os;
  if (is_reacher_method(method)) {  // "planet-keep/kl_scale1_learning_rate0.001"
    const DeepMethod agent = reacher_agent(method);
    std::string key = method + "/";
    for (const auto& name : reacher_swept_parameters(agent))
      key += (key.back() == '/' ? "" : "_") + name + io::number(reacher_swept_field(reacher, agent, name));
    return key;
  }
  const MountainCarMethod m = mountaincar_method(method);
  std::string key;
  if (m != MountainCarMethod::nonlinear_dyna_q)
    key = "tilings" + std::to_string(settings.coding.tilings) + "_tiles" + std::to_string(settings.coding.tiles);
  with_method_params(method, settings, nonlinear, [&](const auto& q) {
    for (const auto& [name, label] : detail::mountaincar_key_fields(m))
      key += (key.empty() ? "" : "_") + label + params::value_of(q, name);
  });
  return method + "/p" + io::number(stochasticity) + "/" + key;
}

inline SweepPoint Sweep::point(std::size_t id) const {
  detail::require(id < count(), "sweep '" + name + "': id " + std::to_string(id) + " is out of range (the sweep has ids 0 to " +
                                    std::to_string(count() == 0 ? 0 : count() - 1) + ")");
  SweepPoint pt;
  pt.id = id;
  std::size_t rest_id = id, setting_base = 0;
  for (const auto& b : blocks) {
    const std::size_t runs_b = static_cast<std::size_t>(b.runs > 0 ? b.runs : runs), n = b.settings() * runs_b;
    if (rest_id >= n) {
      rest_id -= n;
      setting_base += b.settings();
      continue;
    }
    const std::size_t setting = rest_id / runs_b;
    pt.run = static_cast<int>(rest_id % runs_b);
    pt.runs = static_cast<int>(runs_b);
    pt.setting = setting_base + setting;
    pt.method = b.method;
    pt.steps_per_phase = b.steps_per_phase;
    std::vector<std::size_t> choice(b.axes.size());
    std::size_t rest = setting;
    for (std::size_t a = b.axes.size(); a-- > 0;) {
      choice[a] = rest % b.axes[a].alternatives.size();
      rest /= b.axes[a].alternatives.size();
    }
    // Defaults: the paper's best for the block's stochasticity, which is resolved first.
    for (std::size_t a = 0; a < b.axes.size(); ++a)
      for (std::size_t k = 0; k < b.axes[a].names.size(); ++k)
        if (b.axes[a].names[k] == "stochasticity") pt.stochasticity = std::stod(b.axes[a].alternatives[choice[a]][k]);
    if (!is_reacher_method(b.method)) pt.settings = mountaincar_best_settings(b.method, pt.stochasticity);
    for (std::size_t a = 0; a < b.axes.size(); ++a)
      for (std::size_t k = 0; k < b.axes[a].names.size(); ++k) {
        const std::string& nm = b.axes[a].names[k];
        const std::string& val = b.axes[a].alternatives[choice[a]][k];
        detail::apply_sweep_value("sweep '" + name + "'", b.method, nm, val, pt);
        pt.swept.emplace_back(nm, val);
      }
    return pt;
  }
  throw Error("sweep: internal id mapping failed");
}

/// Reads a sweep file; every error names `source`, the line and what is wrong.
inline Sweep parse_sweep(std::istream& in, const std::string& source) {
  Sweep sw;
  sw.name = source;
  std::string line;
  int number = 0;
  bool runs_set = false;
  while (std::getline(in, line)) {
    ++number;
    const std::string where = source + ":" + std::to_string(number);
    if (const auto hash = line.find('#'); hash != std::string::npos) line.resize(hash);
    const std::string t = detail::trim(line);
    if (t.empty()) continue;
    if (t.front() == '[') {
      detail::require(t.back() == ']', where + ": a block header looks like [method]");
      const std::string method = detail::trim(std::string_view(t).substr(1, t.size() - 2));
      const bool reacher = is_reacher_method(method);
      std::vector<std::string> reacher_methods;
      for (const auto& named : reacher_sweep_methods()) reacher_methods.push_back(named.first);
      detail::require(reacher || from_string<MountainCarMethod>(method).has_value(),
                      where + ": unknown method '" + method + "' (allowed: " + detail::join(mountaincar_all_methods(), ", ") + ", " +
                          detail::join(reacher_methods, ", ") + ")");
      if (!sw.blocks.empty()) {
        const std::string& first = sw.blocks.front().method;
        if (is_reacher_method(first) != reacher)
          throw Error(where + ": [" + method + "] is a " + (reacher ? "ReacherLoCA" : "MountainCarLoCA") + " method and [" +
                      first + "] is not: a sweep holds the methods of one domain");
        if (reacher && reacher_agent(first) != reacher_agent(method))
          throw Error(where + ": [" + method + "] and [" + first + "] are methods of different agents: a sweep holds the " +
                      "replay variants of one agent (their schedules differ)");
      }
      sw.blocks.push_back({method, {}});
      continue;
    }
    const auto eq = t.find('=');
    detail::require(eq != std::string::npos, where + ": expected 'name = value, value, ...' or '[method]'");
    const std::string lhs = detail::trim(std::string_view(t).substr(0, eq)), rhs = detail::trim(std::string_view(t).substr(eq + 1));
    detail::require(!lhs.empty() && !rhs.empty(), where + ": expected 'name = value, value, ...'");
    if (lhs == "runs" || lhs == "steps_per_phase") {
      if (sw.blocks.empty()) {
        detail::require(lhs == "runs", where + ": 'steps_per_phase' belongs inside a block");
        detail::require(!runs_set, where + ": 'runs' given twice");
        sw.runs = static_cast<int>(detail::parse_sweep_whole(where, "runs", rhs, 1, 100000));
        runs_set = true;
      } else if (lhs == "runs") {
        detail::require(sw.blocks.back().runs == 0, where + ": 'runs' given twice in [" + sw.blocks.back().method + "]");
        sw.blocks.back().runs = static_cast<int>(detail::parse_sweep_whole(where, "runs", rhs, 1, 100000));
      } else {
        detail::require(sw.blocks.back().steps_per_phase == 0,
                        where + ": 'steps_per_phase' given twice in [" + sw.blocks.back().method + "]");
        sw.blocks.back().steps_per_phase = static_cast<std::int64_t>(detail::parse_sweep_whole(where, lhs, rhs, 1, 1e12));
      }
      continue;
    }
    detail::require(!sw.blocks.empty(), where + ": parameter '" + lhs + "' outside a block; start one with [method]");
    SweepBlock& block = sw.blocks.back();
    SweepAxis axis;
    axis.line = number;
    axis.names = detail::split(lhs, '/');
    for (const auto& nm : axis.names) {
      detail::require(!nm.empty(), where + ": empty parameter name in '" + lhs + "'");
      for (const auto& other : block.axes)
        detail::require(std::find(other.names.begin(), other.names.end(), nm) == other.names.end(),
                        where + ": parameter '" + nm + "' given twice in [" + block.method + "]");
      detail::require(std::count(axis.names.begin(), axis.names.end(), nm) == 1,
                      where + ": parameter '" + nm + "' given twice in '" + lhs + "'");
    }
    for (const auto& alt : detail::split(rhs, ',')) {
      auto values = detail::split(alt, '/');
      detail::require(values.size() == axis.names.size(),
                      where + ": '" + alt + "' needs " + std::to_string(axis.names.size()) + " value(s) for '" + lhs + "'");
      SweepPoint check;
      for (std::size_t k = 0; k < values.size(); ++k) {
        detail::require(!values[k].empty(), where + ": empty value in '" + rhs + "'");
        detail::apply_sweep_value(where, block.method, axis.names[k], values[k], check);
      }
      // Two alternatives that name one value (0.5 and .5, say) would make two ids of one run.
      const auto same = [&](const std::vector<std::string>& other) {
        for (std::size_t k = 0; k < values.size(); ++k) {
          double x = 0.0, y = 0.0;
          const bool nx = std::from_chars(values[k].data(), values[k].data() + values[k].size(), x).ec == std::errc();
          const bool ny = std::from_chars(other[k].data(), other[k].data() + other[k].size(), y).ec == std::errc();
          if (nx && ny ? x != y : values[k] != other[k]) return false;
        }
        return true;
      };
      for (const auto& other : axis.alternatives)
        detail::require(!same(other), where + ": '" + alt + "' is given twice for '" + lhs + "'");
      axis.alternatives.push_back(std::move(values));
    }
    block.axes.push_back(std::move(axis));
  }
  detail::require(!sw.blocks.empty(), source + ": the sweep has no [method] block");
  for (const auto& b : sw.blocks) detail::require(b.settings() > 0, source + ": block [" + b.method + "] is empty");
  detail::require(sw.count() < (std::size_t{1} << 40), source + ": the sweep is too large");
  // Every linear setting must use a compiled-in tile coder (checked on the first run of each).
  std::size_t first_id = 0;
  for (const auto& b : sw.blocks) {
    const std::size_t runs_b = static_cast<std::size_t>(b.runs > 0 ? b.runs : sw.runs);
    const bool tiles = !is_reacher_method(b.method) && mountaincar_method(b.method) != MountainCarMethod::nonlinear_dyna_q;
    for (std::size_t k = 0; tiles && k < b.settings(); ++k) {
      const SweepPoint pt = sw.point(first_id + k * runs_b);
      detail::require(mountaincar_coder_supported(pt.settings.coding.tilings, pt.settings.coding.tiles),
                      source + ": [" + pt.method + "] setting " + std::to_string(pt.setting) + " uses " +
                          std::to_string(pt.settings.coding.tilings) + " tilings of " + std::to_string(pt.settings.coding.tiles) +
                          " tiles, which are not compiled in (allowed: " + paper_tile_configs_text() + ")");
    }
    first_id += b.settings() * runs_b;
  }
  return sw;
}

/// The paper's grids (Table C.1, the Sarsa(λ) grid of Appendix C.2, and Table C.4 for nonlinear
/// Dyna Q with its 5 runs and phases of 1,500,000 steps), 10 runs each otherwise.
/// Choice: Table C.1 lists α up to 0.1 for linear Dyna but Table C.3 reports α = 0.5 as its best,
/// so linear Dyna's α axis adds 0.5; its search control is prioritized sweeping.
inline Sweep mountaincar_paper_sweep() {
  std::string tilings = "tilings/tiles =";
  for (const auto& c : paper_tile_configs)
    tilings += std::string(&c == &paper_tile_configs[0] ? " " : ", ") + std::to_string(c.tilings) + "/" + std::to_string(c.tiles);
  const std::string text = R"(runs = 10
[adaptive-linear-dyna]
stochasticity = 0, 0.3, 0.5
)" + tilings + R"(
epsilon = 0.1, 0.5, 1.0
alpha = 0.001, 0.005, 0.01, 0.05, 0.1
beta = 0.001, 0.005, 0.01, 0.05, 0.1
buffer = 10000, 200000, 4000000
[linear-dyna]
stochasticity = 0, 0.3, 0.5
)" + tilings + R"(
epsilon = 0.1, 0.5, 1.0
alpha = 0.001, 0.005, 0.01, 0.05, 0.1, 0.5
beta = 0.001, 0.005, 0.01, 0.05, 0.1
[sarsa-lambda]
stochasticity = 0, 0.3, 0.5
)" + tilings + R"(
alpha = 0.005, 0.01, 0.05, 0.1, 0.5
lambda = 0, 0.5, 0.9
[nonlinear-dyna-q]
runs = 5
steps_per_phase = 1500000
stochasticity = 0
alpha = 5e-7, 1e-6, 5e-6, 1e-5, 5e-5
beta = 1e-6, 5e-6, 1e-5, 5e-5, 1e-4
epsilon = 0.1, 0.5, 1.0
learning_buffer = 300000, 3000000
sampling = uniform, reward-emphasis
)";
  std::istringstream is(text);
  Sweep s = parse_sweep(is, "paper");
  s.name = "paper";
  return s;
}

/// PlaNet's grid (Appendix B: β ∈ {0, 1, 3, 10} × step size ∈ {1e-4, 3e-4, 1e-3}, 5 runs), for
/// each replay variant.
inline Sweep planet_paper_sweep() {
  std::string text = "runs = 5\n";
  for (const ReplayMode m : {ReplayMode::keep, ReplayMode::reset})
    text += "[" + planet_method_name(m) + "]\nkl_scale = 0, 1, 3, 10\nlearning_rate = 1e-4, 3e-4, 1e-3\n";
  std::istringstream is(text);
  Sweep s = parse_sweep(is, "paper");
  s.name = "paper";
  return s;
}

/// DreamerV2's grid (Appendix B: β ∈ {0.1, 0.3, 1, 3} × η ∈ {1e-5, 1e-4, 3e-4, 1e-3} × γ ∈
/// {0.99, 0.999}, 5 runs), for each replay variant.
inline Sweep dreamerv2_paper_sweep() {
  std::string text = "runs = 5\n";
  for (const ReplayMode m : {ReplayMode::keep, ReplayMode::reset})
    text += "[" + reacher_method_name(DeepMethod::dreamerv2, m) +
            "]\nkl_scale = 0.1, 0.3, 1, 3\nactor_entropy = 1e-5, 1e-4, 3e-4, 1e-3\ndiscount = 0.99, 0.999\n";
  std::istringstream is(text);
  Sweep s = parse_sweep(is, "paper");
  s.name = "paper";
  return s;
}

/// Options shared by every run of a sweep.
struct SweepRunOptions {
  std::string out_dir;
  Schedule schedule = mountaincar_schedule();  ///< a ReacherLoCA sweep: the configuration's
  /// A ReacherLoCA sweep: what its points do not set, per replay variant (index: ReplayMode).
  std::array<ReacherSweepSettings, 2> reacher;
  std::uint64_t seed = 1;
  EvalRegion eval_region = EvalRegion::paper;
  std::int64_t checkpoint_every = 0;  ///< training steps between checkpoints (0: none)
  bool resume = false;                ///< continue from a run's checkpoint when one exists
  bool schedule_overridden = false;   ///< the schedule's phase lengths override the blocks' steps_per_phase
  /// Receives the steps of runs found complete or restored from a checkpoint (for the progress
  /// estimate, ProgressOptions::resumed); nullptr: not counted.
  std::atomic<std::int64_t>* resumed_steps = nullptr;
  /// Receive the steps that act at random (a reacher agent's seed episodes), done and restored
  /// (ProgressOptions::cheap, resumed_cheap); nullptr: not counted.
  std::atomic<std::int64_t>* cheap_steps = nullptr;
  std::atomic<std::int64_t>* resumed_cheap_steps = nullptr;
};

/// Sweep point `id` as it runs under `o`: a ReacherLoCA point takes the run options'
/// configuration and parameters, then the grid's values (its key and signature name them).
inline SweepPoint resolved_point(const Sweep& sw, std::size_t id, const SweepRunOptions& o) {
  SweepPoint pt = sw.point(id);
  if (is_reacher_method(pt.method)) {
    pt.reacher = o.reacher[static_cast<std::size_t>(reacher_sweep_method(pt.method)->second)];
    for (const auto& [name, value] : pt.swept) detail::apply_sweep_value("sweep '" + sw.name + "'", pt.method, name, value, pt);
  }
  return pt;
}

/// The schedule a sweep point trains: the options' schedule, with the phase lengths of the point's
/// block (nonlinear Dyna Q: the paper's 1.5M per phase) unless the schedule was given explicitly.
inline Schedule sweep_point_schedule(const SweepPoint& pt, const SweepRunOptions& o) {
  Schedule s = o.schedule;
  if (!o.schedule_overridden) {
    const std::int64_t steps_per_phase =
        pt.steps_per_phase > 0 ? pt.steps_per_phase
                               : (!is_reacher_method(pt.method) && mountaincar_method(pt.method) == MountainCarMethod::nonlinear_dyna_q
                                      ? nonlinear_dyna_schedule().phases[0].steps
                                      : 0);
    if (steps_per_phase > 0)
      for (auto& phase : s.phases) phase.steps = steps_per_phase;
  }
  return s;
}

/// What besides the setting decides a run's numbers: seed, evaluation region and schedule, for
/// nonlinear Dyna Q the value-network layout (no sweep parameter; its default was one shared network
/// before it became one network per action, so a record of the other layout is refused rather than
/// merged), and for ReacherLoCA's agents the configuration and every parameter the sweep does not
/// set (ReacherLoCA has no evaluation region). A run's files and checkpoint carry it; a run asked again with another signature is
/// refused.
inline std::string run_signature(const SweepPoint& pt, const Schedule& s, std::uint64_t seed, EvalRegion region) {
  std::ostringstream os;
  os << "seed " << seed;
  if (!is_reacher_method(pt.method)) os << ", region " << to_string(region);
  os << ", phases";
  for (const auto& p : s.phases) os << ' ' << p.steps;
  os << ", eval every " << s.eval_interval << " x " << s.eval_episodes;
  if (is_reacher_method(pt.method)) {  // everything but the swept parameters
    os << ", config " << to_string(pt.reacher.config);
    reacher_fixed_fields(pt.reacher, reacher_agent(pt.method), [&](const char* name, const auto& v) {
      if constexpr (std::is_same_v<std::decay_t<decltype(v)>, bool>) {
        os << ", " << name << ' ' << (v ? "true" : "false");
      } else {
        os << ", " << name << ' ' << io::number(static_cast<double>(v));
      }
    });
    return os.str();
  }
  if (mountaincar_method(pt.method) == MountainCarMethod::nonlinear_dyna_q) os << ", q-network " << to_string(pt.nonlinear.q_network);
  return os.str();
}

/// The signature a run record (a run's JSON file) was made with; empty for a record without one.
inline std::string record_signature(const json::Value& record) {
  const json::Value* sig = record.find("signature");
  return sig && sig->kind == json::Value::string ? sig->s : "";
}

/// The paths of a sweep point's files (without extension).
inline std::string sweep_run_stem(const SweepRunOptions& o, const SweepPoint& pt) {
  return o.out_dir + "/" + pt.key() + "/run" + std::to_string(pt.run);
}

/// The text of a run record (a run's JSON file) with its checksum: the record's last member,
/// `"crc32": "<8 hex digits>"`, is the CRC-32 of every byte before it.
inline std::string sealed_record(const std::string& text_without_end) {
  const std::string head = text_without_end + ",\n \"crc32\": ";
  return head + io::json_string(detail::crc32_hex(detail::crc32(head))) + "}\n";
}
/// Reads a run record and checks its checksum; throws loca::Error naming the file.
inline json::Value read_record(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  detail::require(static_cast<bool>(f), "cannot read '" + path + "'");
  std::stringstream ss;
  ss << f.rdbuf();
  const std::string text = ss.str();
  const std::string marker = ",\n \"crc32\": \"";
  const auto at = text.rfind(marker);
  const auto truncated = [&] {
    return Error("'" + path + "' is truncated: it ends after " + std::to_string(text.size()) +
                 " bytes, before its checksum (a full disk, or a copy cut short?); run its id again");
  };
  if (at == std::string::npos) {
    bool whole = false;  // a complete JSON object without a checksum: an earlier build's record
    try {
      whole = json::parse(text).kind == json::Value::object;
    } catch (const Error&) {
    }
    if (!whole) throw truncated();
    throw Error("'" + path + "' has no checksum: it is not a run record of this loca.hpp (an earlier one wrote none); run it again");
  }
  if (text.size() < at + marker.size() + 11) throw truncated();
  const std::string head = text.substr(0, at + marker.size() - 1);
  const std::string stored = text.substr(at + marker.size(), 8);
  detail::require(stored == detail::crc32_hex(detail::crc32(head)) && text.substr(at + marker.size() + 8) == "\"}\n",
                  "'" + path + "' is corrupt (its checksum does not match its contents)");
  try {
    return json::parse(text);
  } catch (const Error& e) {
    throw Error("'" + path + "': " + e.what());
  }
}

/// The record (JSON, sealed with its checksum) of a finished sweep run: what run_sweep_point writes
/// beside the run's CSV `csv` once the run is complete, and what aggregate reads.
inline std::string run_record(const std::string& sweep_name, const SweepPoint& pt, const Schedule& schedule, std::uint64_t seed,
                              EvalRegion region, const RunResult& r, const std::string& csv) {
  std::ostringstream js;
  js << "{\"loca_version\": " << io::json_string(LOCA_VERSION_STRING) << ", \"sweep\": " << io::json_string(sweep_name)
     << ", \"id\": " << pt.id << ", \"setting\": " << pt.setting << ", \"method\": " << io::json_string(pt.method)
     << ", \"run\": " << pt.run << ", \"runs\": " << pt.runs << ", \"seed\": " << seed
     << ", \"stochasticity\": " << io::json_number(pt.stochasticity)
     << ", \"key\": " << io::json_string(pt.key()) << ", \"signature\": " << io::json_string(run_signature(pt, schedule, seed, region))
     << ",\n \"settings\": {";
  if (is_reacher_method(pt.method)) {
    const DeepMethod agent = reacher_agent(pt.method);
    const ReacherSweepSettings& q = pt.reacher;
    for (const auto& name : reacher_swept_parameters(agent))
      js << io::json_string(name) << ": " << io::json_number(reacher_swept_field(q, agent, name)) << ", ";
    js << "\"config\": " << io::json_string(to_string(q.config));
    reacher_fixed_fields(q, agent, [&](const char* name, const auto& v) {
      js << ", " << io::json_string(name) << ": ";
      if constexpr (std::is_same_v<std::decay_t<decltype(v)>, bool>) {
        js << io::json_string(v ? "true" : "false");
      } else {
        js << io::json_number(static_cast<double>(v));
      }
    });
  } else {  // the tile coding and every field of the method's parameter struct
    const std::string s = mountaincar_settings_json(pt.method, pt.settings, pt.nonlinear);
    js << s.substr(1, s.size() - 2);
  }
  js << "},\n \"swept\": {";
  for (std::size_t i = 0; i < pt.swept.size(); ++i)
    js << (i ? ", " : "") << io::json_string(pt.swept[i].first) << ": " << io::json_string(pt.swept[i].second);
  js << "},\n \"schedule\": {\"phase_steps\": [";
  for (std::size_t i = 0; i < schedule.phases.size(); ++i) js << (i ? ", " : "") << schedule.phases[i].steps;
  js << "], \"eval_interval\": " << schedule.eval_interval << ", \"eval_episodes\": " << schedule.eval_episodes
     << "}, \"eval_region\": " << io::json_string(to_string(region)) << ",\n \"evaluations\": " << r.evaluations.size()
     << ", \"wall_seconds\": " << io::json_number(r.seconds) << ", \"csv\": " << io::json_string("run" + std::to_string(pt.run) + ".csv")
     << ", \"csv_crc32\": " << io::json_string(detail::crc32_hex(detail::crc32(csv)));
  return sealed_record(js.str());
}

/// The one-run study a ReacherLoCA sweep point runs (its agent, configuration, parameters and
/// schedule under the options).
inline ReacherStudy sweep_reacher_study(const SweepPoint& pt, const SweepRunOptions& o) {
  ReacherStudy reacher;
  reacher.method = reacher_agent(pt.method);
  reacher.config = pt.reacher.config;
  reacher.planet.fill(pt.reacher.planet);
  reacher.dreamer.fill(pt.reacher.dreamer);
  reacher.schedule = sweep_point_schedule(pt, o);
  reacher.seed = o.seed;
  reacher.runs = pt.runs;
  reacher.validate();
  return reacher;
}

/// What run_sweep_point did with an id.
enum class SweepOutcome : std::uint8_t {
  ran,       ///< trained (from the start or from its checkpoint) and wrote its files
  complete,  ///< its record was there, made with the same settings
  held,      ///< another live process holds its lock: left to that process
};

/// Runs one sweep point unless its result is complete or another process is running it. Throws
/// loca::Error, naming the file, for a record or a state made with other settings, a corrupt
/// file, or a write that fails; an earlier result is never overwritten.
inline SweepOutcome run_sweep_point(const Sweep& sw, std::size_t id, const SweepRunOptions& o, std::atomic<std::int64_t>& steps) {
  const SweepPoint pt = resolved_point(sw, id, o);
  const std::string stem = sweep_run_stem(o, pt);
  const bool reacher_run = is_reacher_method(pt.method);
  MountainCarStudy st;
  st.methods = {pt.method};
  st.stochasticity = pt.stochasticity;
  st.seed = o.seed;
  st.schedule = sweep_point_schedule(pt, o);
  st.eval_region = o.eval_region;
  st.settings[pt.method] = pt.settings;
  st.nonlinear = pt.nonlinear;
  const ReacherStudy reacher = reacher_run ? sweep_reacher_study(pt, o) : ReacherStudy{};
  const ReplayMode replay = reacher_run ? reacher_sweep_method(pt.method)->second : ReplayMode::keep;
  // the run's random seed and refill episodes, counted apart by the progress line
  const auto random_steps = reacher_run ? reacher_random_steps(reacher, replay) : std::vector<std::pair<std::int64_t, std::int64_t>>{};
  const std::string signature = run_signature(pt, st.schedule, o.seed, o.eval_region);
  std::error_code ec;
  std::filesystem::create_directories(std::filesystem::path(stem).parent_path(), ec);
  detail::require(!ec, "cannot create the folder of '" + stem + "': " + ec.message());
  files::RunLock lock;
  if (!lock.try_lock(stem + ".lock")) return SweepOutcome::held;
  if (detail::file_exists(stem + ".json")) {
    const std::string made = record_signature(read_record(stem + ".json"));
    const bool shared_era = !reacher_run && mountaincar_method(pt.method) == MountainCarMethod::nonlinear_dyna_q && made.find(", q-network ") == std::string::npos;
    detail::require(made == signature, "'" + stem + ".json' was made with " + (made.empty() ? "?" : made) + ", not " +
                                           signature +
                                           (shared_era ? "; it was made by an earlier build, with the shared value network "
                                                         "(no flag selects it in a sweep): give another --out, or finish "
                                                         "that sweep with the build that began it"
                                                       : "; it is kept: give another --out or the flags it was made with"));
    steps.fetch_add(st.schedule.total_steps());
    if (o.resumed_steps) o.resumed_steps->fetch_add(st.schedule.total_steps());
    for (const auto& [a, b] : random_steps)
      for (auto* c : {o.cheap_steps, o.resumed_cheap_steps})
        if (c) c->fetch_add(b - a);
    return SweepOutcome::complete;
  }
  RunControl control;
  control.checkpoint_path = stem + ".state";
  control.checkpoint_every = o.checkpoint_every;
  control.resume = o.resume;
  control.resumed_steps = o.resumed_steps;
  control.cheap = random_steps;
  control.cheap_steps = o.cheap_steps;
  control.resumed_cheap_steps = o.resumed_cheap_steps;
  control.checkpoint_kind = "sweep run " + pt.key() + " run " + std::to_string(pt.run) + ", " + signature;
  if (o.checkpoint_every == 0 && !o.resume) control.checkpoint_path.clear();
  if (!o.resume && o.checkpoint_every > 0) std::filesystem::remove(stem + ".state", ec);
  const RunResult r = reacher_run ? run_reacher(reacher, replay, pt.run, steps, control)
                             : run_mountaincar_method(st, pt.method, pt.run, steps, control);
  std::ostringstream csv;
  io::write_csv(csv, {r});
  io::write_file_atomically(stem + ".csv", csv.str());
  io::write_file_atomically(stem + ".json", run_record(sw.name, pt, st.schedule, o.seed, o.eval_region, r, csv.str()));
  std::filesystem::remove(stem + ".state", ec);
  std::filesystem::remove(stem + ".state.probes", ec);
  return SweepOutcome::ran;
}

}  // namespace driver

#endif
