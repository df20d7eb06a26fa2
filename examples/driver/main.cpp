// loca: the experiment driver. One subcommand per domain:
//     loca gridworld [flags]      the tabular experiment of Figure 2 (Section 3)
//     loca mountaincar [flags]    the linear experiment of Figure 5 (Section 5), and sweeps
//     loca reacher <sub> [flags]  ReacherLoCA: simulate, render, episode (Section 4)
//     loca reacher --method planet|dreamerv2 [flags]   the PlaNet and DreamerV2 studies of Figure 3
//                                 (Section 4, Appendix B)
//     loca aggregate DIR [flags]  merge sweep results
// Run `loca <command> --help` for the flags. Usage errors exit with code 2.

#include <algorithm>
#include <array>
#include <charconv>
#include <cmath>
#include <chrono>
#include <csignal>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <mutex>
#include <optional>
#include <sstream>

#if defined(_WIN32)
#include <io.h>
#else
#include <unistd.h>
#endif

#include "driver.hpp"
#include "cli.hpp"
#include "files.hpp"
#include "params.hpp"
#include "reacher_cli.hpp"
#include "studies.hpp"
#include "aggregate.hpp"
#include "reacher_study.hpp"
#include "run_loop.hpp"
#include "sweep.hpp"

namespace driver {
namespace {

/// Where a command's progress line goes: nowhere with --quiet; on a terminal, stderr itself
/// (rewritten in place); otherwise, as when a long study runs under nohup with stderr in a file,
/// stderr through cli::ProgressLog, one line a minute and the final report.
std::ostream* progress_stream(const cli::Parser& p) {
  if (p.has("--quiet")) return nullptr;
#if defined(_WIN32)
  const bool terminal = _isatty(_fileno(stderr)) != 0;
#else
  const bool terminal = isatty(STDERR_FILENO) != 0;
#endif
  if (terminal) return &std::cerr;
  static const auto t0 = std::chrono::steady_clock::now();
  static cli::ProgressLog log(std::cerr, 60.0, [] {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  });
  static std::ostream stream(&log);
  return &stream;
}

/// A value of an enumeration flag; the names are the library's (enum_names).
template <NamedEnum E>
E parse_enum_flag(const std::string& flag, const std::string& text) {
  if (const auto e = from_string<E>(text)) return *e;
  cli::fail("flag '" + flag + "' must be one of " + enum_names_joined<E>() + ", got '" + text + "'");
}

/// Runs `check`, the validation of the library struct (or environment) that holds a flag's value,
/// and reports what it throws as a usage error of that flag: the library's range is the only one.
template <class Check>
void check_flag(const std::string& flag, Check&& check) {
  try {
    check();
  } catch (const Error& e) {
    cli::fail("flag '" + flag + "': " + e.what());
  }
}

/// The methods named by a --method list; "all" stands for `all`.
std::vector<std::string> parse_methods(const std::string& text, const std::vector<std::string>& known,
                                       const std::vector<std::string>& all) {
  std::vector<std::string> allowed = known;
  allowed.emplace_back("all");
  std::vector<std::string> methods;
  for (const auto& m : cli::split_list("--method", text)) {
    methods.push_back(cli::parse_choice("--method", m, allowed));
    if (std::count(methods.begin(), methods.end(), methods.back()) > 1)
      cli::fail("flag '--method' names '" + m + "' twice, got '" + text + "'");
  }
  if (std::find(methods.begin(), methods.end(), "all") != methods.end()) return all;
  return methods;
}

const char* const top_help =
    "usage: loca <command> [flags]\n"
    "\n"
    "commands:\n"
    "  gridworld    GridWorldLoCA with mb-1-r, mb-1-c, mb-2-r and Sarsa(lambda): Figure 2 of the paper\n"
    "  mountaincar  MountainCarLoCA with linear Sarsa(lambda), linear Dyna and adaptive linear Dyna: Figure 5;\n"
    "               with --sweep, hyperparameter sweeps run id by id\n"
    "  reacher      ReacherLoCA: simulate the arm, render frames, run an episode; with --method planet or\n"
    "               --method dreamerv2, the studies of Figure 3\n"
    "  aggregate    merge sweep results: the paper's selection rule, best curves, sensitivity plots\n"
    "  nonlinear-diagnosis  one run of the Figure-6 study with its value error against the optimum,\n"
    "               its model's errors and its greedy paths, every N steps\n"
    "\n"
    "  loca <command> --help   the flags of a command\n"
    "  loca --version          the version of loca.hpp\n";

/// Writes the outputs a study asked for and prints the table.
void finish_study(const StudyResult& result, files::OutputFile& csv, files::OutputFile& json, files::OutputFile& svg,
                  const std::string& title) {
  io::write_table(std::cout, result);
  if (csv) {
    io::write_csv(csv.stream(), result.runs);
    csv.commit();
    std::cout << "learning curves (CSV): " << csv.path() << '\n';
  }
  if (json) {
    io::write_summary_json(json.stream(), result);
    json.commit();
    std::cout << "summary (JSON): " << json.path() << '\n';
  }
  if (svg) {
    io::write_svg(svg.stream(), io::study_plot(result, title));
    svg.commit();
    std::cout << "plot (SVG): " << svg.path() << '\n';
  }
}

/// The three phases of --phase-steps N1,N2,N3.
std::vector<Phase> phase_steps_flag(const std::string& v) {
  const auto parts = cli::split_list("--phase-steps", v);
  if (parts.size() != 3) cli::fail("flag '--phase-steps' needs three numbers N1,N2,N3, got '" + v + "'");
  std::vector<long long> n;
  for (const auto& s : parts) n.push_back(cli::parse_integer("--phase-steps", s, 1, 1000000000000LL));
  return loca_phases(n[0], n[1], n[2]);
}

/// `s` with the schedule flags a command has: --steps-per-phase N (every phase), --phase-steps
/// N1,N2,N3, --eval-interval, --eval-episodes.
Schedule schedule_flags(const cli::Parser& p, Schedule s) {
  if (auto v = p.get("--steps-per-phase")) {
    if (p.has("--phase-steps")) cli::fail("flags '--steps-per-phase' and '--phase-steps' cannot be combined");
    const auto n = cli::parse_integer("--steps-per-phase", *v, 1, 1000000000000LL);
    for (auto& phase : s.phases) phase.steps = n;
  }
  if (auto v = p.get("--phase-steps")) s.phases = phase_steps_flag(*v);
  if (auto v = p.get("--eval-interval")) s.eval_interval = cli::parse_integer("--eval-interval", *v, 1, 1000000000000LL);
  if (auto v = p.get("--eval-episodes")) s.eval_episodes = static_cast<int>(cli::parse_integer("--eval-episodes", *v, 1, 1000000));
  return s;
}

int gridworld(const std::vector<std::string>& args) {
  // The methods' hyperparameters: the model-based methods' as --model-*, Sarsa(lambda)'s as --sarsa-*.
  std::vector<params::FieldFlag> agent_flags;
  params::add_fields(agent_flags, "mb-1-r, mb-1-c, mb-2-r", std::vector<std::pair<std::string, TabularModelParams>>{}, "model-");
  params::add_fields(agent_flags, "sarsa-lambda", std::vector<std::pair<std::string, SarsaParams>>{}, "sarsa-");
  std::vector<cli::Flag> declared{
      {"--method", "M", enum_names_joined<GridworldMethod>() + "|all, or a comma-separated list\n(default: all)"},
      {"--runs", "N", "independent runs per method (default: 10)"},
      {"--seed", "S", "experiment seed; run r uses streams derived from (S, r) (default: 1)"},
      {"--threads", "T", "worker threads, 0 = one per hardware thread (default: 0)"},
      {"--stochasticity", "P", "probability that the action is replaced by a random one\n(default: 0.25)"}};
  for (const auto& f : params::declarations(agent_flags)) declared.push_back(f);
  for (cli::Flag f : std::vector<cli::Flag>{
           {"--phase-steps", "N1,N2,N3", "training steps of the three phases (default: 100000,50000,50000)"},
           {"--eval-interval", "N", "training steps between evaluations (default: 500)"},
           {"--eval-episodes", "N", "episodes per evaluation (default: 100)"},
           {"--csv", "FILE", "write the learning curves (one row per evaluation)"},
           {"--json", "FILE", "write the summary"},
           {"--svg", "FILE", "write the plot of the learning curves"},
           {"--quiet", "", "no progress line on stderr"}})
    declared.push_back(f);
  cli::Parser p("gridworld", "[flags]", declared);
  if (!p.parse(args)) return 0;
  GridworldStudy st;
  if (auto v = p.get("--method")) st.methods = parse_methods(*v, gridworld_methods(), gridworld_methods());
  if (auto v = p.get("--runs")) st.runs = static_cast<int>(cli::parse_integer("--runs", *v, 1, 100000));
  if (auto v = p.get("--seed")) st.seed = cli::parse_unsigned("--seed", *v);
  if (auto v = p.get("--threads")) st.threads = static_cast<int>(cli::parse_integer("--threads", *v, 0, 1024));
  if (auto v = p.get("--stochasticity")) {
    st.stochasticity = cli::parse_number("--stochasticity", *v);
    check_flag("--stochasticity", [&] { GridWorldLoCA{st.stochasticity}; });
  }
  const std::string last = params::apply(p, st.model, "model-");
  params::validate(p, [&] { st.model.validate(); }, last, "model-");
  const std::string last_sarsa = params::apply(p, st.sarsa, "sarsa-");
  params::validate(p, [&] { st.sarsa.validate(); }, last_sarsa, "sarsa-");
  st.schedule = schedule_flags(p, st.schedule);
  files::Outputs outputs;
  files::OutputFile csv, json, svg;
  if (auto v = p.get("--csv")) csv = outputs.open("--csv", *v);
  if (auto v = p.get("--json")) json = outputs.open("--json", *v);
  if (auto v = p.get("--svg")) svg = outputs.open("--svg", *v);

  std::printf("GridWorldLoCA %dx%d, stochasticity %g, discount %g; %d run%s per method, seed %llu\n",
              GridWorldLoCA::rows, GridWorldLoCA::cols, st.stochasticity, GridWorldLoCA::discount(),
              st.runs, st.runs == 1 ? "" : "s", static_cast<unsigned long long>(st.seed));
  const auto all = [](std::string_view) { return true; };
  std::printf("%s%s", params::listing(st.model, all, "  mb-1-r, mb-1-c, mb-2-r: ").c_str(),
              params::listing(st.sarsa, all, "  sarsa-lambda: ").c_str());
  std::fflush(stdout);
  const auto result = run_gridworld_study(st, progress_stream(p));
  std::printf("optimal return (value iteration, 40-step evaluation): task A %.4f, task B %.4f\n", result.optimal_a,
              result.optimal_b);
  std::printf("%zu run%s in %.2f s\n\n", result.runs.size(), result.runs.size() == 1 ? "" : "s", result.seconds);
  std::fflush(stdout);
  finish_study(result, csv, json, svg, "GridWorldLoCA, stochasticity " + io::number(st.stochasticity));
  return 0;
}

/// FILE with "_p<p>" before its extension (when a command writes one file per stochasticity).
std::string with_suffix(const std::string& path, const std::string& suffix) {
  const auto slash = path.find_last_of('/');
  const auto dot = path.find_last_of('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return path + suffix;
  return path.substr(0, dot) + suffix + path.substr(dot);
}

/// Records a task-B baseline study in the main study: JSON member "task_b_baseline" and, in the
/// plot, a dashed line per method over the last phase at the baseline's final return.
void add_task_b_baseline(StudyResult& main, const StudyResult& baseline) {
  std::ostringstream js;
  js << "{";
  for (std::size_t i = 0; i < baseline.summaries.size(); ++i) {
    const auto& m = baseline.summaries[i];
    js << (i ? ", " : "") << io::json_string(m.method) << ": {\"phase_end\": " << io::json_number(m.phase_end[0])
       << ", \"stderr\": " << io::json_number(m.phase_stderr[0])
       << ", \"fraction_of_optimal\": " << io::json_number(m.fraction[0])
       << ", \"steps\": " << baseline.schedule.phases[0].steps << "}";
  }
  js << "}";
  main.extras.emplace_back("task_b_baseline", js.str());
  main.baselines.clear();
  for (const auto& m : baseline.summaries) main.baselines.emplace_back(m.method, m.phase_end[0]);
}

/// The ids a sweep command selects: all, --id N, --id A-B or --shard K/M.
std::vector<std::size_t> selected_ids(const cli::Parser& p, std::size_t count) {
  const long long last = static_cast<long long>(count) - 1;
  std::vector<std::size_t> ids;
  if (p.has("--id") && p.has("--shard")) cli::fail("flags '--id' and '--shard' cannot be combined");
  if (auto v = p.get("--id")) {
    const auto dash = v->find('-');
    const std::string range = "the sweep has ids 0 to " + std::to_string(last);
    if (dash == std::string::npos) {
      long long id = 0;
      const auto r = std::from_chars(v->data(), v->data() + v->size(), id);
      if (r.ec != std::errc() || r.ptr != v->data() + v->size() || id < 0)
        cli::fail("flag '--id' needs an id N or a range A-B, got '" + *v + "'");
      if (id > last) cli::fail("flag '--id': id " + *v + " is out of range (" + range + ")");
      ids.push_back(static_cast<std::size_t>(id));
    } else {
      long long a = 0, b = 0;
      const std::string sa = v->substr(0, dash), sb = v->substr(dash + 1);
      const auto ra = std::from_chars(sa.data(), sa.data() + sa.size(), a);
      const auto rb = std::from_chars(sb.data(), sb.data() + sb.size(), b);
      if (sa.empty() || sb.empty() || ra.ec != std::errc() || ra.ptr != sa.data() + sa.size() || rb.ec != std::errc() ||
          rb.ptr != sb.data() + sb.size() || a < 0 || b < a)
        cli::fail("flag '--id' needs an id N or a range A-B with A <= B, got '" + *v + "'");
      if (b > last) cli::fail("flag '--id': the range " + *v + " is out of range (" + range + ")");
      for (long long i = a; i <= b; ++i) ids.push_back(static_cast<std::size_t>(i));
    }
  } else if (auto v = p.get("--shard")) {
    const auto slash = v->find('/');
    long long k = 0, m = 0;
    bool ok = slash != std::string::npos;
    if (ok) {
      const std::string sk = v->substr(0, slash), sm = v->substr(slash + 1);
      const auto rk = std::from_chars(sk.data(), sk.data() + sk.size(), k);
      const auto rm = std::from_chars(sm.data(), sm.data() + sm.size(), m);
      ok = !sk.empty() && !sm.empty() && rk.ec == std::errc() && rk.ptr == sk.data() + sk.size() && rm.ec == std::errc() &&
           rm.ptr == sm.data() + sm.size() && m >= 1 && k >= 1 && k <= m && m <= 1000000000;
    }
    if (!ok) cli::fail("flag '--shard' needs K/M with 1 <= K <= M, got '" + *v + "'");
    for (long long i = k - 1; i <= last; i += m) ids.push_back(static_cast<std::size_t>(i));
  } else {
    for (std::size_t i = 0; i < count; ++i) ids.push_back(i);
  }
  return ids;
}

/// The sweep `--sweep` names: the study's paper grids (`paper`) or a sweep file of its methods;
/// `agent` is ReacherLoCA's agent, nullopt for MountainCarLoCA.
Sweep sweep_flag(const cli::Parser& p, std::optional<DeepMethod> agent) {
  const std::string source = *p.get("--sweep");
  if (source == "paper")
    return !agent ? mountaincar_paper_sweep()
                  : *agent == DeepMethod::dreamerv2 ? dreamerv2_paper_sweep() : planet_paper_sweep();
  std::error_code ec;
  if (std::filesystem::is_directory(source, ec))
    cli::fail("flag '--sweep': '" + source + "' is a folder, not a sweep file (give 'paper' or a sweep file)");
  std::ifstream f(source);
  if (!f) cli::fail("flag '--sweep': cannot read '" + source + "' (give 'paper' or a sweep file)");
  Sweep sweep;
  try {
    sweep = parse_sweep(f, source);
  } catch (const Error& e) {
    cli::fail(std::string("flag '--sweep': ") + e.what());
  }
  const std::string& first = sweep.blocks.front().method;
  const auto found = reacher_sweep_method(first);
  if (found.has_value() != agent.has_value())
    cli::fail("flag '--sweep': '" + source + "' sweeps " + (agent ? "MountainCarLoCA" : "ReacherLoCA") +
              " methods: run it with " +
              (agent ? "'loca mountaincar --sweep'"
                     : "'loca reacher --method " + std::string(to_string(found->first)) + " --sweep'"));
  if (agent && found->first != *agent)
    cli::fail("flag '--sweep': '" + source + "' sweeps " + first + ": run it with 'loca reacher --method " +
              to_string(found->first) + " --sweep'");
  return sweep;
}

/// Runs the ids of `sweep` that the flags select (or counts or lists them), with the flags every
/// sweep shares: --out, --seed, --threads, --checkpoint-every, --resume. `options()` reads the
/// domain's own flags, once the ids are to be listed or run.
int sweep_command(const cli::Parser& p, const Sweep& sweep, const std::function<SweepRunOptions()>& options) {
  if (p.has("--count")) {
    if (p.has("--id") || p.has("--shard")) {
      std::printf("%zu\n", selected_ids(p, sweep.count()).size());
    } else {
      std::printf("%zu\n", sweep.count());
    }
    return 0;
  }
  const auto ids = selected_ids(p, sweep.count());
  if (p.has("--list")) {
    const SweepRunOptions o = options();  // a ReacherLoCA point's key depends on the run options
    for (std::size_t id : ids) {
      const auto pt = resolved_point(sweep, id, o);
      std::printf("%zu %s run %d\n", id, pt.key().c_str(), pt.run);
    }
    return 0;
  }
  if (!p.has("--out")) cli::fail("flag '--sweep' needs '--out DIR' (or --count or --list)");
  SweepRunOptions o = options();
  o.out_dir = *p.get("--out");
  if (auto v = p.get("--seed")) o.seed = cli::parse_unsigned("--seed", *v);
  if (auto v = p.get("--checkpoint-every"))
    o.checkpoint_every = cli::parse_integer("--checkpoint-every", *v, 1, 1000000000000LL);
  o.resume = p.has("--resume");
  if (o.resume && o.checkpoint_every == 0)
    cli::fail("flag '--resume' needs '--checkpoint-every N' (the runs must save their state to be resumed)");
  int threads = 0;
  if (auto v = p.get("--threads")) threads = static_cast<int>(cli::parse_integer("--threads", *v, 0, 1024));
  // The output folder must be creatable and writable before anything runs.
  {
    std::error_code ec;
    std::filesystem::create_directories(o.out_dir, ec);
    const std::string probe = o.out_dir + "/.loca-write-test";
    std::ofstream f(probe);
    if (ec || !f) cli::fail("flag '--out': cannot write into the folder '" + o.out_dir + "'");
    f.close();
    std::filesystem::remove(probe, ec);
  }
  files::remove_stale_temporaries(o.out_dir, true);
  std::atomic<std::size_t> ran{0}, held{0};
  std::vector<std::pair<std::size_t, std::string>> failed;  // id, why
  std::mutex failed_mutex;
  ProgressOptions po;
  po.stream = progress_stream(p);
  po.label = "sweep " + sweep.name;
  std::atomic<std::int64_t> resumed{0}, cheap{0}, resumed_cheap{0};
  for (const std::size_t id : ids) {
    try {
      const SweepPoint pt = resolved_point(sweep, id, o);
      po.total_steps += sweep_point_schedule(pt, o).total_steps();
      if (const auto agent_replay = reacher_sweep_method(pt.method))
        for (const auto& [a, b] : reacher_random_steps(sweep_reacher_study(pt, o), agent_replay->second)) po.cheap_total += b - a;
    } catch (const std::exception&) {  // an invalid point fails as its own id below, not the whole sweep here
    }
  }
  po.resumed = &resumed;
  po.cheap = &cheap;
  po.resumed_cheap = &resumed_cheap;
  o.resumed_steps = &resumed;
  o.cheap_steps = &cheap;
  o.resumed_cheap_steps = &resumed_cheap;
  // The first line at once (the summary comes when the ids are done).
  const int workers = std::min(threads == 0 ? default_threads() : threads, std::max(1, static_cast<int>(ids.size())));
  std::printf("sweep %s: %zu of %zu ids selected, %d thread%s; results in %s\n", sweep.name.c_str(), ids.size(), sweep.count(),
              workers, workers == 1 ? "" : "s", o.out_dir.c_str());
  std::fflush(stdout);
  const auto t0 = std::chrono::steady_clock::now();
  run_parallel(
      ids.size(), threads,
      [&](std::size_t i, std::atomic<std::int64_t>& steps) {
        // One bad id (a corrupt state, a record made with other settings, a failed write, a
        // diverging model) does not stop the others: it is reported at the end.
        try {
          const auto outcome = run_sweep_point(sweep, ids[i], o, steps);
          if (outcome == SweepOutcome::ran) ++ran;
          if (outcome == SweepOutcome::held) ++held;
        } catch (const std::runtime_error& e) {  // Error, or a diverging run
          std::lock_guard<std::mutex> lock(failed_mutex);
          failed.emplace_back(ids[i], e.what());
        }
        return RunResult{};
      },
      po);
  const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("sweep %s: %zu of %zu ids selected; %zu ran, %zu already complete, %zu held by another process, %zu failed; "
              "%.1f s; results in %s\n",
              sweep.name.c_str(), ids.size(), sweep.count(), ran.load(), ids.size() - ran.load() - held.load() - failed.size(),
              held.load(), failed.size(), sec, o.out_dir.c_str());
  // Exit 0 only when every selected id holds this command's results: 1 when some failed (they
  // will not succeed as they are), else 3 when some are another live process's to finish.
  if (!failed.empty()) {
    std::sort(failed.begin(), failed.end());
    std::fprintf(stderr, "loca: %zu of the selected ids failed:\n", failed.size());
    for (const auto& [id, why] : failed) std::fprintf(stderr, "  id %zu: %s\n", id, cli::printable(why).c_str());
    return 1;
  }
  if (held.load() > 0) {
    std::fprintf(stderr,
                 "loca: %zu of the selected ids are held by another live process and not complete here: run the same "
                 "command again once it ends (exit code 3)\n",
                 held.load());
    return 3;
  }
  return 0;
}

int mountaincar_sweep(const cli::Parser& p, const std::vector<params::FieldFlag>& agent_flags) {
  // Refused, each for its own reason: what the sweep's blocks set, and the study's outputs.
  for (const auto& f : agent_flags)
    if (p.has(f.flag)) cli::fail("flag '" + f.flag + "' cannot be used with --sweep: a sweep's blocks set the parameters");
  const std::pair<const char*, const char*> refused[] = {
      {"--method", "a sweep's blocks name the methods"},
      {"--stochasticity", "a sweep's blocks set the stochasticity"},
      {"--tilings", "a sweep's blocks set the tile coding"},
      {"--tiles", "a sweep's blocks set the tile coding"},
      {"--runs", "a sweep's runs per setting are its file's 'runs'"},
      {"--csv", "a sweep writes each run's curve under --out; 'loca aggregate --csv' merges them"},
      {"--json", "a sweep writes each run's record under --out; 'loca aggregate --json' merges them"},
      {"--svg", "a sweep's curves are plotted by 'loca aggregate --svg'"},
      {"--heatmaps", "a sweep writes no heatmaps; run the study of a setting with --heatmaps"},
      {"--heatmap-run", "a sweep writes no heatmaps"},
      {"--heatmap-every", "a sweep writes no heatmaps"},
      {"--probes", "a sweep records no reward-model probes"},
      {"--probes-svg", "a sweep records no reward-model probes"},
      {"--probe-every", "a sweep records no reward-model probes"},
      {"--sarsa-baseline-steps", "the paper's Sarsa baseline is the study's, not a sweep run's"},
      {"--optimal-grid", "'loca aggregate --optimal-grid' computes the optimum"},
      {"--baseline-task-b", "the task-B baseline is the study's"},
      {"--baseline-csv", "the task-B baseline is the study's"}};
  for (const auto& [f, why] : refused)
    if (p.has(f)) cli::fail(std::string("flag '") + f + "' cannot be used with --sweep: " + why);
  return sweep_command(p, sweep_flag(p, std::nullopt), [&] {
    SweepRunOptions o;
    o.schedule = schedule_flags(p, mountaincar_schedule());
    o.schedule_overridden = p.has("--steps-per-phase");
    if (auto v = p.get("--eval-region")) o.eval_region = parse_enum_flag<EvalRegion>("--eval-region", *v);
    return o;
  });
}

/// How a report names the variant: nothing for the defaults, else e.g. " (raw state inputs)".
std::string nonlinear_variant_note(const NonlinearDynaParams& params) {
  std::vector<std::string> parts;
  if (params.q_network == QNetwork::shared) parts.emplace_back("one shared action-value network");
  if (params.inputs == StateInputs::raw) parts.emplace_back("raw state inputs");
  if (params.init == NetInit::paper_code) parts.emplace_back("the paper code's initialisation");
  std::string note;
  for (const auto& part : parts) note += (note.empty() ? " (" : "; ") + part;
  return note.empty() ? note : note + ")";
}

/// `loca nonlinear-diagnosis`: trains one run of the Figure-6 study (the same run, number for
/// number, as `loca mountaincar --method nonlinear-dyna-q` with the same seed) and prints every N
/// steps where its policy's shortfall comes from: the value function against the DP optimum, the
/// model's errors, and where the greedy policy goes from the evaluation box.
int nonlinear_diagnosis(const std::vector<std::string>& args) {
  std::vector<params::FieldFlag> agent_flags;
  params::add_fields(agent_flags, "", std::vector<std::pair<std::string, NonlinearDynaParams>>{});
  std::vector<cli::Flag> declared{{"--run", "R", "the run of the Figure-6 study to train, 0-based (default: 1)"},
                                  {"--seed", "S", "experiment seed (default: 1)"},
                                  {"--steps", "N", "training steps, at most the study's 3000000 (default: 1500000 = phase 1)"},
                                  {"--every", "N", "training steps between report lines (default: 100000)"}};
  for (const auto& f : params::declarations(agent_flags)) declared.push_back(f);
  cli::Parser p("nonlinear-diagnosis", "[flags]", declared);
  if (!p.parse(args)) return 0;
  const Schedule schedule = nonlinear_dyna_schedule();
  int run = 1;
  std::uint64_t seed = 1;
  long long steps = schedule.phase_end(0), every = 100000;
  if (auto v = p.get("--run")) run = static_cast<int>(cli::parse_integer("--run", *v, 0, 100000));
  if (auto v = p.get("--seed")) seed = cli::parse_unsigned("--seed", *v);
  if (auto v = p.get("--steps")) steps = cli::parse_integer("--steps", *v, 1, schedule.total_steps());
  if (auto v = p.get("--every")) every = cli::parse_integer("--every", *v, 1, schedule.total_steps());
  NonlinearDynaParams params;
  const std::string last = params::apply(p, params);
  params::validate(p, [&] { params.validate(); }, last);
  const double g = MountainCarLoCA::discount();
  Experiment exp(MountainCarLoCA(0.0, EvalRegion::paper),
                       NonlinearDynaQ<float>(Rng::stream(seed, static_cast<std::uint64_t>(run), Stream::initialisation), g, params),
                       schedule, seed, static_cast<std::uint64_t>(run));
  // Each phase's optimum (the DP grid of its task, and its optimal evaluation return), solved when
  // the phase is first reported.
  std::array<std::optional<MountainCarValueGrid>, 2> optimum;
  std::array<double, 2> best{};
  const auto solve = [&](std::size_t ph) {
    if (optimum[ph]) return;
    optimum[ph].emplace(0.0, schedule.phases[ph].task, 501, 501);
    best[ph] = mountaincar_optimal_return(0.0, schedule.phases[ph].task);
  };
  std::cout << "nonlinear Dyna Q" << nonlinear_variant_note(params)
            << ", run " << run << " of the Figure-6 study (seed " << seed << "), every " << every << " steps:\n"
            << "  eval: mean of the phase's last 10 evaluations, as a fraction of its optimum; last5: of its last 5 (the\n"
            << "        study's table takes the last 5 of each phase)\n"
            << "  q-V*: the value estimate (max over actions of q) minus the DP optimum of the phase's task, mean over an\n"
            << "        80 x 80 grid of the state box, and by band of V* (- where the band holds no state)\n"
            << "  model: RMS error of the predicted next state (normalised units), mean absolute errors of reward and\n"
            << "         termination probability, over the same grid and every action\n"
            << "  greedy: the greedy policy from 25 states of the evaluation box on the true dynamics: episodes that\n"
            << "          end in T1, in T2, in neither within 500 steps, and the mean length of all 25 (500 for\n"
            << "          one that does not end)\n";
  const std::vector<double> edges = mountaincar_value_bands();
  std::cout << "    step ph   eval  last5   q-V* |q-V*|  by V*:";
  for (std::size_t b = 0; b + 1 < edges.size(); ++b) {
    std::ostringstream band;
    band << '[' << edges[b] << ',' << edges[b + 1] << ')';
    std::cout << ' ' << std::setw(9) << band.str();
  }
  std::cout << "    dyn reward   term   T1 T2 none  steps\n" << std::flush;  // at once, also into a file
  Rng ties = Rng::stream(seed, static_cast<std::uint64_t>(run), Stream::user);
  while (exp.steps() < steps) {
    exp.run(std::min<long long>(every, steps - exp.steps()));
    const std::size_t ph = exp.steps() <= schedule.phase_end(0) ? 0 : 1;
    const auto& ev = exp.evaluations();
    double sum = 0.0, sum5 = 0.0;
    int n = 0;
    for (auto it = ev.rbegin(); it != ev.rend() && n < 10 && it->phase == static_cast<int>(ph) + 1; ++it, ++n) {
      sum += it->mean_return;
      if (n < 5) sum5 += it->mean_return;
    }
    solve(ph);
    const ValueError ve = mountaincar_value_error(exp.agent(), *optimum[ph], edges);
    const ModelError me = nonlinear_model_error(exp.agent(), schedule.phases[ph].task);
    int t1 = 0, t2 = 0, none = 0;
    double length = 0.0;
    const auto& box = MountainCarLoCA::paper_eval_box;
    for (int i = 0; i < 5; ++i)
      for (int j = 0; j < 5; ++j) {
        CarState s{box.x0 + (i + 0.5) * (box.x1 - box.x0) / 5, box.v0 + (j + 0.5) * (box.v1 - box.v0) / 5};
        int k = 0;
        Terminal end = Terminal::none;
        while (k < MountainCarLoCA::step_cap(Start::evaluation) && end == Terminal::none) {
          std::tie(s, end) = MountainCarLoCA::dynamics(s, exp.agent().greedy_action(s, ties));
          ++k;
        }
        t1 += end == Terminal::T1, t2 += end == Terminal::T2, none += end == Terminal::none;
        length += k;
      }
    // Every number after a space, so that no two columns can touch.
    const auto col = [](int width) { return std::setw(width - 1); };
    std::cout << std::fixed << std::setprecision(3) << std::setw(8) << exp.steps() << ' ' << col(3) << ph + 1 << ' '
              << col(7) << (n ? sum / n / best[ph] : std::nan("")) << ' ' << col(7)
              << (n ? sum5 / std::min(n, 5) / best[ph] : std::nan("")) << ' ' << col(7) << ve.mean_all << ' ' << col(7)
              << ve.mean_abs_all << "        ";
    for (std::size_t b = 0; b < ve.mean.size(); ++b) {
      std::cout << ' ' << col(10);
      if (ve.states[b]) std::cout << ve.mean[b];
      else std::cout << '-';
    }
    std::cout << std::setprecision(4) << ' ' << col(7) << me.dynamics_rms << ' ' << col(7) << me.reward_mae << ' ' << col(7)
              << me.termination_mae << ' ' << col(5) << t1 << ' ' << col(3) << t2 << ' ' << col(5) << none << ' ' << col(7)
              << std::setprecision(0) << length / 25 << '\n'
              << std::defaultfloat << std::flush;
  }
  return 0;
}

int aggregate(const std::vector<std::string>& args) {
  cli::Parser p("aggregate", "DIR [flags]",
                {{"--csv", "FILE", "write the learning curves of the best setting of each method and stochasticity"},
                 {"--svg", "FILE", "plot them (one file per stochasticity: FILE with _p<p> before the extension\n"
                                   "when there are several)"},
                 {"--json", "FILE", "write the selection: best setting per method and stochasticity"},
                 {"--sensitivity", "DIR", "write one plot per method, stochasticity and hyperparameter: the learning\n"
                                          "curves of the settings that differ from the best in that parameter only"},
                 {"--near-optimal", "F", "the verdict's threshold, and MountainCarLoCA's selection threshold on\n"
                                         "phase 1, relaxed by 0.1 when no setting meets it (default: 0.9;\n"
                                         "ReacherLoCA's rule admits settings above 80 % in phases 1 and 3)"},
                 {"--optimal-grid", "N", "nodes per side of the dynamic-programming grid (default: 1001)"},
                 {"--allow-missing", "", "let settings with fewer runs than their sweep asked for compete in the\n"
                                         "selection (they are reported either way)"}});
  std::vector<std::string> rest = args;
  std::string dir;
  if (!rest.empty() && rest[0].rfind("--", 0) != 0) {
    dir = rest[0];
    rest.erase(rest.begin());
  }
  if (!p.parse(rest)) return 0;
  if (dir.empty()) cli::fail("'aggregate' needs the folder of a sweep: loca aggregate DIR [flags]");
  SummaryOptions so;
  if (auto v = p.get("--near-optimal")) so.near_optimal = cli::parse_real("--near-optimal", *v, 0.1, 1.0);
  int grid = 1001;
  if (auto v = p.get("--optimal-grid")) grid = static_cast<int>(cli::parse_integer("--optimal-grid", *v, 11, 4001));
  if (auto v = p.get("--sensitivity")) {
    std::error_code ec;
    std::filesystem::create_directories(*v, ec);
    if (ec || !std::filesystem::is_directory(*v)) cli::fail("flag '--sensitivity': cannot create the folder '" + *v + "'");
  }
  if (!std::filesystem::is_directory(dir)) cli::fail("'aggregate': '" + dir + "' is not a folder");
  {  // the outputs' paths are checked before the records are read (--svg's per-p files share a folder)
    files::Outputs check;
    for (const char* flag : {"--csv", "--json", "--svg"})
      if (auto v = p.get(flag)) check.open(flag, *v);
  }
  const auto agg = aggregate_sweep(
      dir,
      [&](const std::string& method, double prob, EvalRegion region) {
        if (is_reacher_method(method)) {  // the reacher oracle, as `loca reacher` reports it
          const int episodes = ReacherStudy{}.oracle_episodes;
          return std::pair{reacher::oracle_return(Task::A, episodes, 1).mean,
                           reacher::oracle_return(Task::B, episodes, 1).mean};
        }
        return std::pair{mountaincar_optimal_return(prob, Task::A, region, grid),
                         mountaincar_optimal_return(prob, Task::B, region, grid)};
      },
      so, p.has("--allow-missing"));
  // Outputs are opened only now, so that a failed aggregation leaves earlier files as they were.
  files::Outputs outputs;
  files::OutputFile csv, json;
  std::vector<std::pair<double, files::OutputFile>> svgs;
  if (auto v = p.get("--csv")) csv = outputs.open("--csv", *v);
  if (auto v = p.get("--json")) json = outputs.open("--json", *v);
  if (auto v = p.get("--svg")) {  // a plot per stochasticity that has a selection
    const bool several = agg.optimal.size() > 1;
    for (const auto& entry : agg.optimal) {
      const double prob = entry.first;  // not a structured binding: clang 14 cannot capture one
      if (std::any_of(agg.best.begin(), agg.best.end(), [&](const auto& b) { return b.stochasticity == prob; }))
        svgs.emplace_back(prob, outputs.open("--svg", several ? with_suffix(*v, "_p" + io::number(prob)) : *v));
    }
  }
  io::write_aggregate_table(std::cout, agg);
  if (agg.best.empty())  // every setting lacks runs: nothing to write, and not a result (exit 1)
    throw std::runtime_error("aggregate: no setting could be selected: every setting under '" + dir +
                             "' lacks runs its sweep asked for (listed above); run the missing ids, or give "
                             "--allow-missing to select among the runs there are");
  if (csv) {
    io::write_aggregate_csv(csv.stream(), agg);
    csv.commit();
    std::cout << "learning curves of the best settings (CSV): " << csv.path() << '\n';
  }
  if (json) {
    io::write_aggregate_json(json.stream(), agg);
    json.commit();
    std::cout << "selection (JSON): " << json.path() << '\n';
  }
  for (auto& [prob, svg] : svgs) {
    io::write_svg(svg.stream(), io::aggregate_plot(agg, prob));
    svg.commit();
    std::cout << "plot (SVG): " << svg.path() << '\n';
  }
  if (auto v = p.get("--sensitivity")) {
    const auto files = io::write_sensitivity_plots(*v, agg);
    std::cout << "sensitivity plots: " << files << " files in " << *v << '\n';
  }
  return 0;
}

/// The hyperparameter flags of `loca mountaincar`: every field of the methods' parameter structs
/// (LinearSarsaParams, LinearDynaParams, NonlinearDynaParams), each method's defaults (the paper's
/// best per stochasticity, Table C.3) in the help.
std::vector<params::FieldFlag> mountaincar_agent_flags() {
  std::vector<params::FieldFlag> flags;
  for (const auto& m : mountaincar_all_methods()) {
    const auto by_p = [&](auto pick) {
      std::vector<std::pair<std::string, std::remove_cvref_t<decltype(pick(mountaincar_best_settings(m, 0.0)))>>> out;
      for (const double prob : {0.0, 0.3, 0.5}) out.emplace_back("p=" + io::number(prob), pick(mountaincar_best_settings(m, prob)));
      return out;
    };
    switch (mountaincar_method(m)) {
      case MountainCarMethod::sarsa_lambda:
        params::add_fields(flags, m, by_p([](const LinearMethod& s) { return s.sarsa; }));
        break;
      case MountainCarMethod::nonlinear_dyna_q:
        params::add_fields(flags, m, std::vector<std::pair<std::string, NonlinearDynaParams>>{});
        break;
      default: params::add_fields(flags, m, by_p([](const LinearMethod& s) { return s.dyna; }));
    }
  }
  return flags;
}

int mountaincar(const std::vector<std::string>& args) {
  const std::vector<params::FieldFlag> agent_flags = mountaincar_agent_flags();
  std::vector<cli::Flag> declared{
      {"--method", "M",
       enum_names_joined<MountainCarMethod>() + "|all,\n"
       "or a comma-separated list (default: all = the first three); nonlinear-dyna-q\n"
       "runs alone (defaults: 2 phases of 1500000 steps, 5 runs, stochasticity 0)"},
      {"--stochasticity", "P", "probability of a random action; a comma-separated list runs one study\n"
                               "per value (default: 0,0.3,0.5)"},
      {"--runs", "N", "independent runs per method (default: 10)"},
      {"--seed", "S", "experiment seed (default: 1)"},
      {"--threads", "T", "worker threads, 0 = one per hardware thread (default: 0)"},
      {"--steps-per-phase", "N", "training steps of each of the two phases (default: 2000000)"},
      {"--eval-interval", "N", "training steps between evaluations (default: 10000)"},
      {"--eval-episodes", "N", "episodes per evaluation (default: 10)"},
      {"--eval-region", "R", "paper|full: evaluation starts in [-0.2,-0.1]x[-0.01,0.01] or the\n"
                             "whole box (default: paper)"},
      {"--tilings", "K", "the linear methods: tilings of the tile coding; compiled in: " + paper_tile_configs_text() +
                         "\n(default: sarsa-lambda 10, the Dyna methods 5)"},
      {"--tiles", "N", "tiles per dimension; must match --tilings (default: sarsa-lambda 10, the Dyna\nmethods 14)"}};
  for (const auto& f : params::declarations(agent_flags)) declared.push_back(f);
  for (cli::Flag f : std::vector<cli::Flag>{
                 {"--baseline-task-b", "", "also train every method on task B from the whole state space for one\n"
                                           "phase (the paper's dashed baseline of Figure 6)"},
                 {"--baseline-csv", "FILE", "with --baseline-task-b: write the baseline's learning curves (one row\n"
                                            "per evaluation; its one phase, task B, is phase 1)"},
                 {"--sarsa-baseline-steps", "N", "steps per task of the paper's Sarsa baseline, 0 = none\n"
                                                 "(default: 2000000)"},
                 {"--optimal-grid", "N", "nodes per side of the dynamic-programming grid (default: 1001)"},
                 {"--csv", "FILE", "write the learning curves (one row per evaluation)"},
                 {"--json", "FILE", "write the summary"},
                 {"--svg", "FILE", "write the plot of the learning curves"},
                 {"--heatmaps", "DIR", "write heatmaps of one run at the end of each phase into DIR"},
                 {"--heatmap-run", "R", "with --heatmaps: the run they show (default: 0)"},
                 {"--heatmap-every", "N", "with --heatmaps: also every N training steps within a phase"},
                 {"--probes", "FILE", "write the reward-model probes of the Dyna methods (one row per probe)"},
                 {"--probes-svg", "FILE", "write the plot of the reward-model probes over training"},
                 {"--probe-every", "N", "training steps between reward-model probes, 0 = phase ends only\n"
                                        "(default: 100000)"},
                 {"--sweep", "paper|FILE", "run a hyperparameter sweep: the paper's grids or a sweep file\n"
                                           "(see README, 'Sweeps'); needs --out, or --count"},
                 {"--out", "DIR", "sweep: folder of the per-run result files"},
                 {"--count", "", "sweep: print the number of (setting, run) ids and exit"},
                 {"--id", "N|A-B", "sweep: run only id N, or ids A to B inclusive"},
                 {"--shard", "K/M", "sweep: run only the ids i with i mod M = K - 1 (K in 1..M)"},
                 {"--list", "", "sweep: print the selected ids with their settings and exit"},
                 {"--checkpoint-every", "N", "save each run's whole state every N training steps (a sweep: under\n"
                                             "--out; a study: under --checkpoint-dir)"},
                 {"--checkpoint-dir", "DIR", "study: folder of the runs' saved states (kept when complete)"},
                 {"--resume", "", "continue runs from their saved states (a complete one is reused)"},
                 {"--quiet", "", "no progress line on stderr"}})
    declared.push_back(f);
  cli::Parser p("mountaincar", "[flags]", declared);
  if (!p.parse(args)) return 0;
  if (p.has("--sweep")) {
    if (p.has("--checkpoint-dir"))
      cli::fail("flag '--checkpoint-dir' is for studies; a sweep keeps its runs' states under --out");
    return mountaincar_sweep(p, agent_flags);
  }
  for (const char* f : {"--out", "--count", "--id", "--shard", "--list"})
    if (p.has(f)) cli::fail(std::string("flag '") + f + "' needs --sweep");
  if (p.has("--baseline-csv") && !p.has("--baseline-task-b"))
    cli::fail("flag '--baseline-csv' needs '--baseline-task-b' (it writes the baseline's learning curves)");
  if ((p.has("--checkpoint-every") || p.has("--resume")) && !p.has("--checkpoint-dir"))
    cli::fail(std::string("flag '") + (p.has("--checkpoint-every") ? "--checkpoint-every" : "--resume") +
              "' needs '--checkpoint-dir DIR' (or --sweep)");
  if (p.has("--checkpoint-dir") && !p.has("--checkpoint-every"))
    cli::fail("flag '--checkpoint-dir' needs '--checkpoint-every N' (how often each run saves its state)");
  MountainCarStudy st;
  if (auto v = p.get("--method")) st.methods = parse_methods(*v, mountaincar_all_methods(), mountaincar_methods());
  const std::string nonlinear_name = to_string(MountainCarMethod::nonlinear_dyna_q);
  const bool nonlinear = std::find(st.methods.begin(), st.methods.end(), nonlinear_name) != st.methods.end();
  if (nonlinear && st.methods.size() > 1)
    cli::fail("flag '--method': nonlinear-dyna-q runs on a schedule of its own; run it without other methods");
  // A hyperparameter flag must set a field of a method that runs.
  for (const auto& f : agent_flags) {
    if (!p.has(f.flag)) continue;
    if (std::none_of(f.owners.begin(), f.owners.end(), [&](const std::string& o) {
          return std::find(st.methods.begin(), st.methods.end(), o) != st.methods.end();
        }))
      cli::fail("flag '" + f.flag + "' does not apply to " + detail::join(st.methods, ", ") + " (it sets a parameter of " +
                detail::join(f.owners, ", ") + ")");
  }
  for (const char* f : {"--tilings", "--tiles"})
    if (nonlinear && p.has(f)) cli::fail(std::string("flag '") + f + "' does not apply to nonlinear-dyna-q (it has no tile coding)");
  if (nonlinear) {
    st.schedule = nonlinear_dyna_schedule();
    st.runs = 5;
    st.sarsa_baseline_steps = 0;
  }
  std::vector<double> ps{0.0, 0.3, 0.5};
  if (nonlinear) ps = {0.0};
  if (auto v = p.get("--stochasticity")) {
    ps.clear();
    for (const auto& x : cli::split_list("--stochasticity", *v)) {
      ps.push_back(cli::parse_number("--stochasticity", x));
      check_flag("--stochasticity", [&] { MountainCarLoCA{ps.back()}; });
      if (std::count(ps.begin(), ps.end(), ps.back()) > 1)
        cli::fail("flag '--stochasticity' names " + io::number(ps.back()) + " twice (one study would overwrite the "
                  "other's files), got '" + *v + "'");
    }
  }
  if (auto v = p.get("--runs")) st.runs = static_cast<int>(cli::parse_integer("--runs", *v, 1, 100000));
  if (auto v = p.get("--seed")) st.seed = cli::parse_unsigned("--seed", *v);
  if (auto v = p.get("--threads")) st.threads = static_cast<int>(cli::parse_integer("--threads", *v, 0, 1024));
  if (p.has("--steps-per-phase") || p.has("--eval-interval") || p.has("--eval-episodes"))
    st.schedule = schedule_flags(p, st.schedule);
  {  // nonlinear Dyna Q's parameters do not depend on the stochasticity
    const std::string last = params::apply(p, st.nonlinear);
    if (nonlinear) params::validate(p, [&] { st.nonlinear.validate(); }, last);
  }
  if (auto v = p.get("--eval-region")) st.eval_region = parse_enum_flag<EvalRegion>("--eval-region", *v);
  if (auto v = p.get("--sarsa-baseline-steps"))
    st.sarsa_baseline_steps = cli::parse_integer("--sarsa-baseline-steps", *v, 0, 1000000000000LL);
  if (auto v = p.get("--optimal-grid")) st.optimal_grid = static_cast<int>(cli::parse_integer("--optimal-grid", *v, 11, 4001));
  // --tilings and --tiles pick one of the tile codings compiled in (paper_tile_configs).
  std::optional<TileConfig> coding;
  const std::string codings = paper_tile_configs_text();
  if (auto v = p.get("--tilings")) {
    const auto k = cli::parse_integer("--tilings", *v, 1, 1000);
    const auto it = std::find_if(paper_tile_configs.begin(), paper_tile_configs.end(),
                                 [&](const TileConfig& c) { return c.tilings == k; });
    if (it == paper_tile_configs.end())
      cli::fail("flag '--tilings' must name a tile coding compiled in (" + codings + "), got '" + *v + "'");
    coding = *it;
  }
  if (auto v = p.get("--tiles")) {
    const int n = static_cast<int>(cli::parse_integer("--tiles", *v, 1, 1000));
    const auto it = std::find_if(paper_tile_configs.begin(), paper_tile_configs.end(),
                                 [&](const TileConfig& c) { return c.tiles == n; });
    if (it == paper_tile_configs.end() || (coding && it->tilings != coding->tilings))
      cli::fail("flag '--tiles' must name a tile coding compiled in (" + codings + ")" +
                (coding ? " with --tilings " + std::to_string(coding->tilings) : std::string()) + ", got '" + *v + "'");
    coding = *it;
  }
  if (auto v = p.get("--probe-every")) st.probe_every = cli::parse_integer("--probe-every", *v, 0, 1000000000000LL);
  // The output files of every stochasticity, checked before anything runs (an earlier file is
  // replaced only when its study is complete).
  struct StudyOutputs {
    files::OutputFile csv, json, svg, probes, probes_svg, baseline_csv;
  };
  files::Outputs outputs;
  auto open_all = [&](const std::string& suffix) {
    StudyOutputs o;
    for (auto [flag, file] : {std::pair{"--baseline-csv", &o.baseline_csv}, std::pair{"--probes", &o.probes},
                              std::pair{"--probes-svg", &o.probes_svg}, std::pair{"--csv", &o.csv},
                              std::pair{"--json", &o.json}, std::pair{"--svg", &o.svg}})
      if (auto v = p.get(flag)) *file = outputs.open(flag, with_suffix(*v, suffix));
    return o;
  };
  for (const char* f : {"--heatmap-run", "--heatmap-every"})
    if (p.has(f) && !p.has("--heatmaps")) cli::fail(std::string("flag '") + f + "' needs '--heatmaps DIR'");
  if (auto v = p.get("--heatmaps")) {
    std::error_code ec;
    std::filesystem::create_directories(*v, ec);
    if (ec || !std::filesystem::is_directory(*v)) cli::fail("flag '--heatmaps': cannot create the folder '" + *v + "'");
    st.heatmap_dir = *v;
    if (auto r = p.get("--heatmap-run")) st.heatmap_run = static_cast<int>(cli::parse_integer("--heatmap-run", *r, 0, st.runs - 1));
    if (auto e = p.get("--heatmap-every")) st.heatmap_every = cli::parse_integer("--heatmap-every", *e, 1, 1000000000000LL);
    files::remove_stale_temporaries(*v, false);
  }
  if (auto v = p.get("--checkpoint-dir")) {
    std::error_code ec;
    std::filesystem::create_directories(*v, ec);
    if (ec || !std::filesystem::is_directory(*v)) cli::fail("flag '--checkpoint-dir': cannot create the folder '" + *v + "'");
    st.checkpoint_dir = *v;
    files::remove_stale_temporaries(*v, false);
    st.checkpoint_every = cli::parse_integer("--checkpoint-every", *p.get("--checkpoint-every"), 1, 1000000000000LL);
    st.resume = p.has("--resume");
  }
  // One study per stochasticity: each linear method starts from the paper's best for p and takes
  // the flags of its struct's fields; all are validated before any output file is opened (and
  // truncated), an error under the flag of the field it names.
  std::vector<MountainCarStudy> studies;
  for (double prob : ps) {
    st.stochasticity = prob;
    st.settings.clear();
    for (const auto& m : st.methods) {
      if (mountaincar_method(m) == MountainCarMethod::nonlinear_dyna_q) continue;
      LinearMethod s = mountaincar_best_settings(m, prob);
      if (coding) s.coding = *coding;
      with_method_params(m, s, st.nonlinear, [&](auto& q) {
        const std::string last = params::apply(p, q);
        params::validate(p, [&] { q.validate(); }, last);
      });
      st.settings[m] = s;
    }
    st.validate();
    studies.push_back(st);
  }
  std::vector<StudyOutputs> outs;
  for (double prob : ps) outs.push_back(open_all(ps.size() > 1 ? "_p" + io::number(prob) : ""));
  for (std::size_t k = 0; k < studies.size(); ++k) {
    st = studies[k];
    const double prob = st.stochasticity;
    auto& [csv, json, svg, probes, probes_svg, baseline_csv] = outs[k];
    std::printf("MountainCarLoCA, stochasticity %g, discount %g, evaluation region %s; %d run%s per method, seed %llu\n",
                prob, MountainCarLoCA::discount(), to_string(st.eval_region), st.runs, st.runs == 1 ? "" : "s",
                static_cast<unsigned long long>(st.seed));
    for (const auto& m : st.methods) {
      const auto all = [](std::string_view) { return true; };
      if (mountaincar_method(m) == MountainCarMethod::nonlinear_dyna_q) {
        std::printf("  %-22s 4x64 tanh networks%s\n%s", m.c_str(), nonlinear_variant_note(st.nonlinear).c_str(),
                    params::listing(st.nonlinear, all, "    ").c_str());
        continue;
      }
      const LinearMethod s = st.settings_of(m);
      std::printf("  %-22s %d tilings of %dx%d\n", m.c_str(), s.coding.tilings, s.coding.tiles, s.coding.tiles);
      with_method_params(m, s, st.nonlinear, [&](const auto& q) { std::printf("%s", params::listing(q, all, "    ").c_str()); });
    }
    std::fflush(stdout);
    // The task-B baseline runs after the study: one phase as long as the study's last, per run.
    const std::int64_t baseline_steps = p.has("--baseline-task-b") ? static_cast<std::int64_t>(st.methods.size()) * st.runs *
                                                                         st.schedule.phases.back().steps
                                                                   : 0;
    st.progress_after = baseline_steps;
    auto result = run_mountaincar_study(st, progress_stream(p));
    std::optional<MountainCarStudyResult> baseline;
    if (p.has("--baseline-task-b")) {
      // The baseline can take as long as the study: show the study's table now, so that a run
      // stopped during the baseline has not lost it.
      std::printf("before the task-B baseline (%zu run%s in %.1f s):\n", result.study.runs.size(),
                result.study.runs.size() == 1 ? "" : "s", result.study.seconds);
      io::write_table(std::cout, result.study);
      std::printf("\n");
      std::fflush(stdout);
      MountainCarStudy b = st;
      b.schedule.phases = {Phase{Task::B, Start::phase3, st.schedule.phases.back().steps}};
      b.sarsa_baseline_steps = 0;
      b.heatmap_dir.clear();
      b.progress_before = static_cast<std::int64_t>(st.methods.size()) * st.runs * st.schedule.total_steps() +
                          (st.sarsa_baseline_steps > 0 ? 2 * st.sarsa_baseline_steps : 0);
      b.progress_after = 0;
      baseline = run_mountaincar_study(b, progress_stream(p));
      add_task_b_baseline(result.study, baseline->study);
    }
    std::printf("optimal return (dynamic programming, %dx%d grid): task A %.4f, task B %.4f\n", st.optimal_grid,
                st.optimal_grid, result.study.optimal_a, result.study.optimal_b);
    if (st.sarsa_baseline_steps > 0)
      std::printf("paper's baseline (best greedy return of Sarsa(lambda) trained %lld steps per task): task A %.4f, task B %.4f\n",
                  static_cast<long long>(st.sarsa_baseline_steps), result.sarsa_baseline_a, result.sarsa_baseline_b);
    std::printf("%zu run%s in %.1f s\n\n", result.study.runs.size(), result.study.runs.size() == 1 ? "" : "s",
                result.study.seconds);
    std::fflush(stdout);
    finish_study(result.study, csv, json, svg, "MountainCarLoCA, stochasticity " + io::number(prob));
    if (baseline) {
      std::printf("\ntask-B baseline: every method trained on task B from the whole state space for %lld steps\n",
                  static_cast<long long>(st.schedule.phases.back().steps));
      io::write_table(std::cout, baseline->study);
      if (baseline_csv) {
        io::write_csv(baseline_csv.stream(), baseline->study.runs);
        baseline_csv.commit();
        std::cout << "task-B baseline's learning curves (CSV): " << baseline_csv.path() << '\n';
      }
    }
    const bool has_probes = std::any_of(result.study.runs.begin(), result.study.runs.end(),
                                        [](const RunResult& r) { return !r.probes.empty(); });
    if (has_probes && (nonlinear || probes || probes_svg)) {
      std::printf("\nreward model at the states from which an action enters T1 / T2 (mean of max_a b(s, a)):\n");
      io::write_probe_table(std::cout, result.study.runs);
    }
    if (probes) {
      io::write_probe_csv(probes.stream(), result.study.runs);
      probes.commit();
      std::cout << "reward-model probes (CSV): " << probes.path() << '\n';
    }
    if (probes_svg) {
      io::write_svg(probes_svg.stream(),
                          io::probe_plot(result.study, "MountainCarLoCA, stochasticity " + io::number(prob) +
                                                                 ": reward model at T1's and T2's states"));
      probes_svg.commit();
      std::cout << "reward-model probes (SVG): " << probes_svg.path() << '\n';
    }
    if (!result.heatmap_files.empty())
      std::printf("heatmaps: %zu files in %s\n", result.heatmap_files.size(), st.heatmap_dir.c_str());
    std::printf("\n");
  }
  return 0;
}

/// The agent flags of `loca reacher --method`: every hyperparameter of PlaNetParams and
/// DreamerV2Params (their fields()), with each agent's defaults per configuration and variant.
std::vector<params::FieldFlag> reacher_agent_flags() {
  std::vector<params::FieldFlag> flags;
  const auto configs = [](auto make) {
    using P = decltype(make(DeepConfig::cpu, ReplayMode::keep));
    std::vector<std::pair<std::string, P>> out;
    for (const DeepConfig c : {DeepConfig::cpu, DeepConfig::paper})
      for (const ReplayMode m : {ReplayMode::keep, ReplayMode::reset})
        out.emplace_back(std::string(to_string(c)) + " " + to_string(m), make(c, m));
    return out;
  };
  params::add_fields(flags, "planet", configs([](DeepConfig c, ReplayMode m) {
                       return c == DeepConfig::paper ? planet_paper_params(m) : planet_cpu_params(m);
                     }));
  params::add_fields(flags, "dreamerv2", configs([](DeepConfig c, ReplayMode m) {
                       return c == DeepConfig::paper ? dreamerv2_paper_params(m) : dreamerv2_cpu_params(m);
                     }));
  return flags;
}

/// --report: each run's decisions in its saved state and, per phase so far, the mean of its last
/// (up to 5) evaluations as a fraction of the oracle of its task; then the reward-model probes of
/// the phases ended.
void print_reacher_report(const ReacherStudy& st, const ReacherStudyResult& result) {
  const StudyResult& r = result.study;
  const Schedule& sched = st.schedule;
  const int window = r.summary_options.window;
  std::printf("where the runs stand, from their saved states in %s (nothing trained, no file written);\n"
              "per phase, the mean of its last %d evaluations as a fraction of the oracle (task A %.1f, task B %.1f):\n",
              st.checkpoint_dir.c_str(), window, r.optimal_a, r.optimal_b);
  std::printf("%-16s %4s %10s %10s", "method", "run", "decisions", "of");
  for (std::size_t ph = 0; ph < sched.phases.size(); ++ph)
    std::printf(" %9s", ("phase " + std::to_string(ph + 1) + " " + to_string(sched.phases[ph].task)).c_str());
  std::printf("\n");
  for (std::size_t i = 0; i < r.runs.size(); ++i) {
    const RunResult& run = r.runs[i];
    std::printf("%-16s %4d", run.method.c_str(), run.run);
    if (result.saved_steps[i] < 0) {
      std::printf("  not started (no saved state)\n");
      continue;
    }
    std::printf(" %10lld %10lld", static_cast<long long>(result.saved_steps[i]), static_cast<long long>(sched.total_steps()));
    for (std::size_t ph = 0; ph < sched.phases.size(); ++ph) {
      const double end = stats::phase_end_return(run.evaluations, static_cast<int>(ph) + 1, window);  // NaN: not reached
      if (std::isnan(end)) std::printf(" %9s", "-");
      else std::printf(" %9.3f", end / (sched.phases[ph].task == Task::A ? r.optimal_a : r.optimal_b));
    }
    std::printf("\n");
  }
  if (std::any_of(r.runs.begin(), r.runs.end(), [](const RunResult& run) { return !run.probes.empty(); })) {
    std::printf("reward model at the phase ends so far, per physics step over T1's / T2's reward discs, the arm at rest\n"
                "(mean; share of T2's >= half its reward):\n");
    std::fflush(stdout);
    io::write_probe_table(std::cout, r.runs);
  }
}

/// `loca reacher --method planet|dreamerv2 [flags]`: the PlaNet and DreamerV2 studies of
/// Figure 3 (Section 4, Appendix B).
int reacher_study(const std::vector<std::string>& args) {
  const std::vector<params::FieldFlag> agent_flags = reacher_agent_flags();
  std::vector<cli::Flag> declared{
      {"--method", "M", "planet|dreamerv2"},
      {"--config", "C", "cpu|paper|pixels: state observations and the CPU networks and schedule,\n"
                        "pixels with the paper's, or pixels with the CPU's (and the cpu defaults\n"
                        "below, but PlaNet's wider RSSM and both agents' longer phases)\n"
                        "(default: cpu)"},
      {"--buffer", "B", "keep|reset|both: the replay variants (default: both)"},
      {"--runs", "N", "independent runs per variant (default: 5)"},
      {"--seed", "S", "experiment seed (default: 1)"},
      {"--threads", "T", "worker threads, 0 = one per hardware thread (default: 0)"}};
  for (const auto& f : params::declarations(agent_flags)) declared.push_back(f);
  for (cli::Flag f : std::vector<cli::Flag>{
           {"--steps-per-phase", "N", "training decisions of every phase"},
           {"--phase-steps", "N1,N2,N3", "training decisions of the three phases (defaults: planet cpu and\n"
                                         "pixels 250000,210000,210000, paper 150000,125000,125000; dreamerv2\n"
                                         "cpu 150000,75000,150000, pixels 250000,125000,250000, paper\n"
                                         "500000,250000,500000)"},
           {"--phase3-steps", "N", "training decisions of phase 3 alone (Figure B.3 runs it longer)"},
           {"--eval-interval", "N", "training decisions between evaluations (default: 5000; dreamerv2\n"
                                    "paper 25000)"},
           {"--eval-episodes", "N", "episodes per evaluation (default: 5)"},
           {"--oracle-episodes", "N", "evaluation starts of the oracle behind the fractions (default: 1000)"},
           {"--csv", "FILE", "write the learning curves (one row per evaluation)"},
           {"--json", "FILE", "write the summary"},
           {"--svg", "FILE", "write the plot of the learning curves"},
           {"--heatmaps", "DIR", "write the reward model of run 0 over finger positions at each phase end"},
           {"--behaviour", "DIR", "dreamerv2: after each run, probe its actor, critic and reward model in\n"
                                  "the last phase's task (where its episodes end; the model's return of\n"
                                  "them and of the oracle's; the critic on T1 and T2; imagination from T2\n"
                                  "under zero torque and under the actor); a CSV per run in DIR"},
           {"--extend", "N", "after each run's end (its final state, with --resume), N more decisions\n"
                             "of the last phase, not saved: an intervention on finished runs"},
           {"--add-oracle-episodes", "K", "dreamerv2, with --extend: first, K episodes of the oracle in the last\n"
                                          "phase's task join the replay buffer"},
           {"--extend-actor-entropy", "X", "dreamerv2, with --extend: the actor's entropy weight eta while extending"},
           {"--sweep", "paper|FILE", "run a hyperparameter sweep: the method's grid (Appendix B) or a sweep\n"
                                     "file of its keep / reset blocks; needs --out, or --count"},
           {"--out", "DIR", "sweep: folder of the per-run result files"},
           {"--count", "", "sweep: print the number of (setting, run) ids and exit"},
           {"--id", "N|A-B", "sweep: run only id N, or ids A to B inclusive"},
           {"--shard", "K/M", "sweep: run only the ids i with i mod M = K - 1 (K in 1..M)"},
           {"--list", "", "sweep: print the selected ids with their settings and exit"},
           {"--checkpoint-every", "N", "save each run's whole state every N training decisions (a sweep:\n"
                                       "under --out; a study: under --checkpoint-dir)"},
           {"--checkpoint-dir", "DIR", "study: folder of the runs' saved states (kept when complete); variants\n"
                                       "whose settings agree but for the replay share phase 1 there"},
           {"--resume", "", "continue runs from their saved states (a complete one is reused)"},
           {"--reschedule", "", "study, with --resume: a run saved under another schedule goes on under\n"
                                "this command's (--phase-steps), as if it had been its schedule from the\n"
                                "start; only the phase it is in and later ones may change their lengths,\n"
                                "or the phase just ended, from a state saved at its end (a keep run's\n"
                                ".phase1.state copied over its .state)"},
           {"--report", "", "study: train nothing; print where each run stands from its saved state\n"
                            "in --checkpoint-dir (its decisions and evaluations so far); no file or\n"
                            "folder is written but --report-csv (--csv, --json, --svg are ignored)"},
           {"--report-csv", "FILE", "with --report: the evaluations so far from the saved states, as the\n"
                                    "study's CSV"},
           {"--quiet", "", "no progress line on stderr"}})
    declared.push_back(f);
  cli::Parser p("reacher", "--method planet|dreamerv2 [flags]", declared);
  if (!p.parse(args)) return 0;
  const auto method = p.get("--method");
  if (!method) cli::fail("flag '--method' is required: planet or dreamerv2 (or use a subcommand: simulate, render, episode)");
  ReacherStudy st;
  st.method = parse_enum_flag<DeepMethod>("--method", *method);
  const bool dreamer = st.method == DeepMethod::dreamerv2;
  const std::string agent = to_string(st.method);
  if (auto v = p.get("--config")) st.config = parse_enum_flag<DeepConfig>("--config", *v);
  const bool paper = st.config == DeepConfig::paper;
  st.set_defaults();
  if (dreamer)
    st.schedule = paper ? dreamerv2_schedule() : st.config == DeepConfig::pixels ? dreamerv2_pixel_schedule() : dreamerv2_cpu_schedule();
  else if (paper) st.schedule = planet_schedule();
  else if (st.config == DeepConfig::pixels) st.schedule = planet_pixel_schedule();
  for (const auto& f : agent_flags)  // a flag of the other agent's fields only
    if (p.has(f.flag) && std::find(f.owners.begin(), f.owners.end(), agent) == f.owners.end())
      cli::fail("flag '" + f.flag + "' is " + (dreamer ? "PlaNet" : "DreamerV2") + "'s: it cannot be used with --method " + agent);
  for (const char* f : {"--out", "--count", "--id", "--shard", "--list"})
    if (p.has(f) && !p.has("--sweep")) cli::fail(std::string("flag '") + f + "' needs --sweep");
  if (auto v = p.get("--buffer")) {
    const std::string b = cli::parse_choice("--buffer", *v, {"keep", "reset", "both"});
    if (b != "both") st.variants = {parse_enum_flag<ReplayMode>("--buffer", b)};
  }
  if (auto v = p.get("--runs")) st.runs = static_cast<int>(cli::parse_integer("--runs", *v, 1, 100000));
  if (auto v = p.get("--seed")) st.seed = cli::parse_unsigned("--seed", *v);
  if (auto v = p.get("--threads")) st.threads = static_cast<int>(cli::parse_integer("--threads", *v, 0, 1024));
  if (p.has("--sweep")) {
    // Refused before the agent flags' values are read, each for its own reason.
    const auto& swept = reacher_swept_parameters(st.method);
    const std::string owner = dreamer ? DreamerV2Params::struct_name : PlaNetParams::struct_name;
    for (const auto& name : swept)
      if (const std::string f = params::flag_of(owner, name); p.has(f))
        cli::fail("flag '" + f + "' cannot be used with --sweep: the sweep sets " + name + " (merge its results with 'loca aggregate')");
    const std::pair<const char*, const char*> refused[] = {
        {"--buffer", "each block of a sweep is one replay variant"},
        {"--runs", "a sweep's runs per setting are its file's 'runs'"},
        {"--csv", "a sweep writes each run's curve under --out; 'loca aggregate --csv' merges them"},
        {"--json", "a sweep writes each run's record under --out; 'loca aggregate --json' merges them"},
        {"--svg", "a sweep's curves are plotted by 'loca aggregate --svg'"},
        {"--heatmaps", "a sweep writes no heatmaps; run the study of a setting with --heatmaps"},
        {"--behaviour", "a sweep writes no probes; run the study of a setting with --behaviour"},
        {"--checkpoint-dir", "a sweep keeps its runs' states under --out"},
        {"--oracle-episodes", "the oracle is loca aggregate's, over 1000 starts"},
        {"--phase3-steps", "give a sweep's schedule with --phase-steps"},
        {"--extend", "extend a study's finished runs"},
        {"--add-oracle-episodes", "add them to a study's finished runs with --extend"},
        {"--extend-actor-entropy", "set it for a study's finished runs with --extend"},
        {"--report", "list a sweep's ids with --list; 'loca aggregate' merges the finished runs"},
        {"--reschedule", "a sweep's runs keep the schedule of their records"}};
    for (const auto& [f, why] : refused)
      if (p.has(f)) cli::fail(std::string("flag '") + f + "' cannot be used with --sweep: " + why);
  }
  // Every agent flag is applied to both variants' parameters, then each set validates them
  // together (PlaNet's top and candidates depend on each other): an error of a field's range is
  // reported under that field's flag, any other under the last agent flag given.
  std::string last_agent_flag;
  for (std::size_t m = 0; m < 2; ++m) {
    const std::string last = dreamer ? params::apply(p, st.dreamer[m]) : params::apply(p, st.planet[m]);
    if (!last.empty()) last_agent_flag = last;
  }
  for (std::size_t m = 0; m < 2; ++m)
    params::validate(p, [&] { dreamer ? st.dreamer[m].validate() : st.planet[m].validate(); },
                     last_agent_flag.empty() ? "--config" : last_agent_flag);
  if (p.has("--sweep")) {
    return sweep_command(p, sweep_flag(p, st.method), [&] {
      SweepRunOptions o;
      for (std::size_t m = 0; m < 2; ++m) o.reacher[m] = {st.config, st.planet[m], st.dreamer[m]};
      o.schedule = schedule_flags(p, st.schedule);
      o.schedule_overridden = p.has("--steps-per-phase") || p.has("--phase-steps");
      return o;
    });
  }
  st.schedule = schedule_flags(p, st.schedule);
  if (auto v = p.get("--phase3-steps")) st.schedule.phases.at(2).steps = cli::parse_integer("--phase3-steps", *v, 1, 1000000000000LL);
  if (auto v = p.get("--oracle-episodes"))
    st.oracle_episodes = static_cast<int>(cli::parse_integer("--oracle-episodes", *v, 1, 1000000));
  if ((p.has("--checkpoint-every") || p.has("--resume")) && !p.has("--checkpoint-dir"))
    cli::fail(std::string("flag '") + (p.has("--checkpoint-every") ? "--checkpoint-every" : "--resume") +
              "' needs '--checkpoint-dir DIR'");
  if (p.has("--checkpoint-dir") && !p.has("--checkpoint-every") && !p.has("--report"))
    cli::fail("flag '--checkpoint-dir' needs '--checkpoint-every N' (how often each run saves its state)");
  if (p.has("--report") && !p.has("--checkpoint-dir"))
    cli::fail("flag '--report' needs '--checkpoint-dir DIR' (the folder of the runs' saved states)");
  if (p.has("--report") && p.has("--extend"))
    cli::fail("flag '--extend' cannot be used with --report: an extension is not saved (the report reads the saved states)");
  if (p.has("--report-csv") && !p.has("--report"))
    cli::fail("flag '--report-csv' needs '--report' (a study's own curves go to --csv)");
  const bool report = p.has("--report");  // reads the states: creates, cleans and writes nothing but --report-csv
  files::Outputs outputs;
  files::OutputFile csv, json, svg, report_csv;
  if (auto v = p.get("--csv"); v && !report) csv = outputs.open("--csv", *v);
  if (auto v = p.get("--report-csv")) report_csv = outputs.open("--report-csv", *v);
  if (auto v = p.get("--json"); v && !report) json = outputs.open("--json", *v);
  if (auto v = p.get("--svg"); v && !report) svg = outputs.open("--svg", *v);
  if (p.has("--behaviour") && !dreamer) cli::fail("flag '--behaviour' is DreamerV2's: it cannot be used with --method planet");
  if (auto v = p.get("--extend")) st.extend = cli::parse_integer("--extend", *v, 1, 1000000000000LL);
  if (p.has("--extend") && p.has("--heatmaps"))
    cli::fail("flag '--heatmaps' cannot be used with --extend: the maps are the study's phase ends (run it without --extend)");
  for (const char* f : {"--add-oracle-episodes", "--extend-actor-entropy"}) {
    if (!p.has(f)) continue;
    if (!dreamer) cli::fail(std::string("flag '") + f + "' is DreamerV2's: it cannot be used with --method planet");
    if (!p.has("--extend")) cli::fail(std::string("flag '") + f + "' needs '--extend N' (the decisions it applies to)");
  }
  if (auto v = p.get("--add-oracle-episodes"))
    st.added_oracle_episodes = static_cast<int>(cli::parse_integer("--add-oracle-episodes", *v, 0, 100000));
  if (auto v = p.get("--extend-actor-entropy")) st.extend_actor_entropy = cli::parse_real("--extend-actor-entropy", *v, 0, 100);
  for (auto [flag, dir] : {std::pair{"--heatmaps", &st.heatmap_dir}, std::pair{"--checkpoint-dir", &st.checkpoint_dir},
                           std::pair{"--behaviour", &st.behaviour_dir}}) {
    const auto v = p.get(flag);
    if (!v) continue;
    if (report) {
      if (std::string(flag) == "--checkpoint-dir" && !std::filesystem::is_directory(*v))
        cli::fail("flag '--checkpoint-dir': no folder '" + *v + "' (--report reads the runs' saved states there)");
      *dir = *v;
      continue;
    }
    std::error_code ec;
    std::filesystem::create_directories(*v, ec);
    if (ec || !std::filesystem::is_directory(*v)) cli::fail(std::string("flag '") + flag + "': cannot create the folder '" + *v + "'");
    *dir = *v;
    files::remove_stale_temporaries(*v, false);
  }
  if (p.has("--checkpoint-dir")) {
    if (auto v = p.get("--checkpoint-every")) st.checkpoint_every = cli::parse_integer("--checkpoint-every", *v, 1, 1000000000000LL);
    st.resume = p.has("--resume");
    st.report = report;
  }
  if (p.has("--reschedule") && !p.has("--resume"))
    cli::fail("flag '--reschedule' needs '--resume' (it applies to the runs' saved states)");
  st.reschedule = p.has("--reschedule");
  st.validate();
  std::printf("ReacherLoCA, %s, %s configuration (%s observations); %d run%s per variant, seed %llu\n",
              dreamer ? "DreamerV2" : "PlaNet", to_string(st.config), st.config == DeepConfig::cpu ? "state" : "64x64 pixel", st.runs,
              st.runs == 1 ? "" : "s",
              static_cast<unsigned long long>(st.seed));
  // The hyperparameters: those the variants set apart (Figure 3 draws each variant's best) per
  // variant, then the others once.
  const auto print_fields = [&](const auto& of) {  // of(mode): the variant's parameters
    const auto same = [&](std::string_view name) {
      for (const auto m : st.variants)
        if (params::value_of(of(m), name) != params::value_of(of(st.variants.front()), name)) return false;
      return true;
    };
    for (const auto m : st.variants)
      std::printf("%s", params::listing(of(m), [&](std::string_view n) { return !same(n); },
                                        "  " + reacher_method_name(st.method, m) + ": ").c_str());
    std::printf("%s", params::listing(of(st.variants.front()), same, "  ").c_str());
  };
  if (dreamer) print_fields([&](ReplayMode m) { return st.dreamer_params(m); });
  else print_fields([&](ReplayMode m) { return st.planet_params(m); });
  std::fflush(stdout);
  auto result = run_reacher_study(st, progress_stream(p));
  if (st.report) {
    print_reacher_report(st, result);
    if (report_csv) {  // the curves so far: each saved run's evaluations
      io::write_csv(report_csv.stream(), result.study.runs);
      report_csv.commit();
      std::cout << "learning curves so far (CSV): " << report_csv.path() << '\n';
    }
    return 0;
  }
  std::printf("oracle return (planner on the true simulator, %d evaluation starts): task A %.1f, task B %.1f\n",
              st.oracle_episodes, result.study.optimal_a, result.study.optimal_b);
  std::printf("%zu run%s in %.1f s\n", result.study.runs.size(), result.study.runs.size() == 1 ? "" : "s",
              result.study.seconds);
  if (!result.shared_phase1.empty()) {
    std::string runs;
    for (const int r : result.shared_phase1) runs += (runs.empty() ? "" : ", ") + std::to_string(r);
    std::printf("%s run%s %s went on from %s's state at the end of phase 1 (the variants' settings agree but for the "
                "replay, which acts from phase 2 on)\n",
                reacher_method_name(st.method, ReplayMode::reset).c_str(), result.shared_phase1.size() == 1 ? "" : "s",
                runs.c_str(), reacher_method_name(st.method, ReplayMode::keep).c_str());
  }
  for (std::size_t r = 0; r < result.phase1_notes.size(); ++r)
    if (!result.phase1_notes[r].empty())
      std::printf("%s run %zu: %s\n", reacher_method_name(st.method, ReplayMode::reset).c_str(), r, result.phase1_notes[r].c_str());
  std::printf("\n");
  std::fflush(stdout);
  finish_study(result.study, csv, json, svg,
               std::string("ReacherLoCA, ") + (dreamer ? "DreamerV2" : "PlaNet") + " (" + to_string(st.config) + ")");
  std::printf("\nreward model per physics step over T1's / T2's reward discs, the arm at rest (mean; share of T2's >= half its reward):\n");
  io::write_probe_table(std::cout, result.study.runs);
  if (!result.heatmap_files.empty())
    std::printf("heatmaps: %zu files in %s\n", result.heatmap_files.size(), st.heatmap_dir.c_str());
  if (!result.behaviour.empty()) {
    std::printf("\nbehaviour at the end, task %s, %g evaluation starts (returns discounted by gamma; value: the critic):\n",
                to_string(st.schedule.phases.back().task), result.behaviour.front().starts);
    std::printf("%-16s %4s %7s %7s %6s %6s %9s %9s %9s %9s %7s %7s %7s %7s %6s %6s %6s %6s\n", "method", "run", "actor", "oracle",
                "on T1", "on T2", "true act", "model act", "true orc", "model orc", "V start", "V T1", "V T2", "stay T2", "sd",
                "sat", "buf T1", "buf T2");
    for (const auto& b : result.behaviour)
      std::printf("%-16s %4d %7.1f %7.1f %6.2f %6.2f %9.2f %9.2f %9.2f %9.2f %7.2f %7.2f %7.2f %7.2f %6.3f %6.2f %6.3f %6.3f\n",
                  b.method.c_str(), b.run, b.actor_return, b.oracle_return, b.actor_t1, b.actor_t2, b.true_actor, b.model_actor,
                  b.true_oracle, b.model_oracle, b.value_start, b.value_t1, b.value_t2, b.stays_t2, b.sd, b.saturated,
                  b.replay_t1, b.replay_t2);
    std::printf("\nimagined from T2 at rest (the prior, %d decisions): reward per decision (true beside it) and lambda-return,\n"
                "under the actor's samples, (1 - s) times them, and zero torque (stay); the actor's action there (tanh of its mean):\n",
                st.dreamer_params(st.variants.front()).horizon);
    std::printf("%-16s %4s %8s %8s %8s %8s %8s %8s %8s %8s %8s %8s %8s\n", "method", "run", "r stay", "true", "r actor", "true",
                "R actor", "R s=1/4", "R s=1/2", "R s=3/4", "R stay", "a1 on T2", "a2 on T2");
    for (const auto& b : result.behaviour)
      std::printf("%-16s %4d %8.2f %8.2f %8.2f %8.2f %8.1f %8.1f %8.1f %8.1f %8.1f %8.3f %8.3f\n", b.method.c_str(), b.run,
                  b.imagined_stay_t2, b.true_stay_t2, b.imagined_actor_t2, b.true_actor_t2, b.return_actor_t2, b.return_t2_s25,
                  b.return_t2_s50, b.return_t2_s75, b.return_stay_t2, b.action_t2_1, b.action_t2_2);
  }
  return 0;
}


/// The program: a command and its flags; the exit code (2: a usage error or bad input, 1: a
/// failure while running).
int run(int argc, char** argv) {
  std::vector<std::string> args(argv + 1, argv + argc);
  try {
    if (args.empty() || args[0] == "--help" || args[0] == "-h" || args[0] == "help") {
      std::cout << top_help;
      return args.empty() ? 2 : 0;
    }
    if (args[0] == "--version") {
      std::cout << "loca.hpp " << LOCA_VERSION_STRING << '\n';
      return 0;
    }
    const std::string command = args[0];
    args.erase(args.begin());
    if (command == "gridworld") return gridworld(args);
    if (command == "mountaincar") return mountaincar(args);
    if (command == "aggregate") return aggregate(args);
    if (command == "reacher") {  // flags first: the study; a word first: a subcommand
      const bool study = !args.empty() && args[0].rfind("--", 0) == 0 && args[0] != "--help";
      return study ? reacher_study(args) : reacher_command(args);
    }
    if (command == "nonlinear-diagnosis") return nonlinear_diagnosis(args);
    cli::fail("unknown command '" + command + "' (allowed: gridworld, mountaincar, reacher, aggregate, nonlinear-diagnosis)");
  } catch (const cli::UsageError& e) {
    std::cerr << "loca: " << cli::printable(e.message) << "\n(run 'loca --help' or 'loca <command> --help')\n";
    return 2;
  } catch (const Stopped&) {
    const int sig = stop_signal.load();
    std::cerr << "loca: stopped by " << (sig == SIGINT ? "SIGINT" : "SIGTERM")
              << "; each run in training saved its state in its checkpoint folder, and the same command with --resume "
                 "goes on from there\n";
    return 128 + sig;
  } catch (const Error& e) {
    std::cerr << "loca: " << cli::printable(e.what()) << '\n';
    return 2;
  } catch (const std::exception& e) {
    std::cerr << "loca: error: " << cli::printable(e.what()) << '\n';
    return 1;
  }
}

}  // namespace
}  // namespace driver

/// SIGINT's and SIGTERM's handler becomes `handler`, but a signal that was ignored stays so (e.g.
/// SIGINT of a background job). Async-signal-safe: std::signal only.
static void handle_stop_signals(void (*handler)(int)) {
  for (const int s : {SIGINT, SIGTERM})
    if (std::signal(s, handler) == SIG_IGN) std::signal(s, SIG_IGN);
}
// SIGINT or SIGTERM while runs save checkpoints: they save their states and the command stops
// (run_loop.hpp); a second signal of either kind, or one while no such run trains, acts as by
// default.
extern "C" void loca_on_stop_signal(int sig) {
  handle_stop_signals(SIG_DFL);
  if (driver::saving_runs.load() == 0) {
    std::raise(sig);
    return;
  }
  int none = 0;
  driver::stop_signal.compare_exchange_strong(none, sig);  // the first one is reported
}

int main(int argc, char** argv) {
  handle_stop_signals(loca_on_stop_signal);
  return driver::run(argc, argv);
}
