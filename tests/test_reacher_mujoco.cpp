// ReacherLoCA's physics against MuJoCo itself (built only when MuJoCo is found; Debian
// libmujoco-dev 2.2.2). MuJoCo is a test-only oracle: loca.hpp never includes it.
#include <doctest/doctest.h>
#include <mujoco/mujoco.h>

#include <cstdio>
#include <cstring>
#include <memory>
#include <string>

#include "loca.hpp"

namespace {

namespace rc = loca::reacher;

const char* const reacher_mjcf = loca::reacher::mujoco_model();

/// MuJoCo's model and data, loaded from the string through a virtual file system.
struct MuJoCo {
  std::unique_ptr<mjModel, void (*)(mjModel*)> model{nullptr, mj_deleteModel};
  std::unique_ptr<mjData, void (*)(mjData*)> data{nullptr, mj_deleteData};
  MuJoCo() {
    mjVFS vfs;
    mj_defaultVFS(&vfs);
    const int size = static_cast<int>(std::strlen(reacher_mjcf));
    REQUIRE(mj_makeEmptyFileVFS(&vfs, "reacher.xml", size) == 0);
    const int i = mj_findFileVFS(&vfs, "reacher.xml");
    REQUIRE(i >= 0);
    std::memcpy(vfs.filedata[i], reacher_mjcf, static_cast<std::size_t>(size));
    char error[1000] = "";
    model.reset(mj_loadXML("reacher.xml", &vfs, error, sizeof error));
    mj_deleteVFS(&vfs);
    REQUIRE_MESSAGE(model, error);
    data.reset(mj_makeData(model.get()));
  }
  void reset(const rc::Joints& s) {
    mj_resetData(model.get(), data.get());
    data->qpos[0] = s.q1;
    data->qpos[1] = s.q2;
    data->qvel[0] = s.qd1;
    data->qvel[1] = s.qd2;
  }
  void step(double u1, double u2) {
    data->ctrl[0] = u1;
    data->ctrl[1] = u2;
    mj_step(model.get(), data.get());
  }
  rc::Joints joints() const { return {data->qpos[0], data->qpos[1], data->qvel[0], data->qvel[1]}; }
};

struct Errors {
  double angle = 0.0, rate = 0.0;
  int limit_steps = 0;  // steps that started past the wrist limit
};

/// Runs both simulators for `steps` steps with controls from `control(t, u1, u2)`.
template <class Control>
Errors compare(MuJoCo& mj, const rc::Joints& start, int steps, Control&& control) {
  const rc::Model model;
  rc::Joints s = start;
  mj.reset(start);
  Errors e;
  for (int t = 0; t < steps; ++t) {
    double u1 = 0.0, u2 = 0.0;
    control(t, s, u1, u2);
    e.limit_steps += std::abs(s.q2) > model.wrist_range ? 1 : 0;
    rc::step(model, s, u1, u2);
    mj.step(u1, u2);
    const rc::Joints m = mj.joints();
    e.angle = std::max({e.angle, std::abs(s.q1 - m.q1), std::abs(s.q2 - m.q2)});
    e.rate = std::max({e.rate, std::abs(s.qd1 - m.qd1), std::abs(s.qd2 - m.qd2)});
  }
  return e;
}

}  // namespace

TEST_CASE("MuJoCo 2.2.2: the compiled model has the inertia loca.hpp uses") {
  MuJoCo mj;
  const rc::Model model;
  CHECK(mj.model->nq == 2);
  CHECK(mj.model->nv == 2);
  CHECK(mj.model->dof_invweight0[1] == doctest::Approx(model.invweight0).epsilon(1e-12));
  for (const double q2 : {0.0, 1.0, -2.5}) {
    mj.reset({0.3, q2, 0.0, 0.0});
    mj_forward(mj.model.get(), mj.data.get());
    // qM in MuJoCo's sparse order for this chain: M11, M22, M21.
    CHECK(mj.data->qM[0] == doctest::Approx(model.m11_const + 2 * model.h0 * std::cos(q2)).epsilon(1e-12));
    CHECK(mj.data->qM[1] == doctest::Approx(model.a2).epsilon(1e-12));
    CHECK(mj.data->qM[2] == doctest::Approx(model.a2 + model.h0 * std::cos(q2)).epsilon(1e-12));
  }
}

