// studies.hpp - the studies of the `loca` driver: Figure 2 (gridworld) and Figure 5/6
// (mountaincar) as runs of many methods, their tables, JSON summaries and plots, the reward-model
// probes and the nonlinear diagnoses. Part of the driver, not of the library: it extends loca.hpp
// (same namespace) with what only the `loca` program and its tests need, so that including
// loca.hpp stays cheap.
#ifndef LOCA_DRIVER_STUDIES_HPP
#define LOCA_DRIVER_STUDIES_HPP

#include <filesystem>
#include <fstream>
#include <functional>
#include <iomanip>
#include <map>
#include <mutex>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "driver.hpp"
#include "files.hpp"
#include "params.hpp"

namespace driver {

// == driver::study ============================================================================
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
  /// A second yardstick (MountainCar: the paper's long-trained Sarsa(λ)); NaN when there is none.
  double reference_a = std::numeric_limits<double>::quiet_NaN(), reference_b = std::numeric_limits<double>::quiet_NaN();
  std::string reference_name;
  SummaryOptions summary_options;
  std::vector<std::pair<std::string, std::string>> settings;  ///< name, value (JSON-ready text)
  std::vector<std::pair<std::string, std::string>> extras;    ///< more top-level JSON members
  std::vector<std::pair<std::string, double>> baselines;      ///< method, a return drawn over the last phase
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
/// A method's phase-end returns as fractions of the study's reference (e.g. the paper's Sarsa
/// baseline) of each phase's task: the JSON's fraction_of_<reference> and the table's verdict.
inline std::vector<double> fractions_of_reference(const StudyResult& s, const MethodSummary& m) {
  std::vector<double> f;
  for (std::size_t p = 0; p < m.phase_end.size(); ++p)
    f.push_back(m.phase_end[p] / (s.schedule.phases[p].task == Task::A ? s.reference_a : s.reference_b));
  return f;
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
     << "  \"optimal\": {\"A\": " << json_number(s.optimal_a) << ", \"B\": " << json_number(s.optimal_b) << "},\n";
  if (std::isfinite(s.reference_a))
    os << "  " << json_string(s.reference_name) << ": {\"A\": " << json_number(s.reference_a) << ", \"B\": " << json_number(s.reference_b)
       << "},\n";
  os
     << "  \"seconds\": " << json_number(s.seconds) << ",\n";
  for (const auto& [name, value] : s.extras) os << "  " << json_string(name) << ": " << value << ",\n";
  os << "  \"methods\": {";
  for (std::size_t i = 0; i < s.summaries.size(); ++i) {
    const auto& m = s.summaries[i];
    os << (i ? "," : "") << "\n    " << json_string(m.method) << ": {\"runs\": " << m.runs
       << ", \"phase_end\": " << json_array(m.phase_end) << ", \"stderr\": " << json_array(m.phase_stderr)
       << ", \"fraction_of_optimal\": " << json_array(m.fraction) << ", \"verdict\": " << json_string(m.verdict)
       << ", \"loca_regret\": " << json_number(m.loca_regret)
       << ", \"loca_regret_stderr\": " << json_number(m.loca_regret_stderr);
    if (std::isfinite(s.reference_a)) {
      const std::vector<double> f = detail::fractions_of_reference(s, m);
      os << ", \"fraction_of_" << s.reference_name << "\": " << json_array(f) << ", \"verdict_vs_" << s.reference_name
         << "\": " << json_string(stats::verdict(f, s.summary_options.near_optimal));
    }
    os << "}";
  }
  os << "\n  }\n}\n";
}

/// Learning curves of every method with phase boundaries and optimal returns.
inline Plot study_plot(const StudyResult& s, const std::string& title) {
  Plot p;
  p.title = title;
  if (s.domain == "reacher") p.y_label = "average undiscounted return";  // the reacher's discount is 1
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
  for (const auto& [method, value] : s.baselines) {
    const auto it = std::find(s.methods.begin(), s.methods.end(), method);
    const std::size_t k = it == s.methods.end() ? 0 : static_cast<std::size_t>(it - s.methods.begin());
    const double x0 = static_cast<double>(s.schedule.total_steps() - s.schedule.phases.back().steps);
    p.levels.emplace_back(x0, static_cast<double>(s.schedule.total_steps()), value, "task-B baseline of " + method,
                          detail_svg::palette[k % detail_svg::palette.size()], "task-B baseline");
  }
  return p;
}

/// The reward-model probes of a study over training (RewardProbe): per method with probes, the
/// mean over runs (± standard error) of the prediction at T1's and at T2's states, with the true
/// rewards of each phase as dashed lines.
inline Plot probe_plot(const StudyResult& s, const std::string& title) {
  Plot p;
  p.title = title;
  p.y_label = "predicted reward (mean of max over actions)";
  for (const auto& m : s.methods) {
    std::map<std::int64_t, std::pair<std::vector<double>, std::vector<double>>> at;  // step -> (T1, T2) over runs
    for (const auto& r : s.runs)
      if (r.method == m)
        for (const auto& q : r.probes) {
          at[q.step].first.push_back(q.t1);
          at[q.step].second.push_back(q.t2);
        }
    if (at.empty()) continue;
    Curve t1, t2;
    t1.name = m + ": T1";
    t2.name = m + ": T2";
    for (const auto& [step, v] : at) {
      for (auto [c, x] : {std::pair{&t1, &v.first}, std::pair{&t2, &v.second}}) {
        c->x.push_back(static_cast<double>(step));
        c->mean.push_back(stats::mean(*x));
        c->stderr_of_mean.push_back(x->size() >= 2 ? stats::standard_error(*x) : std::numeric_limits<double>::quiet_NaN());
      }
    }
    p.curves.push_back(std::move(t1));
    p.curves.push_back(std::move(t2));
  }
  std::int64_t begin = 0;
  for (std::size_t i = 0; i < s.schedule.phases.size(); ++i) {
    const std::int64_t end = s.schedule.phase_end(i);
    if (i > 0) p.phase_boundaries.push_back(static_cast<double>(begin));
    const Task t = s.schedule.phases[i].task;
    for (const Terminal term : {Terminal::T1, Terminal::T2})
      p.levels.emplace_back(static_cast<double>(begin), static_cast<double>(end), terminal_reward(t, term),
                            std::string("true reward of ") + (term == Terminal::T1 ? "T1" : "T2") + ", task " + to_string(t),
                            "black", "true reward");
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
  const bool reference = std::isfinite(s.reference_a);
  std::string reference_label = s.reference_name;
  std::replace(reference_label.begin(), reference_label.end(), '_', ' ');
  if (reference) head << std::setw(34) << ("verdict vs " + reference_label + " (A, B)");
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
    if (reference) {
      const std::vector<double> f = detail::fractions_of_reference(s, m);
      char cell[64];
      std::snprintf(cell, sizeof cell, "%s (%.3f, %.3f)", stats::verdict(f, s.summary_options.near_optimal).c_str(), f[0],
                    f.size() > 1 ? f[1] : NAN);
      row << std::setw(34) << cell;
    }
    if (regret && std::isfinite(m.loca_regret)) {
      char cell[48];
      std::snprintf(cell, sizeof cell, "%.0f ± %.0f", m.loca_regret, m.loca_regret_stderr);
      row << cell;
    }
    os << row.str() << '\n';
  }
}


}  // namespace io

