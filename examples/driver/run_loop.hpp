// run_loop.hpp - the one loop every study's run goes through (studies.cpp: gridworld's and
// MountainCarLoCA's methods; reacher_study.cpp: PlaNet and DreamerV2): resume from the run's
// checkpoint (or from another variant's state at phase 1's end), train phase by phase in chunks
// that stop at every checkpoint, probe and heatmap point, probe and draw at each phase end, and
// keep the final state; asked to stop (SIGINT, SIGTERM), save the state and stop. Part of the driver.
#ifndef LOCA_DRIVER_RUN_LOOP_HPP
#define LOCA_DRIVER_RUN_LOOP_HPP

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <exception>
#include <fstream>
#include <limits>
#include <optional>
#include <vector>

#include "studies.hpp"

namespace driver {

/// A stop asked for while runs save checkpoints (main's handler of SIGINT and SIGTERM): the
/// signal's number, 0 while none. Each such run saves its state before its next chunk and throws
/// Stopped; the command exits 128 + the signal, and the same command with --resume goes on.
inline std::atomic<int> stop_signal{0};
/// The runs now inside run_loop that save checkpoints: with none, a stop signal acts as by default.
inline std::atomic<int> saving_runs{0};
static_assert(std::atomic<int>::is_always_lock_free, "the stop flags are read and written in a signal handler");

/// Thrown by a run that saved its state because a stop was asked for.
struct Stopped : std::exception {
  const char* what() const noexcept override { return "stopped on a signal, the runs' states saved"; }
};

/// What a run does besides training; every callback gets the 0-based phase being trained.
template <class Probe, class Draw, class Fail>
struct RunHooks {
  std::int64_t chunk = 4096;       ///< training steps between looks at the hooks
  std::int64_t probe_every = 0;    ///< training steps between probes within a phase (0: none)
  std::int64_t heatmap_every = 0;  ///< training steps between heatmaps within a phase (0: none)
  bool probe_at_start = false;     ///< also probe before any training
  Probe probe;  ///< probe(phase) -> std::optional<RewardProbe> (nullopt: the agent has no reward model)
  Draw draw;    ///< draw(phase, at_end): the heatmaps of the moment
  Fail fail;    ///< fail(error): called when training throws (e.g. to name the run); then rethrown
};
template <class Probe, class Draw, class Fail>
RunHooks<Probe, Draw, Fail> run_hooks(std::int64_t chunk, std::int64_t probe_every, std::int64_t heatmap_every,
                                      bool probe_at_start, Probe probe, Draw draw, Fail fail) {
  return {chunk, probe_every, heatmap_every, probe_at_start, std::move(probe), std::move(draw), std::move(fail)};
}

/// Runs `exp` to its end under `control` (resume, checkpoints, the final state), counting its
/// steps into `steps`; returns the run's probes. A phase whose end the resumed state sits at
/// exactly is closed (probed and drawn) unless its probe was saved with the state. With
/// control.report_only it only loads the saved state.
template <class Exp, class Probe, class Draw, class Fail>
std::vector<RewardProbe> run_loop(Exp& exp, const RunControl& control, std::atomic<std::int64_t>& steps,
                                  RunHooks<Probe, Draw, Fail>& hooks) {
  const Schedule& sched = exp.schedule();
  std::vector<RewardProbe> probes;
  const auto cheap_in = [&](std::int64_t a, std::int64_t b) {  // steps of [a, b) in control.cheap
    std::int64_t n = 0;
    for (const auto& [lo, hi] : control.cheap) n += std::max<std::int64_t>(0, std::min(b, hi) - std::max(a, lo));
    return n;
  };
  const auto count_cheap = [&](std::int64_t a, std::int64_t b, bool restored) {
    const std::int64_t n = cheap_in(a, b);
    if (n == 0) return;
    if (control.cheap_steps) control.cheap_steps->fetch_add(n);
    if (restored && control.resumed_cheap_steps) control.resumed_cheap_steps->fetch_add(n);
  };
  bool loaded = false;
  if (control.resume && !control.checkpoint_path.empty() && detail::file_exists(control.checkpoint_path)) {
    loaded = true;
    const Schedule wanted = sched;  // the command's (exp's own is replaced by the loaded one)
    const std::string kind = detail::load_state_file(control.checkpoint_path, exp, control.checkpoint_kind, control.kind_labels,
                                                     control.reschedule ? &wanted : nullptr);
    if (control.resumed_steps) control.resumed_steps->fetch_add(exp.steps());
    steps.fetch_add(exp.steps());
    count_cheap(0, exp.steps(), true);
    probes = detail::load_probes(control, exp.steps(), kind);
    // A phase reopened by the new schedule (Experiment::reschedule) did not end here: drop the
    // probe of its old end, unless the new schedule's run probes here too.
    if (kind != control.checkpoint_kind && !exp.done() && !probes.empty() && probes.back().step == exp.steps() &&
        probes.back().phase == exp.phase() && (hooks.probe_every <= 0 || exp.steps() % hooks.probe_every != 0))
      probes.pop_back();
    if (control.loaded_steps) *control.loaded_steps = exp.steps();
  }
  if (control.report_only) return probes;
  if (!loaded && control.phase1_source)
    if (const auto source = control.phase1_source()) {  // another variant's phase 1, this run's too
      std::ifstream file(source->first, std::ios::binary);
      bool took = false;
      try {
        detail::require(static_cast<bool>(file), "it cannot be opened");
        load_state(file, exp, source->second);  // a kind that differs is refused before exp changes
        exp.repeat_phase_start();                // e.g. a reset replay clears its buffer now
        took = true;
      } catch (const StateKindError& e) {  // saved under other settings or another schedule: train phase 1
        if (control.phase1_note)
          *control.phase1_note = "the phase-1 state '" + source->first + "' was saved under other settings (" +
                                 detail::kind_difference(e.stored(), e.expected(), control.kind_labels) +
                                 "), so it trained its own phase 1";
      } catch (const Error& e) {
        throw Error("the state file '" + source->first + "' cannot be read: " + e.what() +
                    " (delete it, and that run trains its phase 1 itself)");
      }
      if (took) {
        if (control.resumed_steps) control.resumed_steps->fetch_add(exp.steps());
        steps.fetch_add(exp.steps());
        count_cheap(0, exp.steps(), true);
        if (control.took_phase1) *control.took_phase1 = true;
      }
    }
  const auto tell_phase1 = [&](bool saved) {
    if (control.phase1_saved) control.phase1_saved(saved);
  };
  const bool complete_when_loaded = exp.done();
  const auto probe = [&](std::size_t ph) {
    if (!probes.empty() && probes.back().step == exp.steps()) return;  // taken already (before a stop)
    if (std::optional<RewardProbe> p = hooks.probe(ph)) {
      p->phase = static_cast<int>(ph) + 1;
      p->step = exp.steps();
      probes.push_back(*p);
    }
  };
  if (hooks.probe_at_start && exp.steps() == 0) probe(0);
  const bool checkpoints = !control.checkpoint_path.empty() && control.checkpoint_every > 0;
  struct Saving {  // counts this run among those a stop signal waits for
    bool on;
    explicit Saving(bool o) : on(o) {
      if (on) saving_runs.fetch_add(1);
    }
    ~Saving() {
      if (on) saving_runs.fetch_sub(1);
    }
    Saving(const Saving&) = delete;
    Saving& operator=(const Saving&) = delete;
  } saving(checkpoints);
  std::int64_t saved_at = exp.steps();  // the step of the state on disk (none yet at 0: nothing to lose)
  const auto stop_if_asked = [&] {
    if (!checkpoints || stop_signal.load() == 0) return;
    if (exp.steps() != saved_at) detail::save_checkpoint(exp, control, &probes);
    throw Stopped{};
  };
  constexpr auto never = std::numeric_limits<std::int64_t>::max();
  const auto next_of = [&](std::int64_t every) { return every > 0 ? (exp.steps() / every + 1) * every : never; };
  std::int64_t next_checkpoint = checkpoints ? next_of(control.checkpoint_every) : never;
  std::int64_t next_probe = next_of(hooks.probe_every), next_heatmap = next_of(hooks.heatmap_every);
  for (std::size_t ph = 0; ph < sched.phases.size(); ++ph) {
    const std::int64_t end = sched.phase_end(ph);
    const bool last = ph + 1 == sched.phases.size();
    const bool closed = !probes.empty() && probes.back().step >= end;
    if (exp.steps() > end || (exp.steps() == end && (closed || (complete_when_loaded && last)))) {  // resumed past it
      if (ph == 0 && !control.phase1_out.empty()) tell_phase1(detail::file_exists(control.phase1_out));
      continue;
    }
    while (exp.steps() < end || (last && !exp.done())) {
      stop_if_asked();
      const std::int64_t chunk =
          std::min({hooks.chunk, std::max<std::int64_t>(1, end - exp.steps()), std::max<std::int64_t>(1, next_checkpoint - exp.steps()),
                    std::max<std::int64_t>(1, next_probe - exp.steps()), std::max<std::int64_t>(1, next_heatmap - exp.steps())});
      const std::int64_t from = exp.steps();
      try {
        steps.fetch_add(exp.run(chunk));
      } catch (const Error& e) {  // the last checkpoint stays as it was
        hooks.fail(e);
        throw;
      }
      count_cheap(from, exp.steps(), false);
      if (exp.steps() >= next_heatmap) {
        if (exp.steps() < end) hooks.draw(ph, false);
        next_heatmap += hooks.heatmap_every;
      }
      if (exp.steps() >= next_probe) {
        probe(ph);
        next_probe += hooks.probe_every;
      }
      if (exp.steps() >= next_checkpoint && !exp.done()) {
        detail::save_checkpoint(exp, control, &probes);
        saved_at = exp.steps();
        next_checkpoint += control.checkpoint_every;
      }
    }
    probe(ph);
    hooks.draw(ph, true);
    if (ph == 0 && !control.phase1_out.empty() && !last) {  // before phase 2 has taken a step
      detail::save_state_file(control.phase1_out, exp, control.checkpoint_kind);
      tell_phase1(true);
    }
  }
  if (control.keep_final_state && !control.checkpoint_path.empty() && !complete_when_loaded)
    detail::save_checkpoint(exp, control, &probes);
  return probes;
}

}  // namespace driver

#endif
