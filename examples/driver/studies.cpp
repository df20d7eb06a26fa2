// studies.cpp - the definitions of the studies declared in studies.hpp: the functions that
// instantiate every agent with the protocol, compiled once for the driver (and once for the tests).
#include "studies.hpp"

#include "params.hpp"
#include "run_loop.hpp"

#include <chrono>
#include <filesystem>
#include <fstream>

namespace driver {

// -- gridworld ----------------------------------------------------------------------------------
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
RunResult run_gridworld_method(const GridworldStudy& st, const std::string& method, int run,
                               std::atomic<std::int64_t>& steps) {
  const GridWorldLoCA env(st.stochasticity);
  const int n = env.num_states(), m = env.num_actions();
  const double g = env.discount();
  switch (gridworld_method(method)) {
    case GridworldMethod::mb_1_r: return detail::gridworld_run(st, MB1R(n, m, g, st.model), method, run, steps);
    case GridworldMethod::mb_1_c: return detail::gridworld_run(st, MB1C(n, m, g, st.model), method, run, steps);
    case GridworldMethod::mb_2_r: return detail::gridworld_run(st, MB2R(n, m, g, st.model), method, run, steps);
    case GridworldMethod::sarsa_lambda: break;
  }
  return detail::gridworld_run(st, SarsaLambda(n, m, g, st.sarsa), method, run, steps);
}

StudyResult run_gridworld_study(const GridworldStudy& st, std::ostream* progress) {
  detail::require(st.runs >= 1, "GridworldStudy: runs must be at least 1");
  detail::require(!st.methods.empty(), "GridworldStudy: no methods");
  for (const auto& m : st.methods) gridworld_method(m);  // throws for an unknown name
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
                     {"discount", io::json_number(env.discount())}};
  for_each_field(st.model, [&](const FieldInfo& i, const auto& v) { result.settings.emplace_back("model_" + std::string(i.name), params::json(v)); });
  for_each_field(st.sarsa, [&](const FieldInfo& i, const auto& v) { result.settings.emplace_back("sarsa_" + std::string(i.name), params::json(v)); });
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

// -- mountaincar --------------------------------------------------------------------------------
namespace detail {

/// Runs one experiment of a mountaincar method; writes heatmaps of run 0 at the phase ends.
template <class Ag>
RunResult mountaincar_run(const MountainCarStudy& st, Ag agent, const std::string& method, int run,
                          std::atomic<std::int64_t>& steps, const RunControl& control) {
  const auto t0 = std::chrono::steady_clock::now();
  Experiment exp(MountainCarLoCA(st.stochasticity, st.eval_region), std::move(agent), st.schedule, st.seed,
                 static_cast<std::uint64_t>(run));
  // Reward-model probes (agents with a reward model): at the start, every probe_every steps and
  // at each phase end, labelled with the phase being trained.
  std::vector<CarState> t1_states, t2_states;
  if constexpr (HasRewardModel<Ag>) {
    t1_states = mountaincar_rewarding_states(Terminal::T1);
    t2_states = mountaincar_rewarding_states(Terminal::T2);
  }
  const bool heatmaps = run == st.heatmap_run && !st.heatmap_dir.empty() && control.heatmap_files;
  // A map's sample trajectory draws from a stream of its own moment (purpose user + 1 + step), so
  // that it depends on the agent then alone: not on the maps drawn before it, nor on a resume.
  const auto heat_rng = [&] {
    return Rng::stream(st.seed, static_cast<std::uint64_t>(run),
                       static_cast<Stream>(static_cast<std::uint64_t>(Stream::user) + 1 + static_cast<std::uint64_t>(exp.steps())));
  };
  const std::string heat_stem = st.heatmap_dir + "/" + method + "_p" + p_label(st.stochasticity) +
                                (st.heatmap_run != 0 ? "_run" + std::to_string(run) : std::string()) + "_";
  auto hooks = run_hooks(
      4096, HasRewardModel<Ag> ? st.probe_every : 0, heatmaps ? st.heatmap_every : 0, true,
      [&](std::size_t ph) -> std::optional<RewardProbe> {
        if constexpr (HasRewardModel<Ag>) {
          return mountaincar_reward_probe(exp.agent(), st.schedule.phases[ph].task, t1_states, t2_states);
        } else {
          (void)ph;
          return std::nullopt;
        }
      },
      [&](std::size_t ph, bool at_end) {  // the heatmaps: `stem` names the files, `when` the moment in the titles
        if (!heatmaps) return;
        const std::string stem = heat_stem + (at_end ? "phase" + std::to_string(ph + 1) : "step" + std::to_string(exp.steps())) + "_";
        const std::string when = at_end ? "end of phase " + std::to_string(ph + 1) : "step " + std::to_string(exp.steps());
        const std::string title = method + ", p = " + p_label(st.stochasticity) + ", " + when;
        Rng rng = heat_rng();
        for (const auto& [name, h] : mountaincar_heatmaps(exp.agent(), st.schedule.phases[ph].task, st.stochasticity, title, rng)) {
          std::ostringstream svg(std::ios::binary);
          io::write_heatmap_svg(svg, h);
          io::write_file_atomically(stem + name + ".svg", svg.str());
          std::lock_guard<std::mutex> lock(*control.heatmap_mutex);
          control.heatmap_files->push_back(stem + name + ".svg");
        }
      },
      [](const Error&) {});
  std::vector<RewardProbe> probes = run_loop(exp, control, steps, hooks);
  RunResult r;
  r.method = method;
  r.run = run;
  r.evaluations = exp.evaluations();
  r.probes = std::move(probes);
  r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return r;
}


template <int K, int N>
RunResult mountaincar_method_with(const MountainCarStudy& st, const std::string& method, const LinearMethod& s, int run,
                                  std::atomic<std::int64_t>& steps, const RunControl& c) {
  const auto coder = mountaincar_tile_coder<K, N>();
  const double g = MountainCarLoCA::discount();
  const LinearDynaParams& p = s.dyna;
  switch (mountaincar_method(method)) {
    case MountainCarMethod::sarsa_lambda:
      return mountaincar_run(st, LinearSarsaLambda<decltype(coder)>(coder, 3, g, s.sarsa), method, run, steps, c);
    case MountainCarMethod::adaptive_linear_dyna:
      return mountaincar_run(st, AdaptiveLinearDyna<decltype(coder)>(coder, 3, g, p), method, run, steps, c);
    case MountainCarMethod::linear_dyna:
      return mountaincar_run(st, PrioritizedLinearDyna<decltype(coder)>(coder, 3, g, p), method, run, steps, c);
    case MountainCarMethod::linear_dyna_random:
      return mountaincar_run(st, LinearDyna<decltype(coder), SearchControl::random_one_hot>(coder, 3, g, p), method, run,
                             steps, c);
    case MountainCarMethod::nonlinear_dyna_q: break;
  }
  throw Error("mountaincar_method_with: " + method + " is not a linear method");
}

/// Runs a linear method with the paper tile configuration I (paper_tile_configs[I]) when it is
/// the settings', else tries the next one.
template <std::size_t I = 0>
RunResult mountaincar_linear_method(const MountainCarStudy& st, const std::string& method, const LinearMethod& s, int run,
                                    std::atomic<std::int64_t>& steps, const RunControl& c) {
  if constexpr (I < paper_tile_configs.size()) {
    constexpr TileConfig config = paper_tile_configs[I];
    if (s.coding == config)
      return mountaincar_method_with<config.tilings, config.tiles>(st, method, s, run, steps, c);
    return mountaincar_linear_method<I + 1>(st, method, s, run, steps, c);
  } else {
    throw Error("mountaincar: " + std::to_string(s.coding.tilings) + " tilings of " + std::to_string(s.coding.tiles) + "x" +
                std::to_string(s.coding.tiles) + " tiles are not compiled in (allowed: " + paper_tile_configs_text() + ")");
  }
}
}  // namespace detail

/// Runs run `run` of `method` of a mountaincar study.
RunResult run_mountaincar_method(const MountainCarStudy& st, const std::string& method, int run,
                                 std::atomic<std::int64_t>& steps, const RunControl& control) {
  if (mountaincar_method(method) == MountainCarMethod::nonlinear_dyna_q) {
    // The initial weights come from a stream of their own, so that they depend on (seed, run) only.
    const Rng init = Rng::stream(st.seed, static_cast<std::uint64_t>(run), Stream::initialisation);
    return detail::mountaincar_run(st, NonlinearDynaQ<float>(init, MountainCarLoCA::discount(), st.nonlinear), method, run,
                                   steps, control);
  }
  return detail::mountaincar_linear_method(st, method, st.settings_of(method), run, steps, control);
}

/// The paper's baseline: Sarsa(λ) (the best settings for p, 10 tilings) trained for `steps` on
/// `task` from the whole state space; the best of its 10 evaluations (20 episodes each).
double mountaincar_sarsa_baseline(const MountainCarStudy& st, Task task, std::atomic<std::int64_t>& steps) {
  MountainCarStudy b = st;
  b.schedule.phases = {Phase{task, Start::phase1, st.sarsa_baseline_steps}};
  b.schedule.eval_interval = std::max<std::int64_t>(1, st.sarsa_baseline_steps / 10);
  b.schedule.eval_episodes = 20;
  b.schedule.evaluate_at_start = false;
  b.heatmap_dir.clear();
  const std::string sarsa = to_string(MountainCarMethod::sarsa_lambda);
  b.settings.erase(sarsa);
  const RunResult r = run_mountaincar_method(b, sarsa, task == Task::A ? 1000 : 1001, steps);
  double best = -std::numeric_limits<double>::infinity();
  for (const auto& e : r.evaluations) best = std::max(best, e.mean_return);
  return best;
}

MountainCarStudyResult run_mountaincar_study(const MountainCarStudy& st, std::ostream* progress) {
  st.validate();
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
  for (const auto& m : st.methods) result.settings.emplace_back(m, mountaincar_settings_json(m, st.settings_of(m), st.nonlinear));
  const std::size_t runs = st.methods.size() * static_cast<std::size_t>(st.runs);
  const bool baseline = st.sarsa_baseline_steps > 0;
  // What a run's saved state must have been made with (besides the method's settings).
  std::string signature = "seed " + std::to_string(st.seed) + ", p " + io::json_number(st.stochasticity) + ", region " +
                          to_string(st.eval_region) + ", phases";
  for (const auto& ph : st.schedule.phases)
    signature += std::string(" ") + to_string(ph.task) + "/" + std::to_string(static_cast<int>(ph.start)) + "/" +
                 std::to_string(ph.steps);
  signature += ", evaluation every " + std::to_string(st.schedule.eval_interval) + " steps, " +
               std::to_string(st.schedule.eval_episodes) + " episodes";
  if (!st.checkpoint_dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(st.checkpoint_dir, ec);
    detail::require(!ec && std::filesystem::is_directory(st.checkpoint_dir),
                    "cannot create the checkpoint folder '" + st.checkpoint_dir + "'" + (ec ? ": " + ec.message() : ""));
  }
  // The DP optimal values are computed by two jobs of their own, the Sarsa baselines by two more.
  const std::size_t jobs = runs + 2 + (baseline ? 2 : 0);
  std::vector<double> extra(4, std::numeric_limits<double>::quiet_NaN());
  std::vector<std::string> files;
  std::mutex files_mutex;
  // This study's heatmap files start with these: an earlier run's are removed first, unless
  // resuming (its maps from before the stop are this run's), and at the end all are counted.
  std::vector<std::string> heat_prefixes;
  for (const auto& m : st.methods)
    heat_prefixes.push_back(m + "_p" + detail::p_label(st.stochasticity) +
                            (st.heatmap_run != 0 ? "_run" + std::to_string(st.heatmap_run) : std::string()) + "_");
  const auto study_heatmaps = [&] {
    std::vector<std::string> out;
    std::error_code ec;
    if (st.heatmap_dir.empty() || !std::filesystem::is_directory(st.heatmap_dir, ec)) return out;
    for (const auto& e : std::filesystem::directory_iterator(st.heatmap_dir, ec)) {
      const std::string name = e.path().filename().string();
      if (e.path().extension() != ".svg") continue;
      // the prefix, then phase<k>_ or step<n>_: run 0's prefix alone also begins run 1's names
      const auto numbered = [&](std::size_t at, const char* word) {
        const std::size_t n = std::char_traits<char>::length(word);
        return name.compare(at, n, word) == 0 && at + n < name.size() && name[at + n] >= '0' && name[at + n] <= '9';
      };
      for (const auto& prefix : heat_prefixes)
        if (name.rfind(prefix, 0) == 0 && (numbered(prefix.size(), "phase") || numbered(prefix.size(), "step")))
          out.push_back(e.path().string());
    }
    return out;
  };
  if (!st.resume)
    for (const auto& f : study_heatmaps()) {
      std::error_code ec;
      std::filesystem::remove(f, ec);
    }
  ProgressOptions po;
  po.stream = progress;
  po.label = "mountaincar p=" + io::number(st.stochasticity);
  po.total_steps = static_cast<std::int64_t>(runs) * st.schedule.total_steps() + (baseline ? 2 * st.sarsa_baseline_steps : 0);
  po.helper_jobs = jobs - runs;
  std::atomic<std::int64_t> resumed{0};
  po.resumed = &resumed;
  po.steps_before = st.progress_before;
  po.steps_after = st.progress_after;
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
        const std::string& method = st.methods[j / static_cast<std::size_t>(st.runs)];
        const int run = static_cast<int>(j % static_cast<std::size_t>(st.runs));
        RunControl control;
        control.heatmap_files = &files;
        control.heatmap_mutex = &files_mutex;
        control.resumed_steps = &resumed;
        if (!st.checkpoint_dir.empty()) {
          control.checkpoint_path = st.checkpoint_dir + "/" + method + "_p" + detail::p_label(st.stochasticity) + "_" +
                                    detail::schedule_tag(st.schedule) + "_run" + std::to_string(run) + ".state";
          control.checkpoint_every = st.checkpoint_every;
          control.resume = st.resume;
          control.keep_final_state = true;
          const auto it = std::find_if(result.settings.begin(), result.settings.end(),
                                       [&](const auto& kv) { return kv.first == method; });
          control.checkpoint_kind = "mountaincar study run " + std::to_string(run) + " of " + method + " " +
                                    (it != result.settings.end() ? it->second : std::string()) + ", " + signature;
        }
        return run_mountaincar_method(st, method, run, steps, control);
      },
      po);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  result.runs.assign(std::make_move_iterator(all.begin() + static_cast<std::ptrdiff_t>(jobs - runs)), std::make_move_iterator(all.end()));
  result.optimal_a = extra[0];
  result.optimal_b = extra[1];
  out.sarsa_baseline_a = extra[2];
  out.sarsa_baseline_b = extra[3];
  if (baseline) {
    result.reference_a = extra[2];
    result.reference_b = extra[3];
    result.reference_name = "paper_baseline";
  }
  if (baseline)
    result.settings.emplace_back("sarsa_baseline", "{\"steps\": " + std::to_string(st.sarsa_baseline_steps) +
                                                       ", \"A\": " + io::json_number(extra[2]) +
                                                       ", \"B\": " + io::json_number(extra[3]) + "}");
  files = study_heatmaps();
  std::sort(files.begin(), files.end());
  out.heatmap_files = std::move(files);
  detail::summarize_study(result);
  return out;
}

}  // namespace driver
