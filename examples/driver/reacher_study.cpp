// reacher_study.cpp - the PlaNet and DreamerV2 studies of `loca reacher --method planet|dreamerv2`
// (see reacher_study.hpp). Each method is instantiated here once per configuration: state
// observations with the CPU networks, pixels with the paper's, and pixels with the pixel ones.
#include "reacher_study.hpp"

#include "params.hpp"
#include "run_loop.hpp"

#include <algorithm>
#include <charconv>
#include <chrono>
#include <condition_variable>
#include <exception>
#include <fstream>
#include <functional>
#include <limits>
#include <filesystem>
#include <mutex>
#include <sstream>
#include <stdexcept>
#include <type_traits>

namespace driver {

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
  if (st.config == DeepConfig::pixels) return f(PixelEnv(), PlaNet<PlaNetPixelConfig, PixelEnv>(init, params));
  return f(StateEnv(), PlaNet<PlaNetCpuConfig, StateEnv>(init, params));
}

/// Calls f(env, agent) with the configuration's environment and a DreamerV2 for it.
template <class F>
decltype(auto) with_dreamer(const ReacherStudy& st, const DreamerV2Params& params, Rng init, F&& f) {
  if (st.config == DeepConfig::paper) return f(PixelEnv(), DreamerV2<DreamerV2PaperConfig, PixelEnv>(init, params));
  if (st.config == DeepConfig::pixels) return f(PixelEnv(), DreamerV2<DreamerV2PixelConfig, PixelEnv>(init, params));
  return f(StateEnv(), DreamerV2<DreamerV2CpuConfig, StateEnv>(init, params));
}

/// Calls f(name, field) for every hyperparameter of st.method's variant `mode`.
template <class F>
void method_fields(const ReacherStudy& st, ReplayMode mode, F&& f) {
  if (st.method == DeepMethod::dreamerv2) hyperparameters(st.dreamer[static_cast<std::size_t>(mode)], f);
  else hyperparameters(st.planet[static_cast<std::size_t>(mode)], f);
}

/// With every hyperparameter: a resume under others is refused.
std::string planet_kind(const ReacherStudy& st, ReplayMode mode, int run) {
  std::string kind = std::string(st.method == DeepMethod::dreamerv2 ? "DreamerV2 " : "PlaNet ") +
                     reacher_method_name(st.method, mode) + " run " + std::to_string(run) + " seed " +
                     std::to_string(st.seed) + " config " + to_string(st.config) + " " + schedule_tag(st.schedule);
  method_fields(st, mode, [&](const char*, const auto& v) { kind += " " + params::text(v); });
  return kind;
}
/// What each word of planet_kind is, for a refused resume's message.
std::vector<std::string> planet_kind_labels(const ReacherStudy& st, ReplayMode mode) {
  std::vector<std::string> labels{"agent", "method", "", "run", "", "seed", "", "config", "schedule"};
  method_fields(st, mode, [&](const char* name, const auto&) { labels.emplace_back(name); });
  return labels;
}

template <class Env, class Agent>
RunResult run_agent(const ReacherStudy& st, const std::string& method, int run, Env env, Agent agent,
                    std::atomic<std::int64_t>& steps, const RunControl& control, std::chrono::steady_clock::time_point t0);

