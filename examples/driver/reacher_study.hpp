// reacher_study.hpp - the `loca reacher --method planet|dreamerv2` study (Figure 3's PlaNet and
// DreamerV2 panels and the reward heatmaps of Figures 4 and B.4): runs of each replay variant,
// their summaries, checkpoints and heatmaps. Part of the driver, not of the library; defined in
// reacher_study.cpp.
#ifndef LOCA_DRIVER_REACHER_STUDY_HPP
#define LOCA_DRIVER_REACHER_STUDY_HPP

#include <array>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <exception>
#include <limits>
#include <mutex>
#include <optional>
#include <ostream>
#include <string>
#include <utility>
#include <vector>

#include "driver.hpp"
#include "studies.hpp"

namespace driver {

/// Which networks and observations: the CPU configuration (state vector, PlaNetCpuConfig), the
/// paper's (64 x 64 pixels, PlaNet's sizes), or the pixel one (the CPU configuration's parameters
/// and schedule, learning from 64 x 64 pixels: PlaNetPixelConfig, whose RSSM is wider).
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
  Schedule schedule = planet_cpu_schedule();  ///< PlaNet's (pixels: planet_pixel_schedule()); DreamerV2's is dreamerv2_cpu_schedule() (pixels: dreamerv2_pixel_schedule())
  int oracle_episodes = 1000;  ///< evaluation starts of the oracle behind "fraction of optimal"
  std::string heatmap_dir;     ///< empty: no heatmaps; else the reward model of run heatmap_run at each phase end
  int heatmap_run = 0;
  std::string checkpoint_dir;
  std::int64_t checkpoint_every = 0;
  bool resume = false;
  std::string behaviour_dir;   ///< DreamerV2: non-empty: each run's BehaviourProbe at its end, as a CSV there
  int behaviour_starts = 100;  ///< the probe's evaluation starts
  /// An intervention on finished runs: > 0: after its end (its final state, resumed or reached)
  /// each run goes on for `extend` more decisions of the last phase; not saved, so the study's
  /// final states stay as they are. The results are the extended runs'.
  std::int64_t extend = 0;
  /// With `extend`, DreamerV2: this many episodes of the oracle in the last phase's task, from its
  /// training starts, join the replay buffer first (does the buffer's content hold the agent back?).
  int added_oracle_episodes = 0;
  /// With `extend`, DreamerV2: the actor's entropy weight eta of the extension (NaN: the run's).
  double extend_actor_entropy = std::numeric_limits<double>::quiet_NaN();
  /// Train nothing: read each run's saved state in checkpoint_dir (where it stands: its steps and
  /// evaluations so far) and write no file.
  bool report = false;
  /// With `resume`: a saved state made under another schedule, in a phase that is still running,
  /// goes on under this study's schedule (loca::Experiment::reschedule).
  bool reschedule = false;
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
  /// True when the variants' parameters agree in everything but the replay. Then phase 1 is the
  /// same run for both (the replay acts from phase 2 on), and with a checkpoint_dir each keep run
  /// saves its state at phase 1's end (reacher_phase1_path) for its reset run to go on from:
  /// the study's results are those of variants run apart, bit for bit, at less cost.
  bool variants_agree_but_replay() const;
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

/// What a DreamerV2 run's final world model, actor and critic make of the last phase's task
/// (`--behaviour`): where the actor's episodes end, and whether the model and the critic value
/// the oracle's route above the actor's. Means over the same evaluation starts for every run.
struct BehaviourProbe {
  std::string method;
  int run = 0;
  double starts = 0;                    ///< evaluation starts
  double actor_return = 0;              ///< the actor's mean return (tanh of its mean, as evaluated)
  double oracle_return = 0;             ///< the oracle's on the same starts
  double actor_t1 = 0, actor_t2 = 0;    ///< share of the actor's episodes ending on T1's / T2's reward disc
  double oracle_t2 = 0;                 ///< share of the oracle's ending on T2's
  double model_actor = 0, model_oracle = 0;  ///< the reward model's discounted return (the agent's
                                             ///< gamma) of the actor's / the oracle's episodes, the
                                             ///< belief filtered on their observations
  double true_actor = 0, true_oracle = 0;    ///< their true discounted returns
  double value_start = 0;               ///< the critic at the starts
  double value_t1 = 0, value_t2 = 0;    ///< the critic over T1's / T2's reward disc, the arm at rest
  double stays_t2 = 0;                  ///< started at rest on T2: share of the actor's decisions there
  /// Imagination from T2 at rest (the first belief's likeliest state), as the actor learns: the
  /// prior over the agent's horizon, 64 samples. The mean predicted reward per decision and the
  /// lambda-return (the critic's values), under zero torque (the arm stays) and under the actor's
  /// own samples; beside them the true reward at the same states (the start's, then the next
  /// decisions') of zero torque and of the actor (tanh of its mean).
  double imagined_stay_t2 = 0, imagined_actor_t2 = 0, true_stay_t2 = 0, true_actor_t2 = 0;
  double return_stay_t2 = 0, return_actor_t2 = 0;
  /// The lambda-return of the actions between: (1 - s) times the actor's sample, s = 1/4, 1/2,
  /// 3/4 (s = 0: the actor, s = 1: zero torque). Rising with s: no barrier on the way to staying.
  double return_t2_s25 = 0, return_t2_s50 = 0, return_t2_s75 = 0;
  /// The actor's action (tanh of its mean) at T2 at rest, per joint: +-1 is full torque, where
  /// tanh's slope, and the gradient through it, is near 0.
  double action_t2_1 = 0, action_t2_2 = 0;
  double sd = 0;                        ///< the actor's mean standard deviation along its episodes
  double saturated = 0;                 ///< share of its action components with |tanh(mean)| > 0.99
  /// Share of the replay buffer's steps with the finger on T1's / T2's disc: where imagination
  /// starts (state observations; NaN from pixels).
  double replay_t1 = std::numeric_limits<double>::quiet_NaN(), replay_t2 = std::numeric_limits<double>::quiet_NaN();
  /// The numbers' names, in the order of the file's columns.
  static constexpr std::pair<const char*, double BehaviourProbe::*> numbers[] = {
      {"starts", &BehaviourProbe::starts},           {"actor_return", &BehaviourProbe::actor_return},
      {"oracle_return", &BehaviourProbe::oracle_return}, {"actor_t1", &BehaviourProbe::actor_t1},
      {"actor_t2", &BehaviourProbe::actor_t2},       {"oracle_t2", &BehaviourProbe::oracle_t2},
      {"model_actor", &BehaviourProbe::model_actor}, {"model_oracle", &BehaviourProbe::model_oracle},
      {"true_actor", &BehaviourProbe::true_actor},   {"true_oracle", &BehaviourProbe::true_oracle},
      {"value_start", &BehaviourProbe::value_start}, {"value_t1", &BehaviourProbe::value_t1},
      {"value_t2", &BehaviourProbe::value_t2},       {"stays_t2", &BehaviourProbe::stays_t2},
      {"imagined_stay_t2", &BehaviourProbe::imagined_stay_t2}, {"imagined_actor_t2", &BehaviourProbe::imagined_actor_t2},
      {"true_stay_t2", &BehaviourProbe::true_stay_t2}, {"true_actor_t2", &BehaviourProbe::true_actor_t2},
      {"return_stay_t2", &BehaviourProbe::return_stay_t2}, {"return_actor_t2", &BehaviourProbe::return_actor_t2},
      {"return_t2_s25", &BehaviourProbe::return_t2_s25}, {"return_t2_s50", &BehaviourProbe::return_t2_s50},
      {"return_t2_s75", &BehaviourProbe::return_t2_s75},
      {"action_t2_1", &BehaviourProbe::action_t2_1}, {"action_t2_2", &BehaviourProbe::action_t2_2},
      {"sd", &BehaviourProbe::sd},                   {"saturated", &BehaviourProbe::saturated},
      {"replay_t1", &BehaviourProbe::replay_t1},     {"replay_t2", &BehaviourProbe::replay_t2}};
};

namespace detail {
/// Per run, whether its keep run's state at phase 1's end has been saved for its reset run
/// (ReacherStudy::variants_agree_but_replay); the first word on a run stands. A failed job
/// aborts it: run_parallel then starts no more jobs, so a keep run may never come to say.
class PhaseOneBoard {
 public:
  explicit PhaseOneBoard(int runs) : saved_(static_cast<std::size_t>(runs), -1) {}
  void settle(int run, bool saved) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      int& s = saved_[static_cast<std::size_t>(run)];
      if (s < 0) s = saved ? 1 : 0;
    }
    changed_.notify_all();
  }
  /// A job failed with `error` (the first one stands).
  void abort(std::exception_ptr error) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      if (!error_) error_ = std::move(error);
    }
    changed_.notify_all();
  }
  /// Waits until run `run`'s keep run has said; true when it saved its state. Rethrows the
  /// failure that aborted the study first (so that whichever job reports it, it is that one).
  bool wait(int run) {
    std::unique_lock<std::mutex> lock(mutex_);
    changed_.wait(lock, [&] { return error_ || saved_[static_cast<std::size_t>(run)] >= 0; });
    if (saved_[static_cast<std::size_t>(run)] < 0) std::rethrow_exception(error_);
    return saved_[static_cast<std::size_t>(run)] == 1;
  }

 private:
  std::mutex mutex_;
  std::condition_variable changed_;
  std::vector<int> saved_;  // -1: not yet known
  std::exception_ptr error_;
};
}  // namespace detail

