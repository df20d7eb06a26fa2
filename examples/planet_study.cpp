// planet_study.cpp - the PlaNet and DreamerV2 studies of `loca reacher --method planet|dreamerv2`
// (see planet_study.hpp). Each method is instantiated here twice, once per configuration: state
// observations with the CPU networks, and pixels with the paper's.
#include "planet_study.hpp"

#include <chrono>
#include <filesystem>
#include <mutex>
#include <sstream>
#include <stdexcept>
#include <type_traits>

namespace loca {

namespace detail {
struct PixelReacher : ReacherDefaults {
  static constexpr ReacherObservation observation = ReacherObservation::pixels;
};
using StateEnv = ReacherLoCA<>;
using PixelEnv = ReacherLoCA<PixelReacher>;

/// Calls f(env, agent) with the configuration's environment and a PlaNet for it.
template <class F>
decltype(auto) with_planet(const ReacherStudy& st, const PlaNetParams& params, Rng init, F&& f) {
  if (st.config == DeepConfig::paper) return f(PixelEnv(), PlaNet<PlaNetPaperConfig, PixelEnv>(init, params));
  return f(StateEnv(), PlaNet<PlaNetCpuConfig, StateEnv>(init, params));
}

/// Calls f(env, agent) with the configuration's environment and a DreamerV2 for it.
template <class F>
decltype(auto) with_dreamer(const ReacherStudy& st, const DreamerV2Params& params, Rng init, F&& f) {
  if (st.config == DeepConfig::paper) return f(PixelEnv(), DreamerV2<DreamerV2PaperConfig, PixelEnv>(init, params));
  return f(StateEnv(), DreamerV2<DreamerV2CpuConfig, StateEnv>(init, params));
}

std::string planet_kind(const ReacherStudy& st, ReplayMode mode, int run) {
  if (st.method == DeepMethod::dreamerv2) {  // with every hyperparameter: a resume under others is refused
    std::string kind = "DreamerV2 " + reacher_method_name(st.method, mode) + " run " + std::to_string(run) + " seed " +
                       std::to_string(st.seed) + " config " + to_string(st.config) + " " + schedule_tag(st.schedule);
    dreamerv2_fields(st.dreamer, [&](const char*, const auto& v) {
      if constexpr (std::is_same_v<std::decay_t<decltype(v)>, int>) kind += " " + std::to_string(v);
      else kind += " " + io::number(v);
    });
    return kind;
  }
  return "PlaNet " + planet_method_name(mode) + " run " + std::to_string(run) + " seed " + std::to_string(st.seed) +
         " config " + to_string(st.config) + " " + schedule_tag(st.schedule);
}

template <class Env, class Agent>
RunResult run_agent(const ReacherStudy& st, const std::string& method, int run, Env env, Agent agent,
                    std::atomic<std::int64_t>& steps, const RunControl& control, std::chrono::steady_clock::time_point t0);
}  // namespace detail

void ReacherStudy::validate() const {
  detail::require(runs >= 1, "ReacherStudy: runs must be at least 1");
  detail::require(!variants.empty(), "ReacherStudy: no replay variant");
  detail::require(threads >= 0, "ReacherStudy: threads must not be negative");
  detail::require(oracle_episodes >= 1, "ReacherStudy: oracle_episodes must be at least 1");
  detail::require(heatmap_run >= 0 && heatmap_run < runs, "ReacherStudy: heatmap_run must name one of the runs");
  detail::require(checkpoint_every >= 0, "ReacherStudy: checkpoint_every must not be negative");
  detail::require(checkpoint_dir.empty() == (checkpoint_every == 0),
                  "ReacherStudy: checkpoint_dir and checkpoint_every go together");
  detail::require(!resume || !checkpoint_dir.empty(), "ReacherStudy: resume needs a checkpoint_dir");
  if (method == DeepMethod::dreamerv2) dreamer.validate();
  else params.validate();
  schedule.validate();
}

RunResult run_planet(const ReacherStudy& st, ReplayMode mode, int run, std::atomic<std::int64_t>& steps,
                     const RunControl& control) {
  const auto t0 = std::chrono::steady_clock::now();
  PlaNetParams params = st.params;
  params.replay = mode;
  const Rng init = Rng::stream(st.seed, static_cast<std::uint64_t>(run), Stream::initialisation);
  return detail::with_planet(st, params, init, [&](auto env, auto agent) {
    return detail::run_agent(st, planet_method_name(mode), run, std::move(env), std::move(agent), steps, control, t0);
  });
}

RunResult run_reacher(const ReacherStudy& st, ReplayMode mode, int run, std::atomic<std::int64_t>& steps,
                      const RunControl& control) {
  if (st.method == DeepMethod::planet) return run_planet(st, mode, run, steps, control);
  const auto t0 = std::chrono::steady_clock::now();
  DreamerV2Params params = st.dreamer;
  params.replay = mode;
  const Rng init = Rng::stream(st.seed, static_cast<std::uint64_t>(run), Stream::initialisation);
  return detail::with_dreamer(st, params, init, [&](auto env, auto agent) {
    return detail::run_agent(st, reacher_method_name(st.method, mode), run, std::move(env), std::move(agent), steps,
                             control, t0);
  });
}

namespace detail {
/// One run of a PlaNet or DreamerV2 agent through st.schedule, with probes, heatmaps and
/// checkpoints.
template <class Env, class Agent>
RunResult run_agent(const ReacherStudy& st, const std::string& method, int run, Env env, Agent agent,
                    std::atomic<std::int64_t>& steps, const RunControl& control, std::chrono::steady_clock::time_point t0) {
  {
    Experiment exp(std::move(env), std::move(agent), st.schedule, st.seed, static_cast<std::uint64_t>(run));
    // A failure while training (a diverging model) is not bad input: std::runtime_error, which
    // the driver reports with exit code 1, naming the run and the step.
    const auto where = [&](const std::exception& e) {
      return std::runtime_error(method + " run " + std::to_string(run) + ", training step " + std::to_string(exp.steps()) +
                                ": " + e.what());
    };
    std::vector<RewardProbe> probes;  // at each phase end
    if (control.resume && !control.checkpoint_path.empty() && detail::file_exists(control.checkpoint_path)) {
      detail::load_state_file(control.checkpoint_path, exp, control.checkpoint_kind);
      if (control.resumed_steps) control.resumed_steps->fetch_add(exp.steps());
      steps.fetch_add(exp.steps());
      probes = detail::load_probes(control, exp.steps());
    }
    const bool complete_when_loaded = exp.done();
    const bool checkpoints = !control.checkpoint_path.empty() && control.checkpoint_every > 0;
    std::int64_t next_checkpoint = checkpoints ? (exp.steps() / control.checkpoint_every + 1) * control.checkpoint_every
                                               : std::numeric_limits<std::int64_t>::max();
    const bool heatmaps = run == st.heatmap_run && !st.heatmap_dir.empty() && control.heatmap_files;
    for (std::size_t ph = 0; ph < st.schedule.phases.size(); ++ph) {
      const std::int64_t end = st.schedule.phase_end(ph);
      const bool last = ph + 1 == st.schedule.phases.size();
      if (exp.steps() >= end && !(last && !exp.done())) continue;  // resumed past it
      while (exp.steps() < end || (last && !exp.done())) {
        const std::int64_t chunk = std::min({std::int64_t{500}, std::max<std::int64_t>(1, end - exp.steps()),
                                             std::max<std::int64_t>(1, next_checkpoint - exp.steps())});
        try {
          steps.fetch_add(exp.run(chunk));
        } catch (const Error& e) {
          throw where(e);  // the last checkpoint stays as it was
        }
        if (exp.steps() >= next_checkpoint && !exp.done()) {
          detail::save_checkpoint(exp, control, &probes);
          next_checkpoint += control.checkpoint_every;
        }
      }
      if (probes.empty() || probes.back().phase != static_cast<int>(ph) + 1) {
        RewardProbe probe = reacher_reward_probe<Env>(
            [&](const typename Env::Observation& o) { return exp.agent().predicted_reward(o); }, st.schedule.phases[ph].task);
        probe.phase = static_cast<int>(ph) + 1;
        probe.step = exp.steps();
        probes.push_back(probe);
      }
      if (heatmaps) {
        const std::string title = method + " run " + std::to_string(run) + ", end of phase " + std::to_string(ph + 1) +
                                  ": reward model (dashed: T1-zone)";
        const io::Heatmap h = reacher_reward_heatmap<Env>(
            [&](const typename Env::Observation& o) { return exp.agent().predicted_reward(o); }, title);
        std::ostringstream svg(std::ios::binary);
        io::write_heatmap_svg(svg, h);
        const std::string path = st.heatmap_dir + "/" + method + (st.heatmap_run ? "_run" + std::to_string(run) : "") +
                                 "_phase" + std::to_string(ph + 1) + ".svg";
        io::write_file_atomically(path, svg.str());
        std::lock_guard<std::mutex> lock(*control.heatmap_mutex);
        control.heatmap_files->push_back(path);
      }
    }
    if (control.keep_final_state && !control.checkpoint_path.empty() && !complete_when_loaded)
      detail::save_checkpoint(exp, control, &probes);
    RunResult r;
    r.method = method;
    r.run = run;
    r.evaluations = exp.evaluations();
    r.probes = std::move(probes);
    r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    return r;
  }
}
}  // namespace detail

ReacherStudyResult run_reacher_study(const ReacherStudy& st, std::ostream* progress) {
  st.validate();
  ReacherStudyResult out;
  StudyResult& result = out.study;
  result.domain = "reacher";
  result.schedule = st.schedule;
  for (const auto m : st.variants) result.methods.push_back(reacher_method_name(st.method, m));
  const auto oracle_a = reacher::oracle_return(Task::A, st.oracle_episodes, 1);
  const auto oracle_b = reacher::oracle_return(Task::B, st.oracle_episodes, 1);
  result.optimal_a = oracle_a.mean;
  result.optimal_b = oracle_b.mean;
  const std::vector<std::pair<std::string, std::string>> common{
      {"method", io::json_string(to_string(st.method))},
      {"config", io::json_string(to_string(st.config))},
      {"observations", io::json_string(st.config == DeepConfig::paper ? "pixels" : "state")},
      {"runs", std::to_string(st.runs)},
      {"seed", std::to_string(st.seed)}};
  result.settings = common;
  if (st.method == DeepMethod::dreamerv2) {
    dreamerv2_fields(st.dreamer, [&](const char* name, const auto& v) {
      if constexpr (std::is_same_v<std::decay_t<decltype(v)>, int>) result.settings.emplace_back(name, std::to_string(v));
      else result.settings.emplace_back(name, io::json_number(v));
    });
  } else {
    const PlaNetParams& p = st.params;
    result.settings.insert(result.settings.end(),
                           {{"kl_scale", io::json_number(p.kl_scale)},
                            {"learning_rate", io::json_number(p.learning_rate)},
                            {"free_nats", io::json_number(p.free_nats)},
                            {"batch", std::to_string(p.batch)},
                            {"length", std::to_string(p.length)},
                            {"updates_per_episode", std::to_string(p.updates_per_episode)},
                            {"seed_episodes", std::to_string(p.seed_episodes)},
                            {"exploration_noise", io::json_number(p.exploration_noise)},
                            {"action_repeat", std::to_string(p.action_repeat)},
                            {"horizon", std::to_string(p.cem.horizon)},
                            {"iterations", std::to_string(p.cem.iterations)},
                            {"candidates", std::to_string(p.cem.candidates)},
                            {"top", std::to_string(p.cem.top)},
                            {"warm_start", p.cem.warm_start ? "true" : "false"}});
  }
  result.settings.emplace_back("oracle_episodes", std::to_string(st.oracle_episodes));
  result.extras.emplace_back("optimal_is", io::json_string("the reacher oracle's mean return (a lower bound on the optimum)"));
  std::vector<std::string> files;
  std::mutex files_mutex;
  std::atomic<std::int64_t> resumed{0};
  const std::size_t jobs = st.variants.size() * static_cast<std::size_t>(st.runs);
  ProgressOptions po;
  po.stream = progress;
  po.label = std::string("reacher ") + to_string(st.method);
  po.total_steps = static_cast<std::int64_t>(jobs) * st.schedule.total_steps();
  po.resumed = &resumed;
  const auto t0 = std::chrono::steady_clock::now();
  result.runs = run_parallel(
      jobs, st.threads,
      [&](std::size_t i, std::atomic<std::int64_t>& steps) {
        const ReplayMode mode = st.variants[i / static_cast<std::size_t>(st.runs)];
        const int run = static_cast<int>(i % static_cast<std::size_t>(st.runs));
        RunControl c;
        c.heatmap_files = &files;
        c.heatmap_mutex = &files_mutex;
        c.resumed_steps = &resumed;
        if (!st.checkpoint_dir.empty()) {
          c.checkpoint_path = st.checkpoint_dir + "/" + reacher_method_name(st.method, mode) + "_run" + std::to_string(run) + ".state";
          c.checkpoint_every = st.checkpoint_every;
          c.resume = st.resume;
          c.checkpoint_kind = detail::planet_kind(st, mode, run);
          c.keep_final_state = true;
        }
        return run_reacher(st, mode, run, steps, c);
      },
      po);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  detail::summarize_study(result);
  std::sort(files.begin(), files.end());
  out.heatmap_files = std::move(files);
  return out;
}

}  // namespace loca