TEST_CASE("MuJoCo 2.2.2: random-control trajectories of 1000 steps agree to 1e-8 rad") {
  // Measured with this file: largest angle difference 4.4e-15 rad, rate difference 2.4e-14 rad/s
  // (limit pushing below: 3.1e-15 rad and 1.1e-14 rad/s).
  MuJoCo mj;
  loca::Rng rng(2022);
  Errors worst;
  for (int trajectory = 0; trajectory < 20; ++trajectory) {
    const rc::Joints start{rng.uniform(-rc::pi, rc::pi), rng.uniform(-2.79, 2.79), rng.uniform(-3, 3), rng.uniform(-3, 3)};
    // Controls uniform in [-1.5, 1.5]: a third of them are clipped by the motors.
    const Errors e = compare(mj, start, 1000, [&](int, const rc::Joints&, double& u1, double& u2) {
      u1 = rng.uniform(-1.5, 1.5);
      u2 = rng.uniform(-1.5, 1.5);
    });
    worst.angle = std::max(worst.angle, e.angle);
    worst.rate = std::max(worst.rate, e.rate);
    worst.limit_steps += e.limit_steps;
  }
  MESSAGE("random controls: max angle error " << worst.angle << " rad, max rate error " << worst.rate
                                              << " rad/s, steps past the wrist limit " << worst.limit_steps);
  CHECK(worst.angle < 1e-8);
  CHECK(worst.rate < 1e-6);
}

TEST_CASE("MuJoCo 2.2.2: limit-pushing trajectories of 1000 steps agree to 1e-8 rad") {
  MuJoCo mj;
  loca::Rng rng(7);
  Errors worst;
  for (int trajectory = 0; trajectory < 12; ++trajectory) {
    // Starts at, near or past the limit (up to 0.1 rad inside it), slammed into it at up to 30 rad/s.
    const double side = trajectory % 2 == 0 ? 1.0 : -1.0;
    const rc::Joints start{rng.uniform(-rc::pi, rc::pi), side * rng.uniform(2.6, 2.89), rng.uniform(-5, 5),
                           side * rng.uniform(0, 30)};
    const int period = 50 + 50 * (trajectory % 4);
    const Errors e = compare(mj, start, 1000, [&](int t, const rc::Joints&, double& u1, double& u2) {
      u1 = rng.uniform(-1, 1);
      u2 = ((t / period) % 2 == 0 ? side : -side) * (trajectory < 6 ? 1.0 : 3.0);  // full torque into a limit
    });
    worst.angle = std::max(worst.angle, e.angle);
    worst.rate = std::max(worst.rate, e.rate);
    worst.limit_steps += e.limit_steps;
  }
  MESSAGE("limit pushing: max angle error " << worst.angle << " rad, max rate error " << worst.rate
                                            << " rad/s, steps past the wrist limit " << worst.limit_steps);
  CHECK(worst.limit_steps > 3000);  // the soft limit was exercised
  CHECK(worst.angle < 1e-8);
  CHECK(worst.rate < 1e-6);
}

TEST_CASE("MuJoCo 2.2.2: the stored reference states of test_reacher.cpp" * doctest::skip()) {
  // Run with --no-skip to print the rows stored in test_reacher.cpp ("states after N steps").
  MuJoCo mj;
  for (int traj = 0; traj < 2; ++traj) {
    mj.reset(traj == 0 ? rc::Joints{0.3, -1.0, 0, 0} : rc::Joints{-2.0, 2.5, 0, 0});
    for (int t = 0; t < 1000; ++t) {
      double u1, u2;
      if (traj == 0) {
        u1 = 1.3 * std::sin(0.05 * t);
        u2 = 1.2 * std::cos(0.031 * t + 0.5);
      } else {
        u1 = 0.4 * std::sin(0.02 * t);
        u2 = (t / 150) % 2 == 0 ? 1.0 : -1.0;
      }
      mj.step(u1, u2);
      const int n = t + 1;
      if (n == 1 || n == 10 || n == 100 || n == 250 || n == 500 || n == 1000) {
        const auto s = mj.joints();
        std::printf("{%d, %d, %.17g, %.17g, %.17g, %.17g},\n", traj, n, s.q1, s.q2, s.qd1, s.qd2);
      }
    }
  }
}
