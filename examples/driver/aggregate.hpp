// aggregate.hpp - `loca aggregate`: merges sweep results with the paper's selection rule for the
// domain, the best curves and the sensitivity plots. Part of the driver, not of the library.
#ifndef LOCA_DRIVER_AGGREGATE_HPP
#define LOCA_DRIVER_AGGREGATE_HPP

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include "sweep.hpp"

namespace driver {

// == driver::aggregate ========================================================================
//
// Merges the result files of sweeps: groups runs by (method, stochasticity, setting), applies the
// paper's selection rule for the domain, and reports, per method and stochasticity, the best
// setting with its learning curve and the sensitivity of the phase-end returns to each
// hyperparameter. The rules, each over the means of the runs of a setting:
//   MountainCarLoCA (Appendix C.2): among the settings at >= 90 % of optimal over the last 5
//     evaluations of phase 1, the best mean over the last 5 of phase 2; 80 % when none reaches
//     90 %; when none reaches 80 %, the best phase 1.
//   ReacherLoCA (Appendix B, the rule of Figure 3, per replay variant): among the settings above
//     80 % of optimal over the last 5 evaluations of both phases 1 and 3, the best mean over all
//     evaluations of phase 2; when none is, the best mean over the last 5 of phase 3.

/// ReacherLoCA's selection rule admits the settings above this fraction of optimal (Appendix B).
inline constexpr double reacher_selection_threshold = 0.8;

struct SettingResult {
  std::string method, key;
  std::string signature;  ///< seed, region, schedule (and layout) of its runs (all the same)
  double stochasticity = 0.0;
  EvalRegion eval_region = EvalRegion::paper;
  std::vector<std::pair<std::string, std::string>> parameters;  ///< name, value (from the record)
  std::vector<RunResult> runs;
  std::vector<double> phase_end, phase_stderr;                   ///< per phase: mean and s.e. over runs
  std::vector<double> phase_mean;  ///< per phase: the mean over all its evaluations, averaged over runs
  int expected_runs = 0;          ///< the runs per setting its sweep asked for
  std::vector<int> missing;       ///< the runs of those without a record
};

struct AggregateResult {
  std::vector<SettingResult> settings;
  struct Best {
    std::string method;
    double stochasticity;
    std::size_t setting;      ///< index into settings
    double threshold;         ///< 0.9, 0.8, or 0 when no setting qualified (the fallback)
    std::size_t candidates;   ///< settings of this method and p
    std::string rule;         ///< which rule picked it, in words
  };
  std::vector<Best> best;
  std::map<double, std::pair<double, double>> optimal;  ///< p -> (A, B)
  std::size_t files = 0;
  SummaryOptions options;  ///< the selection's threshold and window
  bool allow_missing = false;  ///< settings with missing runs compete in the selection
};

namespace detail {
/// A record's member `name`, checked to be of `kind`; throws naming the file.
inline const json::Value& record_member(const json::Value& v, const std::string& path, const char* name,
                                        json::Value::Kind kind) {
  const json::Value* m = v.find(name);
  require(m && m->kind == kind, "aggregate: '" + path + "' is not a run record (member '" + name + "' is missing or malformed)");
  return *m;
}
inline std::int64_t record_integer(const json::Value& v, const std::string& path, const char* name, double lo, double hi) {
  const double x = record_member(v, path, name, json::Value::number).n;
  require(x == std::floor(x) && x >= lo && x <= hi, "aggregate: '" + path + "': '" + name + "' is not a whole number in range");
  return static_cast<std::int64_t>(x);
}
/// The schedule a record says its run trained (phases A then B as `loca mountaincar` runs them).
inline Schedule record_schedule(const json::Value& v, const std::string& path) {
  const json::Value& sched = record_member(v, path, "schedule", json::Value::object);
  const json::Value& steps = record_member(sched, path, "phase_steps", json::Value::array);
  require(steps.items.size() == 2 || steps.items.size() == 3, "aggregate: '" + path + "': a sweep run has 2 or 3 phases");
  std::vector<std::int64_t> n;
  for (const auto& s : steps.items) {
    require(s.kind == json::Value::number && s.n >= 1 && s.n == std::floor(s.n), "aggregate: '" + path + "': bad phase_steps");
    n.push_back(static_cast<std::int64_t>(s.n));
  }
  Schedule s = mountaincar_schedule();
  s.phases = loca_phases(n[0], n[1], n.size() > 2 ? n[2] : 0);
  s.eval_interval = record_integer(sched, path, "eval_interval", 1, 1e15);
  s.eval_episodes = static_cast<int>(record_integer(sched, path, "eval_episodes", 1, 1e9));
  return s;
}
/// The sweep point a record's method, p and settings describe: its key() must name the
/// record's folder, and its run_signature the record's signature.
inline SweepPoint record_point(const json::Value& v, const std::string& path) {
  SweepPoint pt;
  pt.method = record_member(v, path, "method", json::Value::string).s;
  require(is_reacher_method(pt.method) || from_string<MountainCarMethod>(pt.method).has_value(),
          "aggregate: '" + path + "': unknown method '" + pt.method + "'");
  pt.stochasticity = record_member(v, path, "stochasticity", json::Value::number).n;
  const json::Value& s = record_member(v, path, "settings", json::Value::object);
  const auto num = [&](const char* name) { return record_member(s, path, name, json::Value::number).n; };
  const auto str = [&](const char* name) { return record_member(s, path, name, json::Value::string).s; };
  const auto named = [&]<class E>(E, const char* name) {
    const auto e = from_string<E>(str(name));
    require(e.has_value(), "aggregate: '" + path + "': bad setting '" + name + "'");
    return *e;
  };
  if (is_reacher_method(pt.method)) {
    const DeepMethod agent = reacher_agent(pt.method);
    pt.reacher.config = named(DeepConfig{}, "config");
    for (const auto& name : reacher_swept_parameters(agent)) reacher_swept_field(pt.reacher, agent, name) = num(name.c_str());
    reacher_fixed_fields(pt.reacher, agent, [&](const char* name, auto& v) {
      using V = std::decay_t<decltype(v)>;
      if constexpr (std::is_same_v<V, bool>) {
        const std::string b = str(name);
        require(b == "true" || b == "false", "aggregate: '" + path + "': bad setting '" + name + "'");
        v = b == "true";
      } else if constexpr (std::is_same_v<V, int>) {
        v = static_cast<int>(record_integer(s, path, name, -1e9, 1e9));
      } else {
        v = num(name);
      }
    });
    try {
      reacher_validate(pt.reacher, agent);
    } catch (const Error& e) {
      throw Error("aggregate: '" + path + "': " + e.what());
    }
  } else {  // the tile coding and every field of the method's parameter struct
    if (mountaincar_method(pt.method) != MountainCarMethod::nonlinear_dyna_q)
      pt.settings.coding = {static_cast<int>(record_integer(s, path, "tilings", 1, 1000)),
                            static_cast<int>(record_integer(s, path, "tiles", 1, 1000))};
    with_method_params(pt.method, pt.settings, pt.nonlinear, [&](auto& q) {
      for_each_field(q, [&](const FieldInfo& i, auto& v) {
        using V = std::decay_t<decltype(v)>;
        const json::Value* m = s.find(i.name);
        require(m != nullptr, "aggregate: '" + path + "' records no '" + i.name +
                                  "': an earlier loca.hpp made it (aggregate it with that build, or run it again)");
        if constexpr (std::is_same_v<V, bool>) {
          require(m->kind == json::Value::boolean, "aggregate: '" + path + "': bad setting '" + i.name + "'");
          v = m->b;
        } else if constexpr (NamedEnum<V>) {
          v = named(V{}, i.name);
        } else if constexpr (std::is_integral_v<V>) {
          v = static_cast<V>(record_integer(s, path, i.name, std::is_signed_v<V> ? -1e15 : 0, 1e15));
        } else {
          v = num(i.name);
        }
      });
    });
    try {
      validate_method_settings(pt.method, pt.settings, pt.nonlinear);
    } catch (const Error& e) {
      throw Error("aggregate: '" + path + "': " + e.what());
    }
  }
  return pt;
}
/// Reads a run's learning curve and checks it against its record: the checksum, the header, the
/// method and run of every row, every evaluation the schedule makes exactly once and in order,
/// returns finite and within what the domain can pay. Throws naming the file and the line.
inline std::vector<Evaluation> read_curve_csv(const std::string& path, const std::string& crc, const std::string& method,
                                              int run, const Schedule& schedule) {
  std::ifstream f(path, std::ios::binary);
  require(static_cast<bool>(f), "aggregate: cannot read '" + path + "'");
  std::stringstream ss;
  ss << f.rdbuf();
  const std::string text = ss.str();
  require(crc32_hex(crc32(text)) == crc, "aggregate: '" + path + "' is corrupt (its checksum is not the one its record holds)");
  std::istringstream in(text);
  std::string line;
  std::getline(in, line);
  require(line == io::csv_header, "aggregate: '" + path + "' is not a learning-curve CSV");
  const auto expected = schedule.evaluation_points();
  std::vector<Evaluation> out;
  int n = 1;
  while (std::getline(in, line)) {
    ++n;
    const std::string where = "aggregate: " + path + ":" + std::to_string(n) + ": ";
    const auto cells = split(line, ',');
    require(cells.size() == 6, where + "expected 6 columns");
    require(cells[0] == method && cells[1] == std::to_string(run),
            where + "the row is of " + cells[0] + " run " + cells[1] + ", the record of " + method + " run " + std::to_string(run));
    Evaluation e;
    const auto whole = [&](const std::string& c, std::int64_t& x) {
      const auto r = std::from_chars(c.data(), c.data() + c.size(), x);
      require(r.ec == std::errc() && r.ptr == c.data() + c.size(), where + "'" + c + "' is not a whole number");
    };
    const auto real = [&](const std::string& c, double& x) {
      const auto r = std::from_chars(c.data(), c.data() + c.size(), x);
      require(r.ec == std::errc() && r.ptr == c.data() + c.size() && std::isfinite(x), where + "'" + c + "' is not a finite number");
    };
    std::int64_t phase = 0;
    whole(cells[2], phase);
    whole(cells[3], e.step);
    real(cells[4], e.mean_return);
    if (!cells[5].empty()) {
      real(cells[5], e.top_terminal_fraction);
      require(e.top_terminal_fraction >= 0 && e.top_terminal_fraction <= 1, where + "a fraction outside [0, 1]");
    }
    const std::size_t k = out.size();
    require(k < expected.size(), where + "more evaluations than the schedule makes (" + std::to_string(expected.size()) + ")");
    require(phase == expected[k].first && e.step == expected[k].second,
            where + "evaluation " + std::to_string(k + 1) + " should be of phase " + std::to_string(expected[k].first) +
                " at step " + std::to_string(expected[k].second) + " (a row missing, repeated or out of order)");
    e.phase = static_cast<int>(phase);
    const Task task = schedule.phases[static_cast<std::size_t>(phase - 1)].task;
    const double largest = is_reacher_method(method) ? ReacherLoCA<>::largest_return(task) : MountainCarLoCA::largest_return(task);
    require(e.mean_return >= 0 && e.mean_return <= largest, where + "return " + io::number(e.mean_return) + " is outside what task " +
                                                                to_string(task) + " can pay, [0, " + io::number(largest) + "]");
    out.push_back(e);
  }
  require(out.size() == expected.size(), "aggregate: '" + path + "' holds " + std::to_string(out.size()) +
                                             " evaluations; its schedule makes " + std::to_string(expected.size()));
  return out;
}
}  // namespace detail

/// Reads every complete run under `dir`, then selects the best setting per method and p.
/// `optimal(method, p, region)` gives the optimal (A, B) returns for stochasticity p (ReacherLoCA's
/// methods: p is 0 and the returns are the oracle's). The runs must be of one domain.
template <class Optimal>
AggregateResult aggregate_sweep(const std::string& dir, Optimal&& optimal, const SummaryOptions& options = {},
                                bool allow_missing = false) {
  namespace fs = std::filesystem;
  std::error_code ec;
  detail::require(fs::is_directory(dir, ec), "aggregate: '" + dir + "' is not a folder");
  AggregateResult out;
  std::map<std::string, std::size_t> index;  // key -> setting
  std::vector<std::string> records;
  for (auto it = fs::recursive_directory_iterator(dir, ec); !ec && it != fs::recursive_directory_iterator(); it.increment(ec)) {
    const auto& p = it->path();
    if (it->is_regular_file() && p.extension() == ".json" && p.filename().string().rfind("run", 0) == 0) records.push_back(p.string());
  }
  std::sort(records.begin(), records.end());
  std::map<std::pair<std::string, int>, std::string> seen;  // (key, run) -> its record
  for (const auto& path : records) {
    const json::Value v = [&] {
      try {
        return read_record(path);
      } catch (const Error& e) {
        throw Error(std::string("aggregate: ") + e.what());
      }
    }();
    if (!v.find("key") || !v.find("csv")) continue;  // not a run record
    const std::string key = detail::record_member(v, path, "key", json::Value::string).s;
    const std::string here = record_signature(v);
    const int run = static_cast<int>(detail::record_integer(v, path, "run", 0, 1e9));
    const int runs = static_cast<int>(detail::record_integer(v, path, "runs", 1, 1e9));
    detail::require(fs::path(path).filename() == "run" + std::to_string(run) + ".json",
                    "aggregate: '" + path + "' holds run " + std::to_string(run) + " but is named otherwise");
    const SweepPoint pt = detail::record_point(v, path);
    detail::require(pt.key() == key, "aggregate: '" + path + "': its settings give the key '" + pt.key() + "', not '" + key + "'");
    const std::string folder = fs::path(path).parent_path().generic_string();
    detail::require(folder.size() >= key.size() && folder.compare(folder.size() - key.size(), key.size(), key) == 0,
                    "aggregate: '" + path + "' is in another setting's folder (its key is '" + key + "')");
    const Schedule schedule = detail::record_schedule(v, path);
    const EvalRegion region = parse_name<EvalRegion>(detail::record_member(v, path, "eval_region", json::Value::string).s,
                                                     "aggregate: '" + path + "': eval_region");
    const auto seed = static_cast<std::uint64_t>(detail::record_integer(v, path, "seed", 0, 1.8e19));
    detail::require(run_signature(pt, schedule, seed, region) == here,
                    "aggregate: '" + path + "': its signature '" + here + "' is not what its own settings and schedule give ('" +
                        run_signature(pt, schedule, seed, region) + "')");
    const auto [dup, fresh_run] = seen.emplace(std::pair{key, run}, path);
    detail::require(fresh_run, "aggregate: '" + path + "' and '" + dup->second + "' both hold run " + std::to_string(run) + " of " + key);
    auto [it, fresh] = index.emplace(key, out.settings.size());
    if (fresh) {
      SettingResult s;
      s.method = pt.method;
      s.key = key;
      s.stochasticity = pt.stochasticity;
      s.eval_region = region;
      s.signature = here;
      s.expected_runs = runs;
      const json::Value& settings = v.at("settings");
      for (std::size_t k = 0; k < settings.keys.size(); ++k) {
        const json::Value& val = settings.items[k];
        s.parameters.emplace_back(settings.keys[k], val.kind == json::Value::string ? val.s : io::number(val.n));
      }
      // One build records the same parameters for every setting of a method; records of another
      // build (e.g. nonlinear Dyna Q's before its value-network layout was recorded) are not
      // compared with them.
      const auto names = [](const SettingResult& x) {
        std::string n;
        for (const auto& p : x.parameters) n += (n.empty() ? "" : ", ") + p.first;
        return n;
      };
      for (const auto& other : out.settings) {
        if (other.method != s.method) continue;
        detail::require(names(other) == names(s), "aggregate: '" + path + "' records the parameters (" + names(s) +
                                                       "), other runs of " + s.method + " (" + names(other) +
                                                       "): they come from different builds of loca.hpp; aggregate them separately");
        break;
      }
      out.settings.push_back(std::move(s));
    }
    SettingResult& setting = out.settings[it->second];
    detail::require(here == setting.signature, "aggregate: '" + path + "' was made with " + here + ", other runs of its setting with " +
                                                   setting.signature + "; aggregate them separately");
    detail::require(runs == setting.expected_runs, "aggregate: '" + path + "' belongs to a sweep of " + std::to_string(runs) +
                                                       " runs per setting, other runs of its setting to one of " +
                                                       std::to_string(setting.expected_runs));
    detail::require(run < runs, "aggregate: '" + path + "' holds run " + std::to_string(run) + " of a sweep of " +
                                    std::to_string(runs) + " runs per setting");
    RunResult r;
    r.method = pt.method;
    r.run = run;
    r.seconds = detail::record_member(v, path, "wall_seconds", json::Value::number).n;
    const std::string csv = detail::record_member(v, path, "csv", json::Value::string).s;
    detail::require(csv == "run" + std::to_string(run) + ".csv", "aggregate: '" + path + "' names another run's CSV");
    r.evaluations = detail::read_curve_csv((fs::path(path).parent_path() / csv).string(),
                                           detail::record_member(v, path, "csv_crc32", json::Value::string).s, pt.method, run,
                                           schedule);
    detail::require(static_cast<double>(r.evaluations.size()) == detail::record_member(v, path, "evaluations", json::Value::number).n,
                    "aggregate: '" + path + "' counts another number of evaluations than its CSV holds");
    setting.runs.push_back(std::move(r));
    ++out.files;
  }
  detail::require(!out.settings.empty(), "aggregate: no complete run records under '" + dir + "'");
  out.options = options;
  out.allow_missing = allow_missing;
  for (auto& s : out.settings) {
    std::sort(s.runs.begin(), s.runs.end(), [](const RunResult& a, const RunResult& b) { return a.run < b.run; });
    for (int r = 0, k = 0; r < s.expected_runs; ++r) {
      if (k < static_cast<int>(s.runs.size()) && s.runs[static_cast<std::size_t>(k)].run == r) {
        ++k;
      } else {
        s.missing.push_back(r);
      }
    }
    int phases = 0;
    for (const auto& r : s.runs)
      for (const auto& e : r.evaluations) phases = std::max(phases, e.phase);
    for (int ph = 1; ph <= phases; ++ph) {
      std::vector<double> per_run, whole;
      for (const auto& r : s.runs) {
        per_run.push_back(stats::phase_end_return(r.evaluations, ph, options.window));
        std::vector<double> all;
        for (const auto& e : r.evaluations)
          if (e.phase == ph) all.push_back(e.mean_return);
        whole.push_back(stats::mean(all));
      }
      s.phase_end.push_back(stats::mean(per_run));
      s.phase_stderr.push_back(stats::standard_error(per_run));
      s.phase_mean.push_back(stats::mean(whole));
    }
    detail::require(is_reacher_method(s.method) == is_reacher_method(out.settings.front().method),
                    "aggregate: the runs under '" + dir + "' mix MountainCarLoCA's and ReacherLoCA's methods; aggregate them separately");
    if (!out.optimal.count(s.stochasticity)) out.optimal[s.stochasticity] = optimal(s.method, s.stochasticity, s.eval_region);
    detail::require(s.eval_region == out.settings.front().eval_region,
                    "aggregate: the runs under '" + dir + "' mix evaluation regions; aggregate them separately");
  }
  // The selection rule, per method and p.
  std::map<std::pair<std::string, double>, std::vector<std::size_t>> groups;
  for (std::size_t i = 0; i < out.settings.size(); ++i) groups[{out.settings[i].method, out.settings[i].stochasticity}].push_back(i);
  for (const auto& group : groups) {
    // named copies, not structured bindings: clang 14 cannot capture a binding in a lambda
    const auto& g = group.first;
    const auto& members = group.second;
    const bool any = allow_missing || std::any_of(members.begin(), members.end(),
                                                  [&](std::size_t i) { return out.settings[i].missing.empty(); });
    if (!any) continue;  // every setting lacks runs: reported, not selected
    const double opt_a = out.optimal[g.second].first, opt_b = out.optimal[g.second].second;
    AggregateResult::Best best{g.first, g.second, members.front(), 0.0, members.size(), ""};
    const auto competes = [&](std::size_t i) { return out.settings[i].missing.empty() || allow_missing; };
    // The best competing setting by `score` among those `eligible` admits; false when none.
    const auto pick = [&](auto eligible, auto score) {
      double top = -std::numeric_limits<double>::infinity();
      bool found = false;
      for (std::size_t i : members)
        if (competes(i) && eligible(out.settings[i]) && score(out.settings[i]) > top)
          top = score(out.settings[i]), best.setting = i, found = true;
      return found;
    };
    const auto at = [](const std::vector<double>& v, std::size_t k) {
      return k < v.size() ? v[k] : -std::numeric_limits<double>::infinity();
    };
    if (is_reacher_method(g.first)) {
      const auto qualifies = [&](const SettingResult& s) {
        return at(s.phase_end, 0) / opt_a > reacher_selection_threshold && at(s.phase_end, 2) / opt_b > reacher_selection_threshold;
      };
      if (pick(qualifies, [&](const SettingResult& s) { return at(s.phase_mean, 1); })) {
        best.threshold = reacher_selection_threshold;
        best.rule = "> 80 % in phases 1 and 3, best phase 2";
      } else {
        pick([](const SettingResult&) { return true; }, [&](const SettingResult& s) { return at(s.phase_end, 2); });
        best.rule = "none > 80 % in phases 1 and 3: best phase 3";
      }
    } else {
      bool found = false;
      for (double threshold : {options.near_optimal, options.near_optimal - 0.1}) {
        found = pick([&](const SettingResult& s) { return s.phase_end.size() >= 2 && s.phase_end[0] / opt_a >= threshold; },
                     [&](const SettingResult& s) { return s.phase_end[1]; });
        if (found) {
          best.threshold = threshold;
          best.rule = ">= " + std::to_string(std::lround(100 * threshold)) + " % in phase 1, best phase 2";
          break;
        }
      }
      if (!found) {  // no setting reached the relaxed threshold: report the best phase 1
        pick([](const SettingResult&) { return true; }, [&](const SettingResult& s) { return at(s.phase_end, 0); });
        best.rule = "none >= " + std::to_string(std::lround(100 * (options.near_optimal - 0.1))) + " % in phase 1: best phase 1";
      }
    }
    out.best.push_back(best);
  }
  return out;
}


namespace io {

namespace detail_agg {
/// The phase boundary and the two tasks' optimal returns (dashed) of a plot of `runs`' curves.
inline void add_phase_levels(Plot& plot, const std::vector<RunResult>& runs, const std::pair<double, double>& opt) {
  std::int64_t end1 = 0, end2 = 0;
  for (const auto& r : runs)
    for (const auto& e : r.evaluations) {
      if (e.phase == 1) end1 = std::max(end1, e.step);
      end2 = std::max(end2, e.step);
    }
  plot.phase_boundaries.push_back(static_cast<double>(end1));
  plot.levels.push_back({0.0, static_cast<double>(end1), opt.first, "optimal return, task A"});
  plot.levels.push_back({static_cast<double>(end1), static_cast<double>(end2), opt.second, "optimal return, task B"});
}
inline std::string short_key(const std::string& key) {
  const auto slash = key.find_last_of('/');
  return slash == std::string::npos ? key : key.substr(slash + 1);
}
inline Curve setting_curve(const SettingResult& s, const std::string& name) {
  std::vector<RunResult> runs = s.runs;
  for (auto& r : runs) r.method = name;
  return learning_curve(name, runs);
}
inline std::string verdict_of(const SettingResult& s, const std::pair<double, double>& opt, double near) {
  if (s.phase_end.size() < 2) return "no assessment";
  return stats::verdict(s.phase_end[0] / opt.first, s.phase_end[1] / opt.second, near);
}
}  // namespace detail_agg

/// The selection table of `loca aggregate`.
inline void write_aggregate_table(std::ostream& os, const AggregateResult& a) {
  const double near = a.options.near_optimal;
  std::size_t runs = 0;
  for (const auto& s : a.settings) runs += s.runs.size();
  bool reacher = false, mountaincar = false;
  for (const auto& b : a.best) (is_reacher_method(b.method) ? reacher : mountaincar) = true;
  char rule_text[512];
  std::snprintf(rule_text, sizeof rule_text,
                "the paper's rule, over the last %d evaluations of a phase: >= %.0f %% of optimal in phase 1, then the best\n"
                "phase 2 (%.0f %% when no setting reaches %.0f %%; when none reaches that, the best phase 1; Appendix C.2)\n",
                a.options.window, 100 * near, 100 * (near - 0.1), 100 * near);
  os << "aggregate: " << runs << " runs of " << a.settings.size() << " settings\n";
  std::size_t incomplete = 0;
  for (const auto& s : a.settings) incomplete += s.missing.empty() ? 0 : 1;
  if (incomplete > 0) {
    os << incomplete << " setting(s) lack runs their sweep asked for"
       << (a.allow_missing ? " (--allow-missing: they compete on the runs they have)" : " and are not selected (--allow-missing selects them)")
       << ":\n";
    for (const auto& s : a.settings) {
      if (s.missing.empty()) continue;
      std::string list;
      for (int r : s.missing) list += (list.empty() ? "" : ", ") + std::to_string(r);
      os << "  " << s.key << ": " << s.runs.size() << " of " << s.expected_runs << " runs (missing: run " << list << ")\n";
    }
  }
  os << "best setting per method" << (mountaincar ? " and stochasticity" : "") << "; fraction of optimal ± s.e.\n";
  if (mountaincar) os << (reacher ? "MountainCarLoCA: " : "") << rule_text;
  if (reacher)
    os << (mountaincar ? "ReacherLoCA: " : "")
       << "the paper's rule for Figure 3 (Appendix B), per replay variant: among the settings above 80 % of optimal over\n"
          "the last "
       << a.options.window
       << " evaluations of both phases 1 and 3, the best mean over all evaluations of phase 2; when none is, the\n"
          "best phase 3\n";
  char line[640];
  std::snprintf(line, sizeof line, "%-22s %-5s %-9s %-17s %-17s %s%-8s %-14s %s\n", "method", "p", "settings", "phase 1 (A)",
                "phase 2 (B)", reacher ? "phase 3 (B)       " : "", "rule", "verdict", "best setting");
  os << line;
  for (const auto& b : a.best) {
    const auto& s = a.settings[b.setting];
    const auto& opt = a.optimal.at(b.stochasticity);
    char f1[48], f2[48], f3[48] = "-";
    std::snprintf(f1, sizeof f1, "%.3f ± %.3f", s.phase_end[0] / opt.first, s.phase_stderr[0] / opt.first);
    std::snprintf(f2, sizeof f2, "%.3f ± %.3f", s.phase_end.size() > 1 ? s.phase_end[1] / opt.second : NAN,
                  s.phase_stderr.size() > 1 ? s.phase_stderr[1] / opt.second : NAN);
    if (s.phase_end.size() > 2) std::snprintf(f3, sizeof f3, "%.3f ± %.3f", s.phase_end[2] / opt.second, s.phase_stderr[2] / opt.second);
    char third[64] = "", rule[16] = "none";
    if (reacher) std::snprintf(third, sizeof third, "%-18s ", f3);
    if (b.threshold > 0) std::snprintf(rule, sizeof rule, is_reacher_method(b.method) ? ">%.0f%% 1,3" : "%.0f%%", 100 * b.threshold);
    std::snprintf(line, sizeof line, "%-22s %-5s %-9zu %-18s %-18s %s%-8s %-14s %s (%zu runs)\n", b.method.c_str(),
                  is_reacher_method(b.method) ? "-" : number(b.stochasticity).c_str(), b.candidates, f1, f2, third, rule,
                  detail_agg::verdict_of(s, opt, near).c_str(), detail_agg::short_key(s.key).c_str(), s.runs.size());
    os << line;
  }
}

/// Learning curves of the best settings: method,run,phase,step,return,top_terminal_fraction,
/// stochasticity,setting.
inline void write_aggregate_csv(std::ostream& os, const AggregateResult& a) {
  os << csv_header << ",stochasticity,setting\n";
  for (const auto& b : a.best) {
    const auto& s = a.settings[b.setting];
    for (const auto& r : s.runs)
      for (const auto& e : r.evaluations) {
        os << s.method << ',' << r.run << ',' << e.phase << ',' << e.step << ',' << number(e.mean_return) << ',';
        if (!std::isnan(e.top_terminal_fraction)) os << number(e.top_terminal_fraction);
        os << ',' << number(s.stochasticity) << ',' << detail_agg::short_key(s.key) << '\n';
      }
  }
}

inline void write_aggregate_json(std::ostream& os, const AggregateResult& a) {
  const double near = a.options.near_optimal;
  os << "{\"loca_version\": " << json_string(LOCA_VERSION_STRING) << ", \"optimal\": {";
  bool first = true;
  for (const auto& [p, o] : a.optimal) {
    os << (first ? "" : ", ") << json_string(number(p)) << ": {\"A\": " << json_number(o.first) << ", \"B\": " << json_number(o.second) << "}";
    first = false;
  }
  os << "},\n \"best\": [";
  for (std::size_t i = 0; i < a.best.size(); ++i) {
    const auto& b = a.best[i];
    const auto& s = a.settings[b.setting];
    const auto& opt = a.optimal.at(b.stochasticity);
    std::vector<double> frac;
    for (std::size_t k = 0; k < s.phase_end.size(); ++k) frac.push_back(s.phase_end[k] / (k == 0 ? opt.first : opt.second));
    os << (i ? "," : "") << "\n  {\"method\": " << json_string(b.method) << ", \"stochasticity\": " << json_number(b.stochasticity)
       << ", \"setting\": " << json_string(s.key) << ", \"runs\": " << s.runs.size() << ", \"candidates\": " << b.candidates
       << ", \"threshold\": " << json_number(b.threshold) << ", \"rule\": " << json_string(b.rule)
       << ", \"phase_end\": " << json_array(s.phase_end) << ", \"phase_mean\": " << json_array(s.phase_mean)
       << ", \"stderr\": " << json_array(s.phase_stderr) << ", \"fraction_of_optimal\": " << json_array(frac)
       << ", \"verdict\": " << json_string(detail_agg::verdict_of(s, opt, near)) << ", \"parameters\": {";
    for (std::size_t k = 0; k < s.parameters.size(); ++k)
      os << (k ? ", " : "") << json_string(s.parameters[k].first) << ": " << json_string(s.parameters[k].second);
    os << "}}";
  }
  os << "\n]}\n";
}

/// The best curve of every method at stochasticity p, with the optimal returns.
inline Plot aggregate_plot(const AggregateResult& a, double p) {
  Plot plot;
  plot.title = "best settings, stochasticity " + number(p);
  if (!a.best.empty() && is_reacher_method(a.best.front().method)) {  // the reacher's discount is 1
    plot.title = "best settings";
    plot.y_label = "average undiscounted return";
  }
  std::vector<RunResult> runs;
  for (const auto& b : a.best) {
    if (b.stochasticity != p) continue;
    const auto& s = a.settings[b.setting];
    plot.curves.push_back(detail_agg::setting_curve(s, b.method));
    runs.insert(runs.end(), s.runs.begin(), s.runs.end());
  }
  detail_agg::add_phase_levels(plot, runs, a.optimal.at(p));
  return plot;
}

/// One plot per method, stochasticity and hyperparameter: the learning curves of the settings
/// that differ from the best one in that parameter only (the paper's Figures C.1–C.3). Returns
/// the number of files written.
inline std::size_t write_sensitivity_plots(const std::string& dir, const AggregateResult& a) {
  std::size_t files = 0;
  for (const auto& b : a.best) {
    const auto& best = a.settings[b.setting];
    for (const auto& parameter : best.parameters) {
      const std::string& name = parameter.first;
      if (name == "tiles") continue;  // varies with tilings
      std::vector<const SettingResult*> family;
      for (const auto& s : a.settings) {
        if (s.method != best.method || s.stochasticity != best.stochasticity) continue;
        bool same_elsewhere = true;
        for (std::size_t k = 0; k < s.parameters.size(); ++k)
          if (s.parameters[k].first != name && !(name == "tilings" && s.parameters[k].first == "tiles") &&
              s.parameters[k].second != best.parameters[k].second)
            same_elsewhere = false;
        if (same_elsewhere) family.push_back(&s);
      }
      if (family.size() < 2) continue;
      std::sort(family.begin(), family.end(), [&](const SettingResult* x, const SettingResult* y) {
        auto val = [&](const SettingResult* s) {
          for (const auto& [n, v] : s->parameters)
            if (n == name) return v;
          return std::string();
        };
        const std::string vx = val(x), vy = val(y);
        char* ex = nullptr;
        char* ey = nullptr;
        const double dx = std::strtod(vx.c_str(), &ex), dy = std::strtod(vy.c_str(), &ey);
        return (*ex == 0 && *ey == 0) ? dx < dy : vx < vy;
      });
      Plot plot;
      const bool reacher = is_reacher_method(best.method);
      plot.title = best.method + (reacher ? "" : ", p = " + number(best.stochasticity)) + ": sensitivity to " + name;
      if (reacher) plot.y_label = "average undiscounted return";
      for (const SettingResult* s : family) {
        std::string v;
        for (const auto& [n, x] : s->parameters)
          if (n == name) v = x;
        plot.curves.push_back(detail_agg::setting_curve(*s, name + " = " + v + (s == &best ? " (best)" : "")));
      }
      detail_agg::add_phase_levels(plot, best.runs, a.optimal.at(best.stochasticity));
      const std::string path =
          dir + "/" + best.method + (reacher ? "" : "_p" + number(best.stochasticity)) + "_" + name + ".svg";
      std::ostringstream svg(std::ios::binary);
      write_svg(svg, plot);
      write_file_atomically(path, svg.str());
      ++files;
    }
  }
  return files;
}

}  // namespace io


}  // namespace driver

#endif
