// ReacherLoCA benchmarks, one thread:
//     physics steps/s: N          loca::reacher::step with random controls (the reacher model)
//     render frames/s: N          64x64 anti-aliased frames (the default pixel observation)
//     replay bytes per frame: N   those frames as FrameDiffs (PlaNet's and DreamerV2's replay);
//                                 decoded frames/s
//     mujoco physics steps/s: N   mj_step on the same model (only with -DLOCA_HAVE_MUJOCO)
// Each figure is the best of 3 timed runs.
#include <chrono>
#include <cstdio>
#include <cstring>
#include <vector>

#include "common.hpp"
#include "loca.hpp"

#ifdef LOCA_HAVE_MUJOCO
#include <mujoco/mujoco.h>
#endif

namespace {

namespace rc = loca::reacher;

template <class F>
double best_rate(long long work, F&& run) {
  double best = 0.0;
  for (int rep = 0; rep < 3; ++rep) {
    const auto t0 = std::chrono::steady_clock::now();
    run();
    const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = std::max(best, static_cast<double>(work) / sec);
  }
  return best;
}

/// Random controls in [-1.2, 1.2] (some clipped), reused cyclically so that drawing them is not timed.
std::vector<double> random_controls(std::size_t n) {
  loca::Rng rng(1);
  std::vector<double> u(2 * n);
  for (auto& x : u) x = rng.uniform(-1.2, 1.2);
  return u;
}

#ifdef LOCA_HAVE_MUJOCO
const char* const mjcf = loca::reacher::mujoco_model();
#endif

}  // namespace

int main() {
  bench::print_machine();
  constexpr std::size_t n_controls = 4096;
  const std::vector<double> u = random_controls(n_controls);
  volatile double sink = 0.0;

  // -- physics ---------------------------------------------------------------------------------
  const rc::Model model;
  const long long steps = 20000000;
  const double physics = best_rate(steps, [&] {
    rc::Joints s{0.3, -1.0, 0.0, 0.0};
    for (long long t = 0; t < steps; ++t) {
      const std::size_t k = 2 * (static_cast<std::size_t>(t) % n_controls);
      rc::step(model, s, u[k], u[k + 1]);
    }
    sink = sink + s.q1 + s.q2;
  });
  std::printf("physics steps/s: %.0f\n", physics);

  // -- rendering -------------------------------------------------------------------------------
  const rc::Renderer<64, true> renderer;
  std::vector<rc::Joints> poses(1024);
  loca::Rng rng(2);
  for (auto& p : poses) p = {rng.uniform(-rc::pi, rc::pi), rng.uniform(-2.79, 2.79), 0.0, 0.0};
  std::vector<std::uint8_t> frame(64 * 64 * 3);
  const long long frames = 200000;
  const double render = best_rate(frames, [&] {
    for (long long i = 0; i < frames; ++i) {
      renderer.render(poses[static_cast<std::size_t>(i) % poses.size()], frame.data());
      sink = sink + frame[static_cast<std::size_t>(i) % frame.size()];
    }
  });
  std::printf("render frames/s: %.0f\n", render);

  // -- frames in a replay buffer -----------------------------------------------------------------
  // The 1,024 poses' frames as FrameDiffs from the static layers (how PlaNet and DreamerV2 store
  // pixels), and the rate of decoding them back.
  using Diff = loca::FrameDiff<64 * 64 * 3>;
  const std::uint8_t* reference = renderer.background().pixels;
  std::vector<Diff> diffs;
  std::size_t bytes = 0, largest = 0;
  for (const auto& p : poses) {
    renderer.render(p, frame.data());
    diffs.push_back(Diff::encode(frame.data(), reference));
    bytes += diffs.back().data.size();
    largest = std::max(largest, diffs.back().data.size());
  }
  const long long decodes = 2000000;
  const double decode = best_rate(decodes, [&] {
    for (long long i = 0; i < decodes; ++i) {
      diffs[static_cast<std::size_t>(i) % diffs.size()].decode(reference, frame.data());
      sink = sink + frame[static_cast<std::size_t>(i) % frame.size()];
    }
  });
  std::printf("replay bytes per frame (of %zu): %.0f mean, %zu largest; decoded frames/s: %.0f\n", frame.size(),
              static_cast<double>(bytes) / static_cast<double>(poses.size()), largest, decode);

#ifdef LOCA_HAVE_MUJOCO
  mjVFS vfs;
  mj_defaultVFS(&vfs);
  const int size = static_cast<int>(std::strlen(mjcf));
  mj_makeEmptyFileVFS(&vfs, "reacher.xml", size);
  std::memcpy(vfs.filedata[mj_findFileVFS(&vfs, "reacher.xml")], mjcf, static_cast<std::size_t>(size));
  char error[1000] = "";
  mjModel* m = mj_loadXML("reacher.xml", &vfs, error, sizeof error);
  mj_deleteVFS(&vfs);
  if (!m) {
    std::fprintf(stderr, "bench_reacher: MuJoCo could not load the model: %s\n", error);
    return 1;
  }
  mjData* d = mj_makeData(m);
  const long long mj_steps = 2000000;
  const double mujoco = best_rate(mj_steps, [&] {
    mj_resetData(m, d);
    d->qpos[0] = 0.3;
    d->qpos[1] = -1.0;
    for (long long t = 0; t < mj_steps; ++t) {
      const std::size_t k = 2 * (static_cast<std::size_t>(t) % n_controls);
      d->ctrl[0] = u[k];
      d->ctrl[1] = u[k + 1];
      mj_step(m, d);
    }
    sink = sink + d->qpos[0];
  });
  std::printf("mujoco physics steps/s: %.0f\n", mujoco);
  mj_deleteData(d);
  mj_deleteModel(m);
#endif
  return sink == 12345.678 ? 1 : 0;  // keeps the results alive
}