struct ReacherStudyResult {
  StudyResult study;
  std::vector<std::string> heatmap_files;
  std::vector<BehaviourProbe> behaviour;  ///< --behaviour: one per DreamerV2 run
  /// With `report`: each run's step in its saved state, -1 where it has none (in the order of
  /// study.runs, whose evaluations are those so far; nothing is summarised).
  std::vector<std::int64_t> saved_steps;
  /// The reset runs that went on from their keep run's state at phase 1's end instead of
  /// training phase 1 (ReacherStudy::variants_agree_but_replay).
  std::vector<int> shared_phase1;
  /// Per reset run (index: run), why a phase-1 state it found was passed over (empty: none was).
  std::vector<std::string> phase1_notes;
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

/// Where run `run`'s keep variant saves its state at phase 1's end for its reset run, in
/// st.checkpoint_dir (ReacherStudy::variants_agree_but_replay).
std::string reacher_phase1_path(const ReacherStudy& st, int run);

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
/// The arm at rest with the finger at p, posed by inverse kinematics (elbow +1); nullopt out of
/// reach.
template <class Env>
std::optional<reacher::Joints> reacher_rest_pose(const Env& env, const Eigen::Vector2d& p) {
  const auto q = reacher::inverse_kinematics(p, 1, env.model().wrist_range);
  if (!q) return std::nullopt;
  reacher::Joints s;
  s.q1 = (*q)(0);
  s.q2 = (*q)(1);
  return s;
}

template <class Env, class Predict>
std::optional<double> reacher_reward_at(Predict& predict, Env& env, const Eigen::Vector2d& p) {
  const auto s = reacher_rest_pose(env, p);
  if (!s) return std::nullopt;
  return predict(env.reset_to(*s)) / Env::action_repeat;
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

/// Calls f(observation) for each finger position of the reward disc around `centre` (within
/// Env::reward_radius, a 21 x 21 grid) that the arm reaches, posed at rest (elbow +1).
template <class Env, class F>
void for_disc_poses(Env& env, const Eigen::Vector2d& centre, F&& f) {
  for (int i = 0; i < 21; ++i)
    for (int j = 0; j < 21; ++j) {
      const Eigen::Vector2d d((i - 10) * 0.006, (j - 10) * 0.006);
      if (d.norm() > Env::reward_radius) continue;
      if (const auto s = reacher_rest_pose(env, Eigen::Vector2d(centre + d))) f(env.reset_to(*s));
    }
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
    for_disc_poses(env, centre, [&](const auto& o) {
      const double r = predict(o) / Env::action_repeat;
      sum += r;
      high += r >= 0.5 * p.t2_true ? 1 : 0;
      ++n;
    });
    if (covered) *covered = n ? static_cast<double>(high) / n : 0.0;
    return n ? sum / n : std::numeric_limits<double>::quiet_NaN();
  };
  p.t1 = disc(reacher::target_t1(), nullptr);
  p.t2 = disc(reacher::target_t2(), &p.t2_covered);
  return p;
}

/// Adds `episodes` episodes of the oracle (its grid, refinements and openings) in `task`, from
/// starts of kind `start` drawn with `rng`, to the agent's replay buffer (Agent::remember).
template <class Env, class Agent>
void remember_oracle_episodes(Agent& agent, Task task, Start start, int episodes, Rng& rng) {
  detail::require(episodes >= 0, "remember_oracle_episodes: episodes must not be negative");
  Env env;
  env.set_task(task);
  Rng unused(0);  // the reacher's dynamics draw nothing
  for (int i = 0; i < episodes; ++i) {
    const reacher::Joints s = env.sample_start(start, rng);
    const reacher::OraclePlan plan = reacher::oracle_plan(env, s, task);
    std::vector<typename Env::Observation> observations{env.reset_to(s)};
    std::vector<typename Env::Action> actions;
    std::vector<double> rewards;
    for (int k = 0; k < Env::decisions_per_episode; ++k) {
      actions.push_back(plan.action(k, env.model(), env.state()));
      auto r = env.step(actions.back(), unused);
      observations.push_back(std::move(r.observation));
      rewards.push_back(r.reward);
      if (r.terminated || r.truncated) break;
    }
    agent.remember(observations, actions, rewards);
  }
}

/// A DreamerV2's BehaviourProbe in `task` from `starts` evaluation starts drawn with Rng(seed),
/// the same for every run; the belief's samples from Rng(seed + 1), the imagination's from
/// Rng(seed + 2). The oracle searches its grid and refinements (no openings): the route to T2,
/// not the last fraction of its return.
template <class Env, class Agent>
BehaviourProbe behaviour_probe(Agent& agent, Task task, int starts, std::uint64_t seed) {
  detail::require(starts >= 1, "behaviour_probe: starts must be at least 1");
  using S = typename Agent::S;
  using Vec = typename Agent::Vec;
  using Model = typename Agent::Model;
  Env env;
  env.set_task(task);
  Rng start_rng(seed), rng(seed + 1);
  nn::Tape<S> tape;
  Vec h, z, previous, x(Agent::inputs);
  const double gamma = agent.params().discount;
  const auto on = [&](const Eigen::Vector2d& target) {
    return (reacher::finger(env.state()) - target).norm() <= Env::reward_radius;
  };
  // One episode from `start`: at each decision the behaviour at the belief, then action(k, it);
  // the belief filtered on the observations. The reward model's prediction for decision k is
  // read at the belief after its observation, as training pairs them.
  struct Episode {
    double truth = 0, model = 0, total = 0;  ///< discounted true and predicted returns; the true return
    double first_value = 0;                  ///< the critic at the first belief
    double sd = 0, saturated = 0;            ///< sums over the action components of the behaviour
    int on_t2 = 0;                           ///< decisions that end on T2's disc
    double early = 0;  ///< true rewards at the first `horizon` states (the start's, then decisions 0 .. horizon - 2)
  };
  const int horizon = agent.params().horizon;
  const auto episode = [&](const reacher::Joints& start, auto&& action) {
    typename Env::Observation o = env.reset_to(start);
    h.setZero(Model::H);
    z.setZero(Model::Z);
    previous.setZero(Agent::A);
    Agent::features(o, x);
    agent.model().update_belief(tape, h, z, previous, x, rng);
    Episode e;
    e.early = Env::step_reward(task, reacher::finger(start)) * Env::action_repeat;  // as imagination's r_0
    double w = 1.0;
    for (int k = 0; k < Env::decisions_per_episode; ++k) {
      const auto b = agent.behaviour_at(h, z);
      if (k == 0) e.first_value = b.value;
      e.sd += b.sd.sum();
      for (int i = 0; i < Agent::A; ++i) e.saturated += std::abs(std::tanh(b.mean(i))) > 0.99 ? 1 : 0;
      const typename Env::Action a = action(k, b);
      auto r = env.step(a, rng);
      for (int i = 0; i < Agent::A; ++i) previous(i) = static_cast<S>(a(i));
      Agent::features(r.observation, x);
      agent.model().update_belief(tape, h, z, previous, x, rng);
      e.truth += w * r.reward;
      e.model += w * static_cast<double>(agent.model().reward_at(tape, h, z));
      e.total += r.reward;
      if (k < horizon - 1) e.early += r.reward;
      e.on_t2 += on(reacher::target_t2()) ? 1 : 0;
      w *= gamma;
    }
    return e;
  };
  const auto actor = [](int, const auto& b) { return typename Env::Action(b.mean.array().tanh().matrix()); };
  reacher::OracleParams op;
  op.openings = 0;
  BehaviourProbe out;
  double sd = 0, saturated = 0;
  for (int i = 0; i < starts; ++i) {
    const reacher::Joints start = env.sample_start(Start::evaluation, start_rng);
    const Episode a = episode(start, actor);
    out.actor_return += a.total;
    out.true_actor += a.truth;
    out.model_actor += a.model;
    out.value_start += a.first_value;
    sd += a.sd;
    saturated += a.saturated;
    out.actor_t1 += on(reacher::target_t1()) ? 1 : 0;
    out.actor_t2 += on(reacher::target_t2()) ? 1 : 0;
    const reacher::OraclePlan plan = reacher::oracle_plan(env, start, task, op);
    const Episode o = episode(start, [&](int k, const auto&) { return plan.action(k, env.model(), env.state()); });
    out.oracle_return += o.total;
    out.true_oracle += o.truth;
    out.model_oracle += o.model;
    out.oracle_t2 += on(reacher::target_t2()) ? 1 : 0;
  }
  for (double BehaviourProbe::*m : {&BehaviourProbe::actor_return, &BehaviourProbe::true_actor, &BehaviourProbe::model_actor,
                                    &BehaviourProbe::value_start, &BehaviourProbe::actor_t1, &BehaviourProbe::actor_t2,
                                    &BehaviourProbe::oracle_return, &BehaviourProbe::true_oracle, &BehaviourProbe::model_oracle,
                                    &BehaviourProbe::oracle_t2})
    out.*m /= starts;
  const double components = static_cast<double>(starts) * Env::decisions_per_episode * Agent::A;
  out.sd = sd / components;
  out.saturated = saturated / components;
  out.starts = starts;
  // The critic over each reward disc, the arm at rest (the first step's most likely belief).
  const auto disc_value = [&](const Eigen::Vector2d& centre) {
    double sum = 0;
    int n = 0;
    for_disc_poses(env, centre, [&](const typename Env::Observation& obs) {
      Agent::features(obs, x);
      const auto [h0, z0] = agent.model().first_belief_mean(tape, x);
      sum += agent.behaviour_at(h0, z0).value;
      ++n;
    });
    return sum / n;
  };
  out.value_t1 = disc_value(reacher::target_t1());
  out.value_t2 = disc_value(reacher::target_t2());
  // Started at rest with the finger on T2: does the actor stay?
  const auto at_t2 = reacher_rest_pose(env, reacher::target_t2());
  LOCA_ASSERT(at_t2.has_value(), "behaviour_probe: T2 out of reach");
  const Episode stay = episode(*at_t2, actor);
  out.stays_t2 = static_cast<double>(stay.on_t2) / Env::decisions_per_episode;
  const int early = std::min(horizon, Env::decisions_per_episode);
  out.true_actor_t2 = stay.early / early;
  out.true_stay_t2 = episode(*at_t2, [](int, const auto&) { return typename Env::Action(Env::Action::Zero()); }).early / early;
  // The imagination: rewards r_k at the features of steps 0 .. H-1, values v_0 .. v_H, and their
  // lambda-return R_0 as the actor's loss takes it (which reads the target critic, a copy at most
  // target_every updates old). The actions: (1 - s) times the actor's samples (s = 1: zero
  // torque); the same draws for every s, so that the returns differ by the actions alone.
  Agent::features(env.reset_to(*at_t2), x);
  const std::pair<Vec, Vec> belief_t2 = agent.model().first_belief_mean(tape, x);  // a lambda below reads it
  const Vec& h_t2 = belief_t2.first;
  const Vec& z_t2 = belief_t2.second;
  const auto at_rest = agent.behaviour_at(h_t2, z_t2);
  out.action_t2_1 = std::tanh(at_rest.mean(0));
  out.action_t2_2 = std::tanh(at_rest.mean(1));
  const Rng imagination_rng(seed + 2);
  const auto imagine = [&](double s, double& reward, double& ret) {
    Rng rng = imagination_rng;
    constexpr int samples = 64;
    reward = ret = 0;
    for (int j = 0; j < samples; ++j) {
      Vec hj = h_t2, zj = z_t2, a(Agent::A);
      nn::Tape<double> returns;
      std::vector<nn::Var> r, v;
      for (int k = 0;; ++k) {
        const auto b = agent.behaviour_at(hj, zj);
        v.push_back(returns.constant(Eigen::MatrixXd::Constant(1, 1, b.value)));
        if (k == horizon) break;
        const double rk = static_cast<double>(agent.model().reward_at(tape, hj, zj));
        reward += rk;
        r.push_back(returns.constant(Eigen::MatrixXd::Constant(1, 1, rk)));
        for (int i = 0; i < Agent::A; ++i)
          a(i) = s == 1 ? S(0) : static_cast<S>((1 - s) * std::tanh(b.mean(i) + b.sd(i) * rng.normal()));
        agent.model().prior_step(tape, hj, zj, a, rng);
      }
      ret += returns.value(lambda_returns(returns, r, v, gamma, agent.params().lambda)[0])(0, 0);
    }
    reward /= static_cast<double>(samples) * horizon;
    ret /= samples;
  };
  imagine(1, out.imagined_stay_t2, out.return_stay_t2);
  imagine(0, out.imagined_actor_t2, out.return_actor_t2);
  double unused_reward = 0;
  imagine(0.25, unused_reward, out.return_t2_s25);
  imagine(0.5, unused_reward, out.return_t2_s50);
  imagine(0.75, unused_reward, out.return_t2_s75);
  if constexpr (!Env::pixels) {  // the stored state's numbers 6-9 are 15 times the vectors to T1 and T2
    double n = 0, t1 = 0, t2 = 0;
    for (const auto& e : agent.replay().episodes)
      for (const auto& o : e.observations) {
        n += 1;
        t1 += std::hypot(o[6], o[7]) / 15.0 <= Env::reward_radius ? 1 : 0;
        t2 += std::hypot(o[8], o[9]) / 15.0 <= Env::reward_radius ? 1 : 0;
      }
    if (n > 0) out.replay_t1 = t1 / n, out.replay_t2 = t2 / n;
  }
  return out;
}

}  // namespace driver

#endif