/// A BehaviourProbe's file: a header of the numbers' names, then one row.
inline std::string behaviour_path(const std::string& dir, const std::string& method, int run) {
  return dir + "/" + method + "_run" + std::to_string(run) + "_behaviour.csv";
}
/// The file's header: the numbers' names, comma-separated.
inline std::string behaviour_header() {
  std::string head;
  for (const auto& [name, m] : BehaviourProbe::numbers) {
    if (!head.empty()) head += ',';
    head += name;
  }
  return head;
}
inline void write_behaviour(const std::string& path, const BehaviourProbe& b) {
  std::string row;
  for (const auto& [name, m] : BehaviourProbe::numbers) {
    if (!row.empty()) row += ',';
    row += io::number(b.*m);
  }
  io::write_file_atomically(path, behaviour_header() + "\n" + row + "\n");
}
/// The probe read back (nullopt: no file, or another layout).
inline std::optional<BehaviourProbe> read_behaviour(const std::string& path, const std::string& method, int run) {
  std::ifstream in(path, std::ios::binary);
  std::string head, row;
  if (!in || !std::getline(in, head) || !std::getline(in, row)) return std::nullopt;
  if (head != behaviour_header()) return std::nullopt;
  BehaviourProbe b;
  b.method = method;
  b.run = run;
  std::istringstream cells(row);
  for (const auto& [name, m] : BehaviourProbe::numbers) {
    std::string cell;
    if (!std::getline(cells, cell, ',') || std::from_chars(cell.data(), cell.data() + cell.size(), b.*m).ec != std::errc())
      return std::nullopt;
  }
  return b;
}
}  // namespace detail

bool ReacherStudy::variants_agree_but_replay() const {
  std::vector<std::string> keep, reset;
  detail::method_fields(*this, ReplayMode::keep, [&](const char*, const auto& v) { keep.push_back(params::text(v)); });
  detail::method_fields(*this, ReplayMode::reset, [&](const char*, const auto& v) { reset.push_back(params::text(v)); });
  return keep == reset;
}

std::string reacher_phase1_path(const ReacherStudy& st, int run) {
  return st.checkpoint_dir + "/" + reacher_method_name(st.method, ReplayMode::keep) + "_run" + std::to_string(run) +
         ".phase1.state";
}

void ReacherStudy::validate() const {
  detail::require(runs >= 1, "ReacherStudy: runs must be at least 1");
  detail::require(!variants.empty(), "ReacherStudy: no replay variant");
  detail::require(threads >= 0, "ReacherStudy: threads must not be negative");
  detail::require(oracle_episodes >= 1, "ReacherStudy: oracle_episodes must be at least 1");
  detail::require(heatmap_run >= 0 && heatmap_run < runs, "ReacherStudy: heatmap_run must name one of the runs");
  detail::require(checkpoint_every >= 0, "ReacherStudy: checkpoint_every must not be negative");
  detail::require(checkpoint_dir.empty() == (checkpoint_every == 0) || (report && checkpoint_every == 0),
                  "ReacherStudy: checkpoint_dir and checkpoint_every go together (a report needs only the folder)");
  detail::require(!resume || !checkpoint_dir.empty(), "ReacherStudy: resume needs a checkpoint_dir");
  detail::require(behaviour_dir.empty() || method == DeepMethod::dreamerv2, "ReacherStudy: behaviour probes are DreamerV2's");
  detail::require(behaviour_starts >= 1, "ReacherStudy: behaviour_starts must be at least 1");
  detail::require(extend >= 0, "ReacherStudy: extend must not be negative");
  detail::require(extend == 0 || heatmap_dir.empty(), "ReacherStudy: heatmaps are the study's phase ends, not an extension's");
  detail::require(added_oracle_episodes >= 0, "ReacherStudy: added_oracle_episodes must not be negative");
  detail::require(added_oracle_episodes == 0 || extend > 0, "ReacherStudy: added_oracle_episodes needs extend");
  detail::require(added_oracle_episodes == 0 || method == DeepMethod::dreamerv2,
                  "ReacherStudy: added_oracle_episodes is DreamerV2's");
  detail::require(std::isnan(extend_actor_entropy) || (extend > 0 && method == DeepMethod::dreamerv2),
                  "ReacherStudy: extend_actor_entropy needs extend and DreamerV2");
  detail::require(!report || !checkpoint_dir.empty(), "ReacherStudy: report reads the states in checkpoint_dir");
  detail::require(!reschedule || resume, "ReacherStudy: reschedule applies to resumed states");
  detail::require(!report || extend == 0, "ReacherStudy: report reads the saved states; an extension is not saved");
  for (const ReplayMode m : variants) {
    if (method == DeepMethod::dreamerv2) dreamer_params(m).validate();
    else planet_params(m).validate();
  }
  schedule.validate();
}

