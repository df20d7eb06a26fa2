// reacher_study.hpp - the `loca reacher --method planet|dreamerv2` study (Figure 3's PlaNet and
// DreamerV2 panels and the reward heatmaps of Figures 4 and B.4): runs of each replay variant,
// their summaries, checkpoints and heatmaps. Part of the driver, not of the library; defined in
// reacher_study.cpp.
#ifndef LOCA_DRIVER_REACHER_STUDY_HPP
#define LOCA_DRIVER_REACHER_STUDY_HPP

#include <array>
#include <atomic>
#include <optional>
#include <ostream>
#include <string>
#include <vector>

#include "driver.hpp"
#include "studies.hpp"

namespace driver {

/// Which networks and observations: the CPU configuration (state vector, PlaNetCpuConfig), the
/// paper's (64 x 64 pixels, PlaNet's sizes), or the pixel one (the CPU configuration's networks,
/// parameters and schedule, learning from 64 x 64 pixels: PlaNetPixelConfig).
enum class DeepConfig : std::uint8_t { cpu = 0, paper = 1, pixels = 2 };
constexpr auto enum_names(DeepConfig) {
  return std::array{Named<DeepConfig>{DeepConfig::cpu, "cpu"}, Named<DeepConfig>{DeepConfig::paper, "paper"},
                    Named<DeepConfig>{DeepConfig::pixels, "pixels"}};
}

/// Which deep model-based method.
enum class DeepMethod : std::uint8_t { planet = 0, dreamerv2 = 1 };
constexpr auto enum_names(DeepMethod) {
  return std::array{Named<DeepMethod>{DeepMethod::planet, "planet"}, Named<DeepMethod>{DeepMethod::dreamerv2, "dreamerv2"}};
}

struct ReacherStudy {
  DeepMethod method = DeepMethod::planet;
  DeepConfig config = DeepConfig::cpu;
  std::vector<ReplayMode> variants{ReplayMode::keep, ReplayMode::reset};
  int runs = 5;
  std::uint64_t seed = 1;
  int threads = 0;
  /// Each replay variant's parameters (index: ReplayMode), its own setting as in Figure 3.
  std::array<PlaNetParams, 2> planet{planet_cpu_params(ReplayMode::keep), planet_cpu_params(ReplayMode::reset)};
  std::array<DreamerV2Params, 2> dreamer{dreamerv2_cpu_params(ReplayMode::keep), dreamerv2_cpu_params(ReplayMode::reset)};
  Schedule schedule = planet_cpu_schedule();  ///< PlaNet's; DreamerV2's is dreamerv2_cpu_schedule()
  int oracle_episodes = 1000;  ///< evaluation starts of the oracle behind "fraction of optimal"
  std::string heatmap_dir;     ///< empty: no heatmaps; else the reward model of run heatmap_run at each phase end
  int heatmap_run = 0;
  std::string checkpoint_dir;
  std::int64_t checkpoint_every = 0;
  bool resume = false;
  /// The parameters variant `m` runs with (its replay set to m).
  PlaNetParams planet_params(ReplayMode m) const {
    PlaNetParams p = planet[static_cast<std::size_t>(m)];
    p.replay = m;
    return p;
  }
  DreamerV2Params dreamer_params(ReplayMode m) const {
    DreamerV2Params p = dreamer[static_cast<std::size_t>(m)];
    p.replay = m;
    return p;
  }
  /// The configuration's parameters for both variants (the paper's picks, else the CPU's).
  void set_defaults() {
    for (const ReplayMode m : {ReplayMode::keep, ReplayMode::reset}) {
      const auto i = static_cast<std::size_t>(m);
      planet[i] = config == DeepConfig::paper ? planet_paper_params(m) : planet_cpu_params(m);
      dreamer[i] = config == DeepConfig::paper ? dreamerv2_paper_params(m) : dreamerv2_cpu_params(m);
    }
  }
  void validate() const;
};

/// Calls f(name, field) for every hyperparameter of q (PlaNetParams or DreamerV2Params, const or
/// not), in the order of its fields(): the one list of the study's checkpoint names and JSON, and
/// of a sweep run's signature and record.
template <class Params, class F>
void hyperparameters(Params& q, F&& f) {
  for_each_field(q, [&](const FieldInfo& i, auto& v) { f(i.name, v); });
}

/// "planet-keep", "planet-reset", "dreamerv2-keep", "dreamerv2-reset".
inline std::string reacher_method_name(DeepMethod d, ReplayMode m) {
  return std::string(to_string(d)) + "-" + to_string(m);
}
inline std::string planet_method_name(ReplayMode m) { return reacher_method_name(DeepMethod::planet, m); }

struct ReacherStudyResult {
  StudyResult study;
  std::vector<std::string> heatmap_files;
};

/// One run of one variant of st.method (the CSV's method reacher_method_name(st.method, mode),
/// run index `run`).
RunResult run_reacher(const ReacherStudy& st, ReplayMode mode, int run, std::atomic<std::int64_t>& steps,
                      const RunControl& control = {});
/// run_reacher for PlaNet (st.method is ignored).
RunResult run_planet(const ReacherStudy& st, ReplayMode mode, int run, std::atomic<std::int64_t>& steps,
                     const RunControl& control = {});

/// Every variant x run on st.threads threads, summarised against the reacher oracle. With
/// st.heatmap_dir, run st.heatmap_run's reward model at each phase end goes there as an SVG and a
/// CSV per variant and phase, and the figure of all of them as one SVG.
ReacherStudyResult run_reacher_study(const ReacherStudy& st, std::ostream* progress = nullptr);

/// The decisions [begin, end) of a run of variant m that act at random (the seed episodes, and
/// with the reset the refill at each phase's start): cheap next to training, for the progress
/// estimate.
std::vector<std::pair<std::int64_t, std::int64_t>> reacher_random_steps(const ReacherStudy& st, ReplayMode m);

/// The heatmap files of variant `method`'s run `run` at the end of phase `phase` (1-based),
/// without the extension (.svg, .csv), under `dir`.
std::string reacher_heatmap_stem(const std::string& dir, const std::string& method, int run, int phase);

/// The panels of the paper's reward-model figure (Figure 4; PlaNet's, Figure B.4):
/// phase 1's map (of the last variant, the reset when it is studied), then each variant's phases
/// 2, 3, ..., titled with the phase and the variant, on one colour scale ([0, 4] widened to every
/// value); `maps[v][k]` is variant `variants[v]`'s map at the end of phase k + 1.
std::vector<io::Heatmap> reacher_reward_panels(const std::vector<std::string>& variants,
                                               std::vector<std::vector<io::Heatmap>> maps);
/// The panels side by side in one SVG under `title`.
std::string reacher_reward_figure(const std::string& title, std::vector<io::Heatmap> panels);

/// What `predict(observation)` (a model's reward per decision) says per physics step with the
/// finger at p and the arm at rest, posed by inverse kinematics (elbow +1); nullopt out of reach.
template <class Env, class Predict>
std::optional<double> reacher_reward_at(Predict& predict, Env& env, const Eigen::Vector2d& p) {
  const auto q = reacher::inverse_kinematics(p, 1, env.model().wrist_range);
  if (!q) return std::nullopt;
  reacher::Joints s;
  s.q1 = (*q)(0);
  s.q2 = (*q)(1);
  return predict(env.reset_to(s)) / Env::action_repeat;
}

/// A reward-model heatmap over finger positions without its values: n x n cells over
/// [-0.25, 0.25]^2, circles at the reward discs of T1 and T2, the T1-zone dashed, the colour scale
/// at least [0, 4].
template <class Env>
io::Heatmap reacher_heatmap_frame(const std::string& title, int n = 40) {
  io::Heatmap h;
  h.title = title;
  h.x_label = "finger x (m)";
  h.y_label = "finger y (m)";
  h.value_label = "predicted reward per physics step";  // circles: the reward discs; dashed: the T1-zone
  h.x0 = h.y0 = -0.25;
  h.x1 = h.y1 = 0.25;
  h.nx = h.ny = n;
  h.colour_range = std::pair{0.0, 4.0};
  using S = io::Heatmap::Shape;
  const Eigen::Vector2d t1 = reacher::target_t1(), t2 = reacher::target_t2();
  const double rr = Env::reward_radius;
  h.shapes = {S{S::ellipse, t1.x(), t1.y(), rr, rr, "T1", false}, S{S::ellipse, t2.x(), t2.y(), rr, rr, "T2", false},
              S{S::ellipse, t1.x(), t1.y(), Env::zone_radius, Env::zone_radius, "", true}};  // dashed: the T1-zone
  return h;
}

/// The reward model of `predict(observation)` over finger positions, one physics step's worth
/// (the model predicts a decision's reward: action_repeat physics steps), with the arm posed at
/// rest by inverse kinematics (elbow +1). Cells out of the arm's reach are NaN.
template <class Env, class Predict>
io::Heatmap reacher_reward_heatmap(Predict&& predict, const std::string& title, int n = 40) {
  io::Heatmap h = reacher_heatmap_frame<Env>(title, n);
  Env env;
  for (int r = 0; r < n; ++r)
    for (int c = 0; c < n; ++c) {
      const Eigen::Vector2d p(h.x0 + (c + 0.5) * (h.x1 - h.x0) / n, h.y0 + (r + 0.5) * (h.y1 - h.y0) / n);
      h.values.push_back(reacher_reward_at(predict, env, p).value_or(std::numeric_limits<double>::quiet_NaN()));
    }
  return h;
}

/// What the reward model predicts (per physics step, the arm at rest) over the finger positions
/// of T1's and T2's reward discs (within 0.06 of the target, a 21 x 21 grid), in `task`:
/// RewardProbe's t1 and t2 are the means, t2_covered the share of T2's positions predicted at
/// least half of T2's true reward.
template <class Env, class Predict>
RewardProbe reacher_reward_probe(Predict&& predict, Task task) {
  RewardProbe p;
  p.t1_true = terminal_reward(task, Terminal::T1);
  p.t2_true = terminal_reward(task, Terminal::T2);
  Env env;
  const auto disc = [&](const Eigen::Vector2d& centre, double* covered) {
    double sum = 0;
    int n = 0, high = 0;
    for (int i = 0; i < 21; ++i)
      for (int j = 0; j < 21; ++j) {
        const Eigen::Vector2d d((i - 10) * 0.006, (j - 10) * 0.006);
        if (d.norm() > Env::reward_radius) continue;
        const auto predicted = reacher_reward_at(predict, env, Eigen::Vector2d(centre + d));
        if (!predicted) continue;
        const double r = *predicted;
        sum += r;
        high += r >= 0.5 * p.t2_true ? 1 : 0;
        ++n;
      }
    if (covered) *covered = n ? static_cast<double>(high) / n : 0.0;
    return n ? sum / n : std::numeric_limits<double>::quiet_NaN();
  };
  p.t1 = disc(reacher::target_t1(), nullptr);
  p.t2 = disc(reacher::target_t2(), &p.t2_covered);
  return p;
}

}  // namespace driver

#endif