// == driver::gridworld_study ==================================================================
//
// The Figure-2 reproduction (Section 3.1 and Appendix A.2 of the paper): mb-1-r, mb-1-c, mb-2-r and Sarsa(λ) on
// GridWorldLoCA, R runs each, under gridworld_schedule(). Run r of every method uses the streams
// of (seed, r).

/// The methods of Figure 2; their names are the ones flags, CSV files and JSON use.
enum class GridworldMethod : std::uint8_t { mb_1_r, mb_1_c, mb_2_r, sarsa_lambda };
constexpr auto enum_names(GridworldMethod) {
  using M = GridworldMethod;
  return std::array{Named<M>{M::mb_1_r, "mb-1-r"}, Named<M>{M::mb_1_c, "mb-1-c"}, Named<M>{M::mb_2_r, "mb-2-r"},
                    Named<M>{M::sarsa_lambda, "sarsa-lambda"}};
}

namespace detail {
template <NamedEnum E>
std::vector<std::string> names_of(std::size_t count = enum_names(E{}).size()) {
  std::vector<std::string> out;
  for (const auto& n : enum_names(E{}))
    if (out.size() < count) out.emplace_back(n.name);
  return out;
}
}  // namespace detail

/// The names of every gridworld method, in table order.
inline const std::vector<std::string>& gridworld_methods() {
  static const std::vector<std::string> names = detail::names_of<GridworldMethod>();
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

/// Runs one gridworld method for run index `run` (see GridworldStudy).
RunResult run_gridworld_method(const GridworldStudy& st, const std::string& method, int run,
                               std::atomic<std::int64_t>& steps);
/// Runs every method of the study, R runs each; `progress`, when given, receives the progress line.
StudyResult run_gridworld_study(const GridworldStudy& st, std::ostream* progress = nullptr);


// == driver::mountaincar_study ================================================================
//
// The Figure-4 reproduction (Section 5.1 and Appendix C of the paper): linear Sarsa(λ), linear Dyna and adaptive linear
// Dyna on MountainCarLoCA, R runs each, two phases of 2,000,000 steps, 10 evaluation episodes
// every 10,000 steps. Every method uses the paper's best settings for the stochasticity (Table
// C.3) unless overridden. Beside the optimal return from dynamic programming, the study computes
// the paper's baseline: the best greedy return of Sarsa(λ) trained long on each task from the
// whole state space.

/// Every mountaincar method the driver knows: Figure 5's three, linear Dyna with random one-hot
/// search control, and Figure 6's nonlinear Dyna Q.
enum class MountainCarMethod : std::uint8_t { sarsa_lambda, linear_dyna, adaptive_linear_dyna, linear_dyna_random, nonlinear_dyna_q };
constexpr auto enum_names(MountainCarMethod) {
  using M = MountainCarMethod;
  return std::array{Named<M>{M::sarsa_lambda, "sarsa-lambda"}, Named<M>{M::linear_dyna, "linear-dyna"},
                    Named<M>{M::adaptive_linear_dyna, "adaptive-linear-dyna"},
                    Named<M>{M::linear_dyna_random, "linear-dyna-random"}, Named<M>{M::nonlinear_dyna_q, "nonlinear-dyna-q"}};
}
/// The method named `name`; throws loca::Error with the allowed names otherwise.
inline MountainCarMethod mountaincar_method(std::string_view name) {
  return parse_name<MountainCarMethod>(name, "the mountaincar method");
}
inline GridworldMethod gridworld_method(std::string_view name) {
  return parse_name<GridworldMethod>(name, "the gridworld method");
}

/// Figure 5's methods (the first three of the table): `loca mountaincar`'s default.
inline const std::vector<std::string>& mountaincar_methods() {
  static const std::vector<std::string> names = detail::names_of<MountainCarMethod>(3);
  return names;
}
/// Every mountaincar method's name.
inline const std::vector<std::string>& mountaincar_all_methods() {
  static const std::vector<std::string> names = detail::names_of<MountainCarMethod>();
  return names;
}
namespace detail {
inline std::string join(const std::vector<std::string>& v, const char* sep) {
  std::string out;
  for (const auto& x : v) out += (out.empty() ? "" : sep) + x;
  return out;
}
}  // namespace detail

/// A linear method's settings: its tile coding and the library's parameters of the method
/// (LinearSarsaParams for sarsa-lambda, LinearDynaParams for the Dyna methods; the other is unused).
struct LinearMethod {
  TileConfig coding{5, 14};
  LinearSarsaParams sarsa;
  LinearDynaParams dyna;
};

/// Calls f(params) with the parameter struct `method` runs with: s.sarsa, s.dyna or n.
template <class S, class N, class F>
decltype(auto) with_method_params(const std::string& method, S& s, N& n, F&& f) {
  switch (mountaincar_method(method)) {
    case MountainCarMethod::nonlinear_dyna_q: return f(n);
    case MountainCarMethod::sarsa_lambda: return f(s.sarsa);
    default: return f(s.dyna);
  }
}

/// The paper's best settings for `method` at stochasticity p (Table C.3); p other than 0, 0.3 and
/// 0.5 takes the nearest of those. Choice: linear Dyna's model step size β, which Table C.3 does
/// not give, is adaptive linear Dyna's 0.01.
inline LinearMethod mountaincar_best_settings(const std::string& method, double p) {
  const auto col = static_cast<std::size_t>(p < 0.15 ? 0 : p < 0.4 ? 1 : 2);
  LinearMethod s;
  const MountainCarMethod m = mountaincar_method(method);
  if (m == MountainCarMethod::sarsa_lambda) {
    s.coding = {10, 10};
    s.sarsa.epsilon = 0.1;
    s.sarsa.alpha = std::array{0.1, 0.05, 0.05}[col];
    s.sarsa.lambda = std::array{0.5, 0.5, 0.9}[col];
  } else if (m == MountainCarMethod::linear_dyna || m == MountainCarMethod::linear_dyna_random) {
    s.coding = {5, 14};
    s.dyna.epsilon = 0.5, s.dyna.alpha = 0.5, s.dyna.beta = 0.01;
  } else {
    s.coding = {5, 14};
    s.dyna.beta = 0.01, s.dyna.buffer = 4000000;
    s.dyna.epsilon = std::array{0.5, 1.0, 1.0}[col];
    s.dyna.alpha = std::array{0.05, 0.05, 0.1}[col];
  }
  return s;
}

/// The tilings x tiles configurations compiled into the driver: the paper's (paper_tile_configs).
inline bool mountaincar_coder_supported(int tilings, int tiles) { return is_paper_tile_config({tilings, tiles}); }

struct MountainCarStudy {
  std::vector<std::string> methods = mountaincar_methods();
  double stochasticity = 0.0;
  int runs = 10;
  std::uint64_t seed = 1;
  int threads = 0;
  Schedule schedule = mountaincar_schedule();
  EvalRegion eval_region = EvalRegion::paper;
  std::map<std::string, LinearMethod> settings;  ///< per linear method; missing: the paper's best
  NonlinearDynaParams nonlinear;                   ///< nonlinear-dyna-q (defaults: the paper's best)
  SummaryOptions summary;
  std::int64_t sarsa_baseline_steps = 2000000;     ///< per task; 0: no Sarsa baseline
  int optimal_grid = 1001;                         ///< nodes per side of the DP grid
  std::string heatmap_dir;                         ///< non-empty: heatmaps of run `heatmap_run` at each phase end
  int heatmap_run = 0;                             ///< the run the heatmaps show
  /// Training steps between heatmaps within a phase, besides those at its end (0: phase ends only).
  std::int64_t heatmap_every = 0;
  /// Training steps between reward-model probes of agents with a reward model (RewardProbe);
  /// they are also probed at the start and at each phase end. 0: at the phase ends only.
  std::int64_t probe_every = 100000;
  /// Non-empty: every run saves its whole state in this folder every `checkpoint_every` training
  /// steps and once complete (the complete state is kept: it holds the run's learning curve).
  std::string checkpoint_dir;
  std::int64_t checkpoint_every = 0;
  /// Continue each run from its state in checkpoint_dir (a complete one is taken as it is); a
  /// state made by another study (method, settings, seed, run, p, schedule) is refused.
  bool resume = false;
  /// Training steps of the command's other parts before and after this study (the task-B
  /// baseline), for the progress line (ProgressOptions::steps_before, steps_after).
  std::int64_t progress_before = 0, progress_after = 0;
  LinearMethod settings_of(const std::string& method) const {
    const auto it = settings.find(method);
    return it != settings.end() ? it->second : mountaincar_best_settings(method, stochasticity);
  }
  /// Throws loca::Error naming what is wrong (unknown method, tile coder not compiled in, a
  /// parameter out of range, a bad schedule).
  void validate() const;
};

/// Validates the hyperparameters `method` uses: through its parameter struct (LinearSarsaParams,
/// LinearDynaParams or NonlinearDynaParams), whose ranges are the only ones. The tile coding is
/// checked apart (mountaincar_coder_supported).
inline void validate_method_settings(const std::string& method, const LinearMethod& s, const NonlinearDynaParams& n) {
  with_method_params(method, s, n, [](const auto& p) { p.validate(); });
}

/// A method's settings as JSON: the tile coding (the linear methods), then every field of its
/// parameter struct in the order of its fields().
inline std::string mountaincar_settings_json(const std::string& method, const LinearMethod& s, const NonlinearDynaParams& n) {
  std::string js = "{";
  if (mountaincar_method(method) != MountainCarMethod::nonlinear_dyna_q)
    js += "\"tilings\": " + std::to_string(s.coding.tilings) + ", \"tiles\": " + std::to_string(s.coding.tiles);
  with_method_params(method, s, n, [&](const auto& q) {
    for_each_field(q, [&](const FieldInfo& i, const auto& v) {
      js += (js.size() > 1 ? ", " : "") + io::json_string(i.name) + ": " + params::json(v);
    });
  });
  return js + "}";
}

inline void MountainCarStudy::validate() const {
  detail::require(runs >= 1, "MountainCarStudy: runs must be at least 1");
  detail::require(!methods.empty(), "MountainCarStudy: no methods");
  for (const auto& m : methods) {
    const LinearMethod s = settings_of(m);
    validate_method_settings(m, s, nonlinear);
    if (mountaincar_method(m) == MountainCarMethod::nonlinear_dyna_q) continue;
    detail::require(mountaincar_coder_supported(s.coding.tilings, s.coding.tiles),
                    "mountaincar: " + std::to_string(s.coding.tilings) + " tilings of " + std::to_string(s.coding.tiles) +
                        " tiles are not compiled in (allowed: " + paper_tile_configs_text() + ")");
  }
  MountainCarLoCA(stochasticity, eval_region);  // validates the stochasticity
  detail::require(checkpoint_every >= 0, "MountainCarStudy: checkpoint_every must not be negative");
  detail::require(probe_every >= 0, "MountainCarStudy: probe_every must not be negative");
  detail::require(!checkpoint_dir.empty() || (checkpoint_every == 0 && !resume),
                  "MountainCarStudy: checkpoint_every and resume need a checkpoint_dir");
  schedule.validate();
}

/// How one run is driven beyond its settings: heatmaps, periodic checkpoints, resume.
struct RunControl {
  std::string checkpoint_path;         ///< the state file; empty: no checkpoints
  std::int64_t checkpoint_every = 0;   ///< training steps between checkpoints (0: none)
  bool resume = false;                 ///< continue from checkpoint_path when it exists
  std::string checkpoint_kind;         ///< names the run inside the state file; a mismatch is refused
  std::vector<std::string> kind_labels;  ///< what each word of the kind is (empty: the word before it)
  std::vector<std::string>* heatmap_files = nullptr;  ///< receives the heatmap paths
  std::mutex* heatmap_mutex = nullptr;
  bool keep_final_state = false;       ///< also save the complete run's state (studies keep it)
  std::atomic<std::int64_t>* resumed_steps = nullptr;  ///< receives the steps restored on resume
  /// The run's steps [begin, end) that cost next to nothing (random seed episodes), and the
  /// counters of those done and of those restored (ProgressOptions::cheap, resumed_cheap).
  std::vector<std::pair<std::int64_t, std::int64_t>> cheap;
  std::atomic<std::int64_t>* cheap_steps = nullptr;
  std::atomic<std::int64_t>* resumed_cheap_steps = nullptr;
  /// Only read the saved state (when there is one), train nothing and write nothing: a report of
  /// where a checkpointed run stands. `loaded_steps`, when given, receives its step.
  bool report_only = false;
  std::int64_t* loaded_steps = nullptr;
  /// A saved state whose kind differs from checkpoint_kind only in its schedule (the word
  /// labelled "schedule") is loaded and given the run's schedule (Experiment::reschedule).
  bool reschedule = false;
  /// A phase 1 shared by replay variants. `phase1_out` (non-empty): where this run saves its
  /// state at phase 1's end, and `phase1_saved` is told once whether that file is there (also
  /// when the run resumed past phase 1). `phase1_source`, for a run without a state of its own:
  /// the state file and kind of another variant's run at phase 1's end to go on from (nullopt:
  /// train phase 1); it may wait for that run. A file of another kind is passed over.
  std::string phase1_out;
  std::function<void(bool)> phase1_saved;
  std::function<std::optional<std::pair<std::string, std::string>>()> phase1_source;
  bool* took_phase1 = nullptr;       ///< set when the run went on from phase1_source's state
  std::string* phase1_note = nullptr;  ///< receives why phase1_source's state was passed over
};

namespace detail {
inline bool file_exists(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return f.good();
}
/// A state kind's words (split at white space).
inline std::vector<std::string> kind_words(const std::string& kind) {
  std::vector<std::string> out;
  std::istringstream in(kind);
  for (std::string w; in >> w;) out.push_back(w);
  return out;
}
/// What differs between a state's kind and the one asked for, word by word: "kl_scale: the
/// state's 1, this command's 3; ..." with the word's label (labels[i]; else the word before it),
/// or both kinds whole when they do not have the same number of words.
inline std::string kind_difference(const std::string& stored, const std::string& expected, const std::vector<std::string>& labels) {
  const std::vector<std::string> a = kind_words(stored), b = kind_words(expected);
  if (a.size() != b.size()) return "the state is a '" + stored + "', this command asks for a '" + expected + "'";
  std::string out;
  for (std::size_t i = 0; i < a.size(); ++i) {
    if (a[i] == b[i]) continue;
    std::string label = i < labels.size() && !labels[i].empty() ? labels[i] : i > 0 ? a[i - 1] : "word 1";
    label.erase(std::remove_if(label.begin(), label.end(), [](char c) { return c == '"' || c == ':' || c == ',' || c == '{'; }),
                label.end());
    const auto value = [](std::string w) {  // without a JSON list's separators
      while (!w.empty() && (w.back() == ',' || w.back() == '}')) w.pop_back();
      return w;
    };
    out += (out.empty() ? "" : "; ") + label + ": the state's " + value(a[i]) + ", this command's " + value(b[i]);
  }
  return out;
}

/// The reward-model probes of a run, saved beside its state (PATH.probes) so that a resumed run
/// keeps the probes taken before the stop.
struct ProbeLog {
  std::vector<RewardProbe> probes;
  template <class Ar>
  void io(Ar& ar) {
    ar(probes);
  }
};
/// Saves `object` as a state file of kind `kind` at `path`, atomically and streamed (see
/// loca::save_state); load_state_file reads it back.
template <class T>
void save_state_file(const std::string& path, const T& object, const std::string& kind) {
  files::write_stream_atomically(path, [&](std::ostream& os) { save_state(os, object, kind); });
}
/// Saves an experiment's whole state atomically, and its probes (when it has any) before it: a
/// kill between the two leaves probes newer than the state, which loading drops.
template <class Exp>
void save_checkpoint(const Exp& exp, const RunControl& c, const std::vector<RewardProbe>* probes = nullptr) {
  if (probes && !probes->empty()) {
    std::ostringstream ps(std::ios::binary);
    save_state(ps, ProbeLog{*probes}, "reward probes of " + c.checkpoint_kind);
    io::write_file_atomically(c.checkpoint_path + ".probes", ps.str());
  }
  save_state_file(c.checkpoint_path, exp, c.checkpoint_kind);
}
/// "A1500000_B1500000": a schedule's phases in a state file's name.
inline std::string schedule_tag(const Schedule& s) {
  std::string tag;
  for (std::size_t i = 0; i < s.phases.size(); ++i) {
    if (i) tag += '_';
    tag += to_string(s.phases[i].task);
    tag += std::to_string(s.phases[i].steps);
  }
  return tag;
}
/// True when kinds `a` and `b` differ in exactly the word labelled "schedule".
inline bool differ_in_schedule_only(const std::string& a, const std::string& b, const std::vector<std::string>& labels) {
  const std::vector<std::string> wa = kind_words(a), wb = kind_words(b);
  if (wa.size() != wb.size()) return false;
  int differ = 0;
  for (std::size_t i = 0; i < wa.size(); ++i)
    if (wa[i] != wb[i] && (++differ > 1 || i >= labels.size() || labels[i] != "schedule")) return false;
  return differ == 1;
}
/// Loads `object` from the state file at `path` (see loca::load_state); an error names the file.
/// With `reschedule`, a state of the same run under another schedule is loaded under its own
/// kind and given `reschedule` (an Experiment's); returns the kind the state was loaded under.
template <class T>
std::string load_state_file(const std::string& path, T& object, const std::string& kind, const std::vector<std::string>& labels = {},
                            const Schedule* reschedule = nullptr) {
  const auto load = [&](const std::string& k) {
    std::ifstream f(path, std::ios::binary);
    require(static_cast<bool>(f), "cannot read the state file '" + path + "'");
    load_state(f, object, k);
  };
  try {
    load(kind);
    return kind;
  } catch (const StateKindError& e) {
    if constexpr (requires { object.reschedule(*reschedule); }) {
      if (reschedule && differ_in_schedule_only(e.stored(), e.expected(), labels)) {
        try {
          load(e.stored());
        } catch (const Error& r) {
          throw Error("the state file '" + path + "' cannot be resumed: " + r.what() + " (delete it to start that run again)");
        }
        try {
          object.reschedule(*reschedule);
        } catch (const Error& r) {
          throw Error("the state file '" + path + "' cannot take this command's schedule: " + r.what() +
                      " (resume it with its own schedule, " + kind_difference(e.stored(), e.expected(), labels) + ")");
        }
        return e.stored();
      }
    }
    const bool schedule_only = differ_in_schedule_only(e.stored(), e.expected(), labels);
    throw Error("the state file '" + path + "' was saved by another run or with other settings: " +
                kind_difference(e.stored(), e.expected(), labels) + " (resume with the settings it was made with" +
                (schedule_only ? "; or, while the phase it is in runs, add --reschedule to give it this command's schedule" : "") +
                ", or delete it to start that run again)");
  } catch (const Error& e) {
    throw Error("the state file '" + path + "' cannot be resumed: " + e.what() + " (delete it to start that run again)");
  }
}
/// The probes saved with a run's state (of kind `state_kind`) up to its step `steps`; none when
/// there is no such file (a state saved without probes).
inline std::vector<RewardProbe> load_probes(const RunControl& c, std::int64_t steps, const std::string& state_kind) {
  const std::string path = c.checkpoint_path + ".probes";
  if (!file_exists(path)) return {};
  ProbeLog log;
  try {
    load_state_file(path, log, "reward probes of " + state_kind);
  } catch (const Error&) {  // a rescheduled state's probes, saved just before the state was
    if (state_kind == c.checkpoint_kind) throw;
    load_state_file(path, log, "reward probes of " + c.checkpoint_kind);
  }
  std::erase_if(log.probes, [&](const RewardProbe& p) { return p.step > steps; });
  return log.probes;
}
}  // namespace detail

struct MountainCarStudyResult {
  StudyResult study;
  double sarsa_baseline_a = std::numeric_limits<double>::quiet_NaN();
  double sarsa_baseline_b = std::numeric_limits<double>::quiet_NaN();
  std::vector<std::string> heatmap_files;
};

namespace detail {
/// The cell centres of a grid x grid lattice over the whole state box, row by row (velocity
/// outer, position inner), without those inside T1 or T2 (terminal, never the start of a
/// transition): the states the probes and diagnostics below average over.
inline std::vector<CarState> mountaincar_open_lattice(int grid) {
  const auto& box = MountainCarLoCA::full_box;
  std::vector<CarState> out;
  for (int r = 0; r < grid; ++r)
    for (int c = 0; c < grid; ++c) {
      const CarState s{box.x0 + (c + 0.5) * (box.x1 - box.x0) / grid, box.v0 + (r + 0.5) * (box.v1 - box.v0) / grid};
      if (!MountainCarLoCA::in_t1(s) && !MountainCarLoCA::in_t2(s)) out.push_back(s);
    }
  return out;
}
}  // namespace detail

/// The states of mountaincar_open_lattice(grid) from which some action enters terminal `t` (and
/// none the other terminal). Their true reward, maximised over actions, is t's.
inline std::vector<CarState> mountaincar_rewarding_states(Terminal t, int grid = 301) {
  detail::require(grid >= 2, "mountaincar_rewarding_states: grid must be at least 2");
  detail::require(t != Terminal::none, "mountaincar_rewarding_states: name T1 or T2");
  std::vector<CarState> out;
  for (const CarState& s : detail::mountaincar_open_lattice(grid)) {
    bool enters = false, other = false;
    for (int a = 0; a < MountainCarLoCA::actions; ++a) {
      const Terminal e = MountainCarLoCA::dynamics(s, a).second;
      enters = enters || e == t;
      other = other || (e != Terminal::none && e != t);
    }
    if (enters && !other) out.push_back(s);
  }
  return out;
}

/// The concept of an agent whose reward model can be probed.
template <class Ag>
concept HasRewardModel = requires(const Ag& a, const CarState& s) {
  { a.reward_model(s, 0) } -> std::convertible_to<double>;
};

/// How well an agent's reward model knows the terminals of `task`: over the states from which
/// some action enters T1 (T2), the mean of max_a b(s, a), as the paper's reward heatmaps plot
/// it; for T2 also the share of those states predicted at least 1 (half of T2's reward 2). A
/// model that has learned T2 gives about 2 and a share near 1; one that has forgotten it,
/// about 0. `t1` and `t2` are the two states lists of mountaincar_rewarding_states.
template <HasRewardModel Ag>
RewardProbe mountaincar_reward_probe(const Ag& agent, Task task, const std::vector<CarState>& t1,
                                     const std::vector<CarState>& t2) {
  // (mean of max_a b(s, a), share of states at least half the true reward); NaN for no states.
  auto score = [&](const std::vector<CarState>& states, double truth) {
    if (states.empty()) return std::pair{std::numeric_limits<double>::quiet_NaN(), std::numeric_limits<double>::quiet_NaN()};
    double sum = 0.0;
    std::size_t covered = 0;
    for (const auto& s : states) {
      double b = -std::numeric_limits<double>::infinity();
      for (int a = 0; a < MountainCarLoCA::actions; ++a) b = std::max(b, static_cast<double>(agent.reward_model(s, a)));
      sum += b;
      covered += b >= 0.5 * truth;
    }
    const auto n = static_cast<double>(states.size());
    return std::pair{sum / n, static_cast<double>(covered) / n};
  };
  RewardProbe p;
  p.t1_true = terminal_reward(task, Terminal::T1);
  p.t2_true = terminal_reward(task, Terminal::T2);
  p.t1 = score(t1, p.t1_true).first;
  std::tie(p.t2, p.t2_covered) = score(t2, p.t2_true);
  return p;
}

/// How far an agent's value estimate lies from the optimum, in bands of the optimum (the
/// diagnosis of nonlinear Dyna Q's phase-1 drift, README): over mountaincar_open_lattice(n),
/// the error e(s) = value(s) − V*(s), where value(s) is the agent's max_a q(s, a) and V* the DP
/// optimum of `optimum`'s task. A value function that overestimates states far from the goal
/// (low V*) more than states next to it makes long detours look as good as the direct path.
struct ValueError {
  std::vector<double> edges;   ///< band b: the states with edges[b] <= V*(s) < edges[b + 1]
  std::vector<double> mean;    ///< mean error in each band; NaN for a band without states
  std::vector<int> states;     ///< states in each band
  double mean_all = 0.0;       ///< mean error over all the states (also those outside the bands)
  double mean_abs_all = 0.0;   ///< mean absolute error over all the states
  int states_all = 0;
};

/// The concept of an agent with a state-value estimate (max over actions of its q).
template <class Ag>
concept HasValueEstimate = requires(const Ag& a, const CarState& s) {
  { a.value(s) } -> std::convertible_to<double>;
};

/// The default bands of V* of mountaincar_value_error: 0.5 wide up to 3.5, then [3.5, 4.5) (the
/// optimum of task A is at most T1's reward 4).
inline std::vector<double> mountaincar_value_bands() { return {0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.5}; }

/// The value error of `agent` against `optimum` (see ValueError); `edges` increasing, at least two.
template <HasValueEstimate Ag>
ValueError mountaincar_value_error(const Ag& agent, const MountainCarValueGrid& optimum,
                                   std::vector<double> edges = mountaincar_value_bands(), int n = 80) {
  detail::require(n >= 1, "mountaincar_value_error: n must be positive");
  detail::require(edges.size() >= 2 && std::is_sorted(edges.begin(), edges.end()) &&
                      std::adjacent_find(edges.begin(), edges.end()) == edges.end(),
                  "mountaincar_value_error: edges must be at least two increasing numbers");
  ValueError e;
  const std::size_t bands = edges.size() - 1;
  std::vector<double> sum(bands, 0.0);
  e.states.assign(bands, 0);
  double total = 0.0, total_abs = 0.0;
  for (const CarState& s : detail::mountaincar_open_lattice(n)) {
    const double best = optimum.value(s), err = static_cast<double>(agent.value(s)) - best;
    total += err;
    total_abs += std::abs(err);
    ++e.states_all;
    const auto up = std::upper_bound(edges.begin(), edges.end(), best);
    if (up == edges.begin() || up == edges.end()) continue;
    const auto b = static_cast<std::size_t>(up - edges.begin()) - 1;
    sum[b] += err;
    ++e.states[b];
  }
  e.mean.resize(bands);
  for (std::size_t b = 0; b < bands; ++b)
    e.mean[b] = e.states[b] ? sum[b] / e.states[b] : std::numeric_limits<double>::quiet_NaN();
  e.mean_all = e.states_all ? total / e.states_all : std::numeric_limits<double>::quiet_NaN();
  e.mean_abs_all = e.states_all ? total_abs / e.states_all : std::numeric_limits<double>::quiet_NaN();
  e.edges = std::move(edges);
  return e;
}

/// How wrong a nonlinear Dyna Q agent's model is on deterministic MountainCarLoCA, over the
/// (state, action) pairs of mountaincar_open_lattice(n): the root mean square of the predicted
/// next state's error in normalised units (whatever the agent's inputs; over the transitions that
/// do not terminate), and the
/// mean absolute errors of the reward model (against `task`'s reward) and of the termination
/// probability (NaN where the lattice holds no such pair).
struct ModelError {
  double dynamics_rms = 0.0, reward_mae = 0.0, termination_mae = 0.0;
};
template <class Scalar>
ModelError nonlinear_model_error(const NonlinearDynaQ<Scalar>& agent, Task task, int n = 80) {
  detail::require(n >= 1, "nonlinear_model_error: n must be positive");
  double dyn = 0.0, rew = 0.0, term = 0.0;
  int moves = 0, pairs = 0;
  for (const CarState& s : detail::mountaincar_open_lattice(n))
    for (int a = 0; a < MountainCarLoCA::actions; ++a) {
      const auto [next, terminal] = MountainCarLoCA::dynamics(s, a);
      const bool ends = terminal != Terminal::none;
      if (!ends) {
        using Agent = NonlinearDynaQ<Scalar>;
        const typename Agent::State2 predicted = agent.params().inputs == StateInputs::normalised
                                                     ? agent.predicted_next(s, a)
                                                     : Agent::normalise(agent.decode(agent.predicted_next(s, a)));
        dyn += (predicted - Agent::normalise(next)).template cast<double>().squaredNorm();
        ++moves;
      }
      rew += std::abs(agent.reward_model(s, a) - terminal_reward(task, terminal));
      term += std::abs(agent.termination_probability(s, a) - (ends ? 1.0 : 0.0));
      ++pairs;
    }
  constexpr double none = std::numeric_limits<double>::quiet_NaN();  // no pair to measure
  ModelError m;
  m.dynamics_rms = moves ? std::sqrt(dyn / moves) : none;
  m.reward_mae = pairs ? rew / pairs : none;
  m.termination_mae = pairs ? term / pairs : none;
  return m;
}

namespace detail {

inline std::vector<io::Heatmap::Shape> mountaincar_shapes() {
  using S = io::Heatmap::Shape;
  return {S{S::ellipse, -0.52, 0.0, 0.07, 0.007, "T2", false}, S{S::segment, 0.5, 0.0, 0.5, 0.07, "T1", false},
          S{S::rect, 0.4, 0.0, 0.5, 0.07, "zone", true}};
}

/// Heatmaps of an agent at the end of a phase: value, reward model and expected next value (max
/// over actions, where the agent has them; the reward model's colour scale is the same at every
/// phase end) and the greedy policy with one evaluation trajectory. Returns (name, heatmap) pairs.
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
  if constexpr (has_model) {
    // The reward model of every phase end on one colour scale, from 0 to the largest reward of
    // either task (T1's 4 in task A), widened only where the model predicts beyond it. Scaled to
    // its own range instead, task B's picture would give T2's reward of 2 the top colour, and a
    // T2 that fades during phase 2 would look stronger than at the end of phase 1.
    const double top = std::max({terminal_reward(Task::A, Terminal::T1), terminal_reward(Task::A, Terminal::T2),
                                 terminal_reward(Task::B, Terminal::T1), terminal_reward(Task::B, Terminal::T2)});
    reward.colour_range = std::pair{0.0, top};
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
  // Adaptive linear Dyna plans from its buffer's feature vectors: where they reach is what
  // planning can change. Per cell, the share of the cell's active tiles that some vector in the
  // buffer holds (1: planning updates every weight the cell's value reads).
  if constexpr (requires { agent.planning_buffer(); agent.coder(); }) {
    const auto buffer = agent.planning_buffer();
    if (!buffer.empty()) {
      std::vector<bool> held(static_cast<std::size_t>(std::decay_t<decltype(agent.coder())>::features), false);
      for (const auto& phi : buffer)
        for (const auto j : phi) held[static_cast<std::size_t>(j)] = true;
      io::Heatmap cover = make("planning buffer's coverage (share of a state's tiles)", "share");
      cover.colour_range = std::pair{0.0, 1.0};
      for (int r = 0; r < n; ++r)
        for (int c = 0; c < n; ++c) {
          const auto phi = agent.coder().active(state_vector(cell(c, r)));
          double k = 0;
          for (const auto j : phi) k += held[static_cast<std::size_t>(j)] ? 1 : 0;
          cover.values.push_back(k / static_cast<double>(phi.size()));
        }
      out.emplace_back("buffer", std::move(cover));
    }
  }
  return out;
}

inline std::string p_label(double p) {
  std::string s = io::number(p);
  return s;
}
}  // namespace detail

/// Runs run `run` of `method` of a mountaincar study.
RunResult run_mountaincar_method(const MountainCarStudy& st, const std::string& method, int run,
                                 std::atomic<std::int64_t>& steps, const RunControl& control = {});
/// The paper's baseline: Sarsa(λ) (the best settings for p, 10 tilings) trained for
/// `st.sarsa_baseline_steps` on `task` from the whole state space; the best of its 10 evaluations
/// (20 episodes each).
double mountaincar_sarsa_baseline(const MountainCarStudy& st, Task task, std::atomic<std::int64_t>& steps);
/// Runs the study: the optimal returns, the Sarsa baselines and every method's runs.
MountainCarStudyResult run_mountaincar_study(const MountainCarStudy& st, std::ostream* progress = nullptr);

}  // namespace driver

#endif