RunResult run_planet(const ReacherStudy& st, ReplayMode mode, int run, std::atomic<std::int64_t>& steps,
                     const RunControl& control) {
  const auto t0 = std::chrono::steady_clock::now();
  const PlaNetParams params = st.planet_params(mode);
  const Rng init = Rng::stream(st.seed, static_cast<std::uint64_t>(run), Stream::initialisation);
  return detail::with_planet(st, params, init, [&](auto env, auto agent) {
    return detail::run_agent(st, planet_method_name(mode), run, std::move(env), std::move(agent), steps, control, t0);
  });
}

RunResult run_reacher(const ReacherStudy& st, ReplayMode mode, int run, std::atomic<std::int64_t>& steps,
                      const RunControl& control) {
  if (st.method == DeepMethod::planet) return run_planet(st, mode, run, steps, control);
  const auto t0 = std::chrono::steady_clock::now();
  const DreamerV2Params params = st.dreamer_params(mode);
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
    const bool heatmaps = run == st.heatmap_run && !st.heatmap_dir.empty() && control.heatmap_files;
    const auto predict = [&](const typename Env::Observation& o) { return exp.agent().predicted_reward(o); };
    auto hooks = run_hooks(
        10, 0, 0, false,  // 10 decisions a look: a stop signal saves the state that soon
        [&](std::size_t ph) -> std::optional<RewardProbe> { return reacher_reward_probe<Env>(predict, st.schedule.phases[ph].task); },
        [&](std::size_t ph, bool at_end) {  // the reward model at the phase's end, as an SVG and a CSV
          if (!heatmaps || !at_end) return;
          const std::string title = method + " run " + std::to_string(run) + ", end of phase " + std::to_string(ph + 1) +
                                    ": reward model (dashed: T1-zone)";
          const io::Heatmap h = reacher_reward_heatmap<Env>(predict, title);
          std::ostringstream svg(std::ios::binary), csv(std::ios::binary);
          io::write_heatmap_svg(svg, h);
          csv << "finger_x,finger_y,predicted_reward\n";  // the cells, row 0 at the bottom; empty: out of reach
          for (int r = 0, i = 0; r < h.ny; ++r)
            for (int c = 0; c < h.nx; ++c, ++i) {
              const double v = h.values[static_cast<std::size_t>(i)];
              csv << io::number(h.x0 + (c + 0.5) * (h.x1 - h.x0) / h.nx) << ',' << io::number(h.y0 + (r + 0.5) * (h.y1 - h.y0) / h.ny)
                  << ',' << (std::isfinite(v) ? io::number(v) : "") << '\n';
            }
          const std::string stem = reacher_heatmap_stem(st.heatmap_dir, method, st.heatmap_run, static_cast<int>(ph) + 1);
          io::write_file_atomically(stem + ".csv", csv.str());
          io::write_file_atomically(stem + ".svg", svg.str());
          std::lock_guard<std::mutex> lock(*control.heatmap_mutex);
          control.heatmap_files->push_back(stem + ".svg");
          control.heatmap_files->push_back(stem + ".csv");
        },
        [&](const Error& e) { throw where(e); });
    std::vector<RewardProbe> probes = run_loop(exp, control, steps, hooks);  // a probe at each phase end
    if (st.extend > 0) {  // the intervention on the finished run (never with a report)
      const Phase& last = st.schedule.phases.back();
      if constexpr (requires { exp.agent().remember({}, {}, {}); }) {
        Rng rng = Rng::stream(st.seed, static_cast<std::uint64_t>(run), Stream::user);
        remember_oracle_episodes<Env>(exp.agent(), last.task, last.start, st.added_oracle_episodes, rng);
        if (!std::isnan(st.extend_actor_entropy)) exp.agent().set_actor_entropy(st.extend_actor_entropy);
      }
      exp.extend_last_phase(st.extend);
      while (!exp.done()) {
        try {
          steps.fetch_add(exp.run(hooks.chunk));
        } catch (const Error& e) {
          throw where(e);
        }
      }
      RewardProbe p = reacher_reward_probe<Env>(predict, last.task);
      p.phase = static_cast<int>(st.schedule.phases.size());
      p.step = exp.steps();
      probes.push_back(p);
    }
    if constexpr (requires(nn::Vector<typename Agent::S> v) { exp.agent().behaviour_at(v, v); }) {
      if (!st.behaviour_dir.empty() && !control.report_only)
        write_behaviour(behaviour_path(st.behaviour_dir, method, run),
                        driver::behaviour_probe<Env>(exp.agent(), st.schedule.phases.back().task, st.behaviour_starts, st.seed));
    }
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

std::vector<std::pair<std::int64_t, std::int64_t>> reacher_random_steps(const ReacherStudy& st, ReplayMode m) {
  const int episodes = st.method == DeepMethod::dreamerv2 ? st.dreamer_params(m).seed_episodes : st.planet_params(m).seed_episodes;
  const std::int64_t random = static_cast<std::int64_t>(episodes) * ReacherLoCA<>::decisions_per_episode;
  std::vector<std::pair<std::int64_t, std::int64_t>> out;
  for (std::size_t ph = 0; ph < st.schedule.phases.size(); ++ph) {
    if (ph > 0 && m != ReplayMode::reset) break;
    const std::int64_t begin = ph == 0 ? 0 : st.schedule.phase_end(ph - 1);
    out.emplace_back(begin, std::min(begin + random, st.schedule.phase_end(ph)));
  }
  return out;
}

std::string reacher_heatmap_stem(const std::string& dir, const std::string& method, int run, int phase) {
  return dir + "/" + method + (run ? "_run" + std::to_string(run) : "") + "_phase" + std::to_string(phase);
}

std::vector<io::Heatmap> reacher_reward_panels(const std::vector<std::string>& variants,
                                               std::vector<std::vector<io::Heatmap>> maps) {
  detail::require(!variants.empty() && maps.size() == variants.size(), "reacher_reward_panels: one list of maps per variant");
  for (const auto& m : maps) detail::require(!m.empty(), "reacher_reward_panels: a variant has no map");
  std::vector<io::Heatmap> panels{maps.back().front()};
  panels.back().title = "end of phase 1, " + variants.back();
  for (std::size_t v = 0; v < maps.size(); ++v)
    for (std::size_t k = 1; k < maps[v].size(); ++k) {
      panels.push_back(maps[v][k]);
      panels.back().title = "end of phase " + std::to_string(k + 1) + ", " + variants[v];
    }
  double lo = 0.0, hi = 4.0;  // one colour scale: [0, 4] widened to every panel's values
  for (const auto& p : panels)
    for (const double x : p.values)
      if (std::isfinite(x)) lo = std::min(lo, x), hi = std::max(hi, x);
  for (auto& p : panels) p.colour_range = std::pair{lo, hi};
  return panels;
}

std::string reacher_reward_figure(const std::string& title, std::vector<io::Heatmap> panels) {
  constexpr int W = 640, H = 520;  // write_heatmap_svg's size
  std::ostringstream os(std::ios::binary);
  os << "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"" << W * panels.size()
     << "\" height=\"" << H + 30 << "\" viewBox=\"0 0 " << W * panels.size() << ' ' << H + 30
     << "\" font-family=\"Helvetica, Arial, sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\""
     << W * panels.size() / 2 << "\" y=\"22\" text-anchor=\"middle\" font-size=\"18\">" << io::xml_escape(title) << "</text>\n";
  for (std::size_t i = 0; i < panels.size(); ++i) {
    std::ostringstream one(std::ios::binary);
    io::write_heatmap_svg(one, panels[i]);
    std::string svg = one.str();
    svg.erase(0, svg.find("<svg"));  // without its XML declaration
    os << "<g transform=\"translate(" << W * i << ",30)\">\n" << svg << "</g>\n";
  }
  os << "</svg>\n";
  return os.str();
}

namespace detail {
/// A heatmap's values read back from the CSV beside its SVG (NaN where empty); nullopt when the
/// file is missing or holds another grid.
inline std::optional<io::Heatmap> read_heatmap_csv(const std::string& path, io::Heatmap frame) {
  std::ifstream in(path, std::ios::binary);
  std::string line;
  if (!in || !std::getline(in, line)) return std::nullopt;
  while (std::getline(in, line)) {
    const auto comma = line.rfind(',');
    if (comma == std::string::npos) return std::nullopt;
    const std::string v = line.substr(comma + 1);
    double x = std::numeric_limits<double>::quiet_NaN();
    if (!v.empty() && std::from_chars(v.data(), v.data() + v.size(), x).ec != std::errc()) return std::nullopt;
    frame.values.push_back(x);
  }
  if (frame.values.size() != static_cast<std::size_t>(frame.nx) * static_cast<std::size_t>(frame.ny)) return std::nullopt;
  return frame;
}
}  // namespace detail

ReacherStudyResult run_reacher_study(const ReacherStudy& st, std::ostream* progress) {
  st.validate();
  ReacherStudyResult out;
  StudyResult& result = out.study;
  result.domain = "reacher";
  result.schedule = st.schedule;
  result.schedule.phases.back().steps += st.extend;  // the runs' evaluations go on to the extension's end
  for (const auto m : st.variants) result.methods.push_back(reacher_method_name(st.method, m));
  const auto oracle_a = reacher::oracle_return(Task::A, st.oracle_episodes, 1);
  const auto oracle_b = reacher::oracle_return(Task::B, st.oracle_episodes, 1);
  result.optimal_a = oracle_a.mean;
  result.optimal_b = oracle_b.mean;
  const std::vector<std::pair<std::string, std::string>> common{
      {"method", io::json_string(to_string(st.method))},
      {"config", io::json_string(to_string(st.config))},
      {"observations", io::json_string(st.config == DeepConfig::cpu ? "state" : "pixels")},
      {"runs", std::to_string(st.runs)},
      {"seed", std::to_string(st.seed)}};
  result.settings = common;
  // A field the variants share once; those they set differently (their own settings, Figure 3)
  // per variant under "variants".
  std::vector<std::pair<std::string, std::vector<std::string>>> fields;  // name, value per variant
  for (const ReplayMode m : st.variants) {
    std::size_t k = 0;
    detail::method_fields(st, m, [&](const char* name, const auto& v) {
      if (k == fields.size()) fields.push_back({name, {}});
      fields[k++].second.push_back(params::json(v));
    });
  }
  std::string per_variant;
  for (std::size_t i = 0; i < st.variants.size(); ++i) {
    std::string own;
    for (const auto& [name, values] : fields)
      if (std::adjacent_find(values.begin(), values.end(), std::not_equal_to<>()) != values.end())
        own += (own.empty() ? "" : ", ") + io::json_string(name) + ": " + values[i];
    if (!own.empty())
      per_variant += (per_variant.empty() ? "" : ", ") + io::json_string(reacher_method_name(st.method, st.variants[i])) +
                     ": {" + own + "}";
  }
  for (const auto& [name, values] : fields)
    if (std::adjacent_find(values.begin(), values.end(), std::not_equal_to<>()) == values.end())
      result.settings.emplace_back(name, values.front());
  if (!per_variant.empty()) result.settings.emplace_back("variants", "{" + per_variant + "}");
  result.settings.emplace_back("oracle_episodes", std::to_string(st.oracle_episodes));
  if (st.extend > 0) {
    result.settings.emplace_back("extend", std::to_string(st.extend));
    result.settings.emplace_back("added_oracle_episodes", std::to_string(st.added_oracle_episodes));
    if (!std::isnan(st.extend_actor_entropy)) result.settings.emplace_back("extend_actor_entropy", io::number(st.extend_actor_entropy));
  }
  result.extras.emplace_back("optimal_is", io::json_string("the reacher oracle's mean return (a lower bound on the optimum)"));
  std::vector<std::string> files;
  std::mutex files_mutex;
  // The heatmap files of this study: an earlier run's are removed first, unless resuming (its maps
  // of the phases before the stop are this run's), so that the folder holds this study's alone.
  std::vector<std::string> heatmap_names;
  if (!st.heatmap_dir.empty()) {
    for (const auto m : st.variants)
      for (std::size_t ph = 0; ph < st.schedule.phases.size(); ++ph)
        for (const char* ext : {".svg", ".csv"})
          heatmap_names.push_back(reacher_heatmap_stem(st.heatmap_dir, reacher_method_name(st.method, m), st.heatmap_run,
                                                       static_cast<int>(ph) + 1) + ext);
    heatmap_names.push_back(st.heatmap_dir + "/" + to_string(st.method) + "_reward_model" +
                            (st.heatmap_run ? "_run" + std::to_string(st.heatmap_run) : "") + ".svg");
    std::error_code ec;
    if (!st.resume && !st.report)
      for (const auto& f : heatmap_names) std::filesystem::remove(f, ec);
  }
  std::atomic<std::int64_t> resumed{0}, cheap{0}, resumed_cheap{0};
  const std::size_t jobs = st.variants.size() * static_cast<std::size_t>(st.runs);
  if (st.report) out.saved_steps.assign(jobs, -1);
  ProgressOptions po;
  po.stream = st.report ? nullptr : progress;
  po.label = std::string("reacher ") + to_string(st.method);
  po.total_steps = static_cast<std::int64_t>(jobs) * (st.schedule.total_steps() + st.extend);
  po.resumed = &resumed;
  po.cheap = &cheap;
  po.resumed_cheap = &resumed_cheap;
  for (const auto m : st.variants)
    for (const auto& [a, b] : reacher_random_steps(st, m)) po.cheap_total += static_cast<std::int64_t>(st.runs) * (b - a);
  // A phase 1 shared by the variants: each keep run saves its state at phase 1's end, and each
  // reset run without a state of its own goes on from it: waiting for its keep run when both run
  // here (keep's jobs come first, so the wait ends, or the board is aborted when a job fails),
  // else from the file a keep process left.
  const auto index_of = [&](ReplayMode m) { return std::find(st.variants.begin(), st.variants.end(), m) - st.variants.begin(); };
  const auto n_variants = static_cast<std::ptrdiff_t>(st.variants.size());
  const bool share = !st.report && !st.checkpoint_dir.empty() && st.schedule.phases.size() > 1 && st.variants_agree_but_replay();
  const bool keep_here = share && index_of(ReplayMode::keep) < n_variants;
  const bool wait_here = keep_here && index_of(ReplayMode::keep) < index_of(ReplayMode::reset);
  detail::PhaseOneBoard board(st.runs);
  std::vector<char> took(static_cast<std::size_t>(st.runs), 0);
  std::vector<std::string> notes(static_cast<std::size_t>(st.runs));
  const auto t0 = std::chrono::steady_clock::now();
  result.runs = run_parallel(
      jobs, st.threads,
      [&](std::size_t i, std::atomic<std::int64_t>& steps) {
        const ReplayMode mode = st.variants[i / static_cast<std::size_t>(st.runs)];
        const int run = static_cast<int>(i % static_cast<std::size_t>(st.runs));
        struct Settle {  // a keep run that ends without saving releases its reset run (a failure aborts)
          detail::PhaseOneBoard& board;
          int run;
          bool active;
          ~Settle() {
            if (active) board.settle(run, false);
          }
        } settle{board, run, share && mode == ReplayMode::keep};
        try {
          RunControl c;
          c.heatmap_files = &files;
          c.heatmap_mutex = &files_mutex;
          c.resumed_steps = &resumed;
          c.cheap = reacher_random_steps(st, mode);
          c.cheap_steps = &cheap;
          c.resumed_cheap_steps = &resumed_cheap;
          if (!st.checkpoint_dir.empty()) {
            c.checkpoint_path = st.checkpoint_dir + "/" + reacher_method_name(st.method, mode) + "_run" + std::to_string(run) + ".state";
            c.checkpoint_every = st.checkpoint_every;
            c.resume = st.resume;
            c.checkpoint_kind = detail::planet_kind(st, mode, run);
            c.kind_labels = detail::planet_kind_labels(st, mode);
            c.keep_final_state = true;
            c.reschedule = st.reschedule;
            if (st.report) {
              c.resume = true;
              c.report_only = true;
              c.loaded_steps = &out.saved_steps[i];
            }
          }
          bool took_phase1 = false;
          if (share && mode == ReplayMode::keep) {
            c.phase1_out = reacher_phase1_path(st, run);
            c.phase1_saved = [&board, run](bool saved) { board.settle(run, saved); };
          }
          if (share && mode == ReplayMode::reset) {
            c.took_phase1 = &took_phase1;
            c.phase1_note = &notes[static_cast<std::size_t>(run)];
            c.phase1_source = [&st, &board, wait_here, run]() -> std::optional<std::pair<std::string, std::string>> {
              const std::string path = reacher_phase1_path(st, run);
              const bool saved = wait_here ? board.wait(run) : st.resume && detail::file_exists(path);
              if (!saved) return std::nullopt;
              return std::pair{path, detail::planet_kind(st, ReplayMode::keep, run)};
            };
          }
          RunResult r = run_reacher(st, mode, run, steps, c);
          if (took_phase1) took[static_cast<std::size_t>(run)] = 1;
          return r;
        } catch (...) {
          settle.active = false;  // a failure is no word: the reset run must not train phase 1 itself
          board.abort(std::current_exception());  // a reset run waiting for a keep run stops too
          throw;
        }
      },
      po);
  for (int run = 0; run < st.runs; ++run)
    if (took[static_cast<std::size_t>(run)]) out.shared_phase1.push_back(run);
  out.phase1_notes = std::move(notes);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (st.report) return out;
  detail::summarize_study(result);
  if (!st.heatmap_dir.empty()) {  // the figure, also from maps an earlier, resumed process wrote
    using Env = ReacherLoCA<>;
    std::vector<std::string> names;
    std::vector<std::vector<io::Heatmap>> maps;
    for (const auto m : st.variants) {
      names.push_back(reacher_method_name(st.method, m));
      maps.emplace_back();
      for (std::size_t ph = 0; ph < st.schedule.phases.size(); ++ph) {
        const auto h = detail::read_heatmap_csv(
            reacher_heatmap_stem(st.heatmap_dir, names.back(), st.heatmap_run, static_cast<int>(ph) + 1) + ".csv",
            reacher_heatmap_frame<Env>(""));
        if (h) maps.back().push_back(*h);
      }
      if (maps.back().size() != st.schedule.phases.size()) maps.clear();
      if (maps.empty()) break;
    }
    if (!maps.empty()) {
      const std::string path =
          st.heatmap_dir + "/" + to_string(st.method) + "_reward_model" + (st.heatmap_run ? "_run" + std::to_string(st.heatmap_run) : "") + ".svg";
      io::write_file_atomically(path, reacher_reward_figure(std::string(st.method == DeepMethod::dreamerv2 ? "DreamerV2" : "PlaNet") +
                                                                " (run " + std::to_string(st.heatmap_run) +
                                                                "): the reward model per physics step at the end of each phase",
                                                            reacher_reward_panels(names, std::move(maps))));
    }
  }
  if (!st.behaviour_dir.empty())
    for (const auto m : st.variants)
      for (int run = 0; run < st.runs; ++run) {
        const std::string name = reacher_method_name(st.method, m);
        if (auto b = detail::read_behaviour(detail::behaviour_path(st.behaviour_dir, name, run), name, run))
          out.behaviour.push_back(*b);
      }
  files.clear();  // the study's heatmap files there are, also those a resumed process wrote earlier
  for (const auto& f : heatmap_names)
    if (detail::file_exists(f)) files.push_back(f);
  std::sort(files.begin(), files.end());
  out.heatmap_files = std::move(files);
  return out;
}

}  // namespace driver
