// ReacherLoCA: physics against stored MuJoCo 2.2.2 states, energy, kinematics, rewards, the
// T1-zone, initial states, observations, determinism, the rasteriser against MuJoCo's renders,
// PPM and PNG, the oracle.
#include <doctest/doctest.h>

#include <cmath>
#include <fstream>
#include <optional>
#include <set>
#include <sstream>

#include "loca.hpp"

// The four 64x64 MuJoCo renders of shared/reference/ (copied to tests/data/reacher/ in the repo).
#ifndef LOCA_REACHER_REFERENCE_DIR
#define LOCA_REACHER_REFERENCE_DIR "tests/data/reacher"
#endif

namespace {

namespace rc = loca::reacher;
using Env = loca::ReacherLoCA<>;
struct PixelConfig : loca::ReacherDefaults {
  static constexpr loca::ReacherObservation observation = loca::ReacherObservation::pixels;
};
using PixelEnv = loca::ReacherLoCA<PixelConfig>;

static_assert(loca::Environment<Env>, "ReacherLoCA with state observations is a loca::Environment");
static_assert(loca::Environment<PixelEnv>, "ReacherLoCA with pixel observations is a loca::Environment");
static_assert(std::is_same_v<PixelEnv::Observation, std::array<std::uint8_t, 64 * 64 * 3>>);

/// The controls of the two stored trajectories (the same formulas drove MuJoCo).
void stored_controls(int trajectory, int t, double& u1, double& u2) {
  if (trajectory == 0) {
    u1 = 1.3 * std::sin(0.05 * t);
    u2 = 1.2 * std::cos(0.031 * t + 0.5);
  } else {
    u1 = 0.4 * std::sin(0.02 * t);
    u2 = (t / 150) % 2 == 0 ? 1.0 : -1.0;
  }
}

/// A uniform random action; the two draws in a fixed order (function arguments have none).
Eigen::Vector2d random_action(loca::Rng& rng) {
  const double u1 = rng.uniform(-1, 1), u2 = rng.uniform(-1, 1);
  return {u1, u2};
}

rc::Joints joints_at_finger(const Eigen::Vector2d& p, int elbow = 1) {
  const auto q = rc::inverse_kinematics(p, elbow);
  REQUIRE(q.has_value());
  return {(*q)(0), (*q)(1), 0.0, 0.0};
}

}  // namespace

// -- physics -----------------------------------------------------------------------------------

TEST_CASE("reacher physics: the model's constants are MuJoCo's") {
  const rc::Model m;
  // The reference values have 10 significant digits: agreement to 2e-9 relative.
  const auto rel = [](double a, double b) { return std::abs(a - b) / std::abs(b) / 2.0; };
  CHECK(rel(m.a1, 2.141100113e-4) < 1e-9);
  CHECK(rel(m.a2, 1.886735828e-4) < 1e-9);
  CHECK(rel(m.m2, 0.0397935069) < 1e-9);
  CHECK(rel(m.h0, 2.739468794e-4) < 1e-9);
  CHECK(rel(m.m11_const, 9.758100941e-4) < 1e-9);  // M11 = 9.758100941e-4 + 5.478937588e-4 cos q2
  CHECK(rel(2 * m.h0, 5.478937588e-4) < 1e-9);
  CHECK(rel(m.invweight0, 20740.54873) < 1e-9);
  CHECK(rel(m.limit_k, 1.0 / (0.95 * 0.95 * 0.04 * 0.04)) < 1e-12);
  CHECK(rel(m.limit_b, 2.0 / (0.95 * 0.04)) < 1e-12);
}

TEST_CASE("reacher physics: states after N steps agree with stored MuJoCo 2.2.2 states") {
  // Produced by MuJoCo 2.2.2 (Debian libmujoco-dev) with the MJCF model of
  // test_reacher_mujoco.cpp: mj_resetData, qpos = start, then for t = 0, 1, ...: ctrl from
  // stored_controls(trajectory, t), mj_step; qpos and qvel printed with %.17g after n steps.
  // Trajectory 0 starts at (0.3, -1), trajectory 1 at (-2, 2.5) and pushes the wrist into both
  // limits (q2 = 2.875 at step 100 is 0.083 rad inside the soft limit).
  struct Row {
    int trajectory, steps;
    double q1, q2, qd1, qd2;
  };
  const Row rows[] = {
      {0, 1, 0.28532011084825287, -0.93582651506145309, -0.73399445758735626, 3.208674246927345},
      {0, 10, 0.27498852248964906, -0.16946819133021479, 0.94715579725704713, 3.785854950343654},
      {0, 100, 2.3484905219612333, -2.8810730295301559, -4.9974600465772552, 0.17493849007658643},
      {0, 250, 0.4274199615466403, 2.5481493898589131, -1.4517961665519372, -1.9589251799993683},
      {0, 500, 0.837734164930658, -1.6459107176701362, -3.922895581977722, -4.7078952963980933},
      {0, 1000, 0.76235468354835478, 1.0974875384223299, -3.5495465526581023, 4.3630238096712644},
      {1, 1, -1.9978422208690569, 2.5516280356227652, 0.10788895654715214, 2.5814017811382617},
      {1, 10, -1.9743864800924746, 2.9033958596367873, 0.15697864921495472, -0.22103795666182907},
      {1, 100, 0.72895665498178586, 2.8751376372207509, 1.8659033913196537, 0.00055529173269237256},
      {1, 250, -0.46461750883437136, -2.8750658715468616, -1.94770465205117, -0.00044100329617593852},
      {1, 500, 1.8720904650472463, -1.9486382222723049, -1.6915647522496657, -4.8707020496974982},
      {1, 1000, -0.9164661867269106, 2.8749765708122954, 1.7667673904779999, -0.00016202648244112235},
  };
  const rc::Model model;
  for (int traj = 0; traj < 2; ++traj) {
    rc::Joints s = traj == 0 ? rc::Joints{0.3, -1.0, 0, 0} : rc::Joints{-2.0, 2.5, 0, 0};
    int t = 0;
    for (const Row& r : rows) {
      if (r.trajectory != traj) continue;
      for (; t < r.steps; ++t) {
        double u1, u2;
        stored_controls(traj, t, u1, u2);
        rc::step(model, s, u1, u2);
      }
      CAPTURE(traj);
      CAPTURE(r.steps);
      CHECK(std::abs(s.q1 - r.q1) < 1e-9);
      CHECK(std::abs(s.q2 - r.q2) < 1e-9);
      CHECK(std::abs(s.qd1 - r.qd1) < 1e-8);
      CHECK(std::abs(s.qd2 - r.qd2) < 1e-8);
    }
  }
}

TEST_CASE("reacher physics: energy without damping and torque") {
  // MuJoCo's Euler step is first order: without damping the kinetic energy of the free arm drifts
  // by O(h) (upwards). Over 2 s from q' = (2, -3) rad/s: 6.1 % at h = 0.02, 0.027 % at h = 1e-4.
  const auto drift = [](double h) {
    rc::Model m;
    m.damping = 0.0;
    m.wrist_limited = false;
    m.timestep = h;
    m.update();
    rc::Joints s{0.3, -1.0, 2.0, -3.0};
    const double e0 = rc::kinetic_energy(m, s);
    double worst = 0.0;
    const int n = static_cast<int>(std::lround(2.0 / h));
    for (int t = 0; t < n; ++t) {
      rc::step(m, s, 0.0, 0.0);
      worst = std::max(worst, std::abs(rc::kinetic_energy(m, s) / e0 - 1.0));
    }
    return worst;
  };
  const double d_fine = drift(1e-4), d1 = drift(0.02), d2 = drift(0.01);
  CHECK(d_fine < 5e-4);                     // conserved to 0.05 % over 20,000 steps
  CHECK(d1 < 0.1);                          // and to 10 % at the model's own step
  CHECK(d1 / d2 == doctest::Approx(2.0).epsilon(0.15));  // first order in h

  // With the default damping (implicit) and no torque the energy falls at every step.
  rc::Model damped;
  damped.wrist_limited = false;
  damped.update();
  rc::Joints s{0.3, -1.0, 3.0, -5.0};
  double e = rc::kinetic_energy(damped, s);
  for (int t = 0; t < 200; ++t) {
    rc::step(damped, s, 0.0, 0.0);
    const double next = rc::kinetic_energy(damped, s);
    REQUIRE(next < e);
    e = next;
  }
}

TEST_CASE("reacher physics: at rest without torque nothing moves; controls are clipped") {
  const rc::Model m;
  rc::Joints s{0.7, -1.1, 0.0, 0.0};
  for (int t = 0; t < 50; ++t) rc::step(m, s, 0.0, 0.0);
  CHECK(s == rc::Joints{0.7, -1.1, 0.0, 0.0});
  rc::Joints a{0.7, -1.1, 0.5, 0.2}, b = a;
  rc::step(m, a, 1.0, -1.0);
  rc::step(m, b, 7.5, -3.0);  // beyond the control range: clipped as MuJoCo's ctrllimited motors
  CHECK(a == b);
}

// -- kinematics --------------------------------------------------------------------------------

TEST_CASE("reacher kinematics: forward values and the inverse round trip") {
  CHECK(rc::finger(0.0, 0.0).isApprox(Eigen::Vector2d(0.24, 0.0)));
  CHECK(rc::finger(rc::pi / 2, 0.0).isApprox(Eigen::Vector2d(0.0, 0.24)));
  CHECK(rc::finger(0.0, rc::pi / 2).isApprox(Eigen::Vector2d(0.12, 0.12)));
  loca::Rng rng(5);
  int solved = 0;
  for (int i = 0; i < 2000; ++i) {
    const double px = rng.uniform(-0.25, 0.25), py = rng.uniform(-0.25, 0.25);
    const Eigen::Vector2d p(px, py);
    for (const int elbow : {1, -1}) {
      const auto q = rc::inverse_kinematics(p, elbow);
      const double r = p.norm();
      // Reachable within the wrist limit: 0.24 cos(80 deg) <= |p| <= 0.24.
      const bool reachable = r <= 0.24 && r >= 0.24 * std::cos(80.0 * rc::pi / 180.0);
      if (std::abs(r - 0.24) < 1e-9 || std::abs(r - 0.24 * std::cos(80.0 * rc::pi / 180.0)) < 1e-9) continue;
      REQUIRE(q.has_value() == reachable);
      if (!q) continue;
      ++solved;
      CHECK((rc::finger((*q)(0), (*q)(1)) - p).norm() < 1e-12);
      CHECK((elbow > 0 ? (*q)(1) >= 0.0 : (*q)(1) <= 0.0));
      CHECK(std::abs((*q)(1)) <= 160.0 * rc::pi / 180.0);
    }
  }
  CHECK(solved > 2000);
  // Angles -> finger -> angles (q1 in (-pi, pi], the elbow's side from the sign of q2).
  for (int i = 0; i < 500; ++i) {
    const double q1 = rng.uniform(-rc::pi, rc::pi), q2 = rng.uniform(-2.7, 2.7);
    const auto q = rc::inverse_kinematics(rc::finger(q1, q2), q2 >= 0 ? 1 : -1);
    REQUIRE(q.has_value());
    CHECK(std::remainder((*q)(0) - q1, 2 * rc::pi) == doctest::Approx(0.0).epsilon(1e-9));
    CHECK((*q)(1) == doctest::Approx(q2).epsilon(1e-9));
  }
}

// -- the environment -----------------------------------------------------------------------------

TEST_CASE("ReacherLoCA: rewards per task, action repeat, 1000-step episodes, never terminated") {
  Env env;
  loca::Rng rng(1);
  const Eigen::Vector2d zero(0.0, 0.0);
  env.set_task(loca::Task::A);
  env.reset_to(joints_at_finger(rc::target_t1()));
  auto r = env.step(zero, rng);
  CHECK(r.reward == 8.0);  // 4 per physics step, 2 physics steps per decision
  CHECK(!r.terminated);
  CHECK(!r.truncated);
  env.set_task(loca::Task::B);
  CHECK(env.step(zero, rng).reward == 2.0);
  env.reset_to(joints_at_finger(rc::target_t2()));
  CHECK(env.step(zero, rng).reward == 4.0);  // T2 pays 2 in both tasks
  env.set_task(loca::Task::A);
  CHECK(env.step(zero, rng).reward == 4.0);
  // The reward disc has radius 0.06 (target + finger radius).
  const Eigen::Vector2d out(-1.0, 1.0);  // a direction away from T2 that keeps the point reachable
  env.reset_to(joints_at_finger(rc::target_t2() + 0.0599 * out.normalized()));
  CHECK(env.step(zero, rng).reward == 4.0);
  env.reset_to(joints_at_finger(rc::target_t2() + 0.0601 * out.normalized()));
  CHECK(env.step(zero, rng).reward == 0.0);
  // 500 decisions of 2 physics steps, the last truncated.
  env.reset(loca::Start::phase1, rng);
  for (int k = 1; k <= Env::decisions_per_episode; ++k) {
    r = env.step(random_action(rng), rng);
    REQUIRE(!r.terminated);
    REQUIRE(r.truncated == (k == 500));
  }
  CHECK(env.steps_in_episode() == 1000);
  CHECK_THROWS_AS(env.step(zero, rng), loca::Error);
  CHECK_THROWS_AS(Env().step(zero, rng), loca::Error);  // no episode before reset
  env.reset(loca::Start::phase1, rng);
  CHECK_THROWS_AS(env.step(Eigen::Vector2d(std::nan(""), 0.0), rng), loca::Error);
  CHECK(Env::discount() == 1.0);
}

TEST_CASE("ReacherLoCA: a finger exactly on a reward disc's or the zone's rim is inside (closed discs)") {
  // Points whose squared distance to the centre equals the squared radius in floating point:
  // walk x by one ulp at a time from the circle's point at `angle` until equality (or give up).
  const auto on_rim = [](const Eigen::Vector2d& c, double r, double angle) -> std::optional<Eigen::Vector2d> {
    Eigen::Vector2d f = c + r * Eigen::Vector2d(std::cos(angle), std::sin(angle));
    const double outward = f.x() > c.x() ? HUGE_VAL : -HUGE_VAL;
    for (int k = 0; k < 64; ++k) {
      const double d = (f - c).squaredNorm();
      if (d == r * r) return f;
      f.x() = std::nextafter(f.x(), d < r * r ? outward : -outward);
    }
    return std::nullopt;
  };
  const auto outside = [](Eigen::Vector2d f, const Eigen::Vector2d& c, double r) {  // the next point outwards
    while ((f - c).squaredNorm() <= r * r) f.x() = std::nextafter(f.x(), f.x() > c.x() ? HUGE_VAL : -HUGE_VAL);
    return f;
  };
  const Eigen::Vector2d t1 = rc::target_t1(), t2 = rc::target_t2();
  int found[3] = {0, 0, 0};
  for (int k = 0; k < 40; ++k) {
    const double angle = 0.1 + k * 0.157;  // away from the vertical, where x barely moves the distance
    if (std::abs(std::cos(angle)) < 0.2) continue;
    if (const auto f = on_rim(t1, Env::reward_radius, angle)) {
      ++found[0];
      CHECK(Env::step_reward(loca::Task::A, *f) == 4.0);
      CHECK(Env::step_reward(loca::Task::B, *f) == 1.0);
      CHECK(Env::step_reward(loca::Task::A, outside(*f, t1, Env::reward_radius)) == 0.0);
    }
    if (const auto f = on_rim(t2, Env::reward_radius, angle)) {
      ++found[1];
      CHECK(Env::step_reward(loca::Task::A, *f) == 2.0);
      CHECK(Env::step_reward(loca::Task::B, *f) == 2.0);
      CHECK(Env::step_reward(loca::Task::B, outside(*f, t2, Env::reward_radius)) == 0.0);
    }
    if (const auto f = on_rim(t1, Env::zone_radius, angle)) {
      ++found[2];
      CHECK(Env::in_t1_zone(*f));
      CHECK(!Env::in_t1_zone(outside(*f, t1, Env::zone_radius)));
    }
  }
  for (int i = 0; i < 3; ++i) {
    CAPTURE(i);
    CHECK(found[i] >= 5);  // enough rims met exactly to mean something
  }
}

TEST_CASE("ReacherLoCA: a step that would leave the T1-zone is undone") {
  Env env;
  loca::Rng rng(2);
  // The finger just inside the zone's rim, moving outwards fast.
  const Eigen::Vector2d p = rc::target_t1() + Eigen::Vector2d(-0.0995, 0.0);
  rc::Joints s = joints_at_finger(p);
  REQUIRE(Env::in_t1_zone(s));
  // Joint rates that move the finger in -x: solve J qd = (-1, 0).
  const double l = rc::link_length, a = s.q1, b = s.q1 + s.q2;
  const double j11 = -l * std::sin(a) - l * std::sin(b), j12 = -l * std::sin(b);
  const double j21 = l * std::cos(a) + l * std::cos(b), j22 = l * std::cos(b);
  const double det = j11 * j22 - j12 * j21;  // Cramer's rule for J qd = (-1, 0)
  const Eigen::Vector2d qd(-j22 / det, j21 / det);
  s.qd1 = qd(0);
  s.qd2 = qd(1);
  rc::Joints free_run = s;
  rc::step(env.model(), free_run, 0.0, 0.0);
  REQUIRE(!Env::in_t1_zone(free_run));  // without the zone the finger would leave it
  env.reset_to(s);
  env.step(Eigen::Vector2d(0.0, 0.0), rng);
  CHECK(env.state() == s);  // both physics steps undone: position and velocity as before

  // Entering the zone is allowed: the same motion reversed, from just outside.
  rc::Joints outside = joints_at_finger(rc::target_t1() + Eigen::Vector2d(-0.1005, 0.0));
  outside.qd1 = -qd(0);
  outside.qd2 = -qd(1);
  env.reset_to(outside);
  env.step(Eigen::Vector2d(0.0, 0.0), rng);
  CHECK(Env::in_t1_zone(env.state()));

  // Random decisions from phase-2 starts never get the finger out of the zone.
  for (int episode = 0; episode < 4; ++episode) {
    env.reset(loca::Start::phase2, rng);
    for (int k = 0; k < Env::decisions_per_episode; ++k) {
      const auto r = env.step(random_action(rng), rng);
      REQUIRE(Env::in_t1_zone(env.state()));
      REQUIRE(r.reward >= 0.0);
    }
  }
}

TEST_CASE("ReacherLoCA: initial-state distributions") {
  const Env env;
  loca::Rng rng(3);
  const double w = 160.0 * rc::pi / 180.0;
  const int n = 4000;
  SUBCASE("phases 1 and 3: uniform over the joint ranges, at rest") {
    for (const auto start : {loca::Start::phase1, loca::Start::phase3}) {
      double mean1 = 0.0, mean2 = 0.0, sq2 = 0.0;
      int in_zone = 0;
      for (int i = 0; i < n; ++i) {
        const auto s = env.sample_start(start, rng);
        REQUIRE((s.q1 >= -rc::pi && s.q1 < rc::pi && s.q2 >= -w && s.q2 < w));
        REQUIRE((s.qd1 == 0.0 && s.qd2 == 0.0));
        mean1 += s.q1 / n;
        mean2 += s.q2 / n;
        sq2 += s.q2 * s.q2 / n;
        in_zone += Env::in_t1_zone(s) ? 1 : 0;
      }
      CHECK(std::abs(mean1) < 0.1);
      CHECK(std::abs(mean2) < 0.1);
      CHECK(sq2 == doctest::Approx(w * w / 3).epsilon(0.05));  // variance of U(-w, w)
      CHECK(in_zone > 0);  // the whole state space, the zone included
    }
  }
  SUBCASE("phase 2: the finger uniform over the zone's disc, both elbows") {
    double mean_d = 0.0;
    int elbow_up = 0, inner = 0;
    Eigen::Vector2d mean_offset(0.0, 0.0);
    for (int i = 0; i < n; ++i) {
      const auto s = env.sample_start(loca::Start::phase2, rng);
      REQUIRE(Env::in_t1_zone(s));
      REQUIRE((s.qd1 == 0.0 && s.qd2 == 0.0 && std::abs(s.q2) <= w));
      const Eigen::Vector2d d = rc::finger(s) - rc::target_t1();
      mean_d += d.norm() / n;
      inner += d.norm() <= 0.1 / std::sqrt(2.0) ? 1 : 0;
      mean_offset += d / n;
      elbow_up += s.q2 > 0 ? 1 : 0;
    }
    // Uniform over a disc of radius R: E|d| = 2R/3; half the points within R/sqrt(2). The part of
    // the disc beyond the arm's reach (|p| > 0.24, 0.3 % of it) is missing, on the far side.
    // About 5 standard errors (|d| has standard deviation R / sqrt(18); a share 0.5 / sqrt(n)).
    CHECK(std::abs(mean_d - 0.2 / 3) < 0.002);
    CHECK(std::abs(static_cast<double>(inner) / n - 0.5) < 0.04);
    CHECK(mean_offset.norm() < 0.004);
    CHECK(std::abs(static_cast<double>(elbow_up) / n - 0.5) < 0.04);
  }
  SUBCASE("evaluation and top_terminal: as phase 1, outside the zone") {
    loca::Rng a(9), b(9);
    for (int i = 0; i < n; ++i) {
      const auto s = env.sample_start(loca::Start::evaluation, a);
      REQUIRE(!Env::in_t1_zone(s));
      REQUIRE(env.sample_start(loca::Start::top_terminal, b) == s);
    }
  }
}

TEST_CASE("ReacherLoCA: observations") {
  Env env;
  loca::Rng rng(4);
  const rc::Joints s{0.4, -0.9, 1.5, -2.5};
  const auto o = env.reset_to(s);
  const Eigen::Vector2d f = rc::finger(s);
  CHECK(o(0) == s.q1);
  CHECK(o(1) == s.q2);
  CHECK(o(2) == s.qd1);
  CHECK(o(3) == s.qd2);
  CHECK(o(4) == doctest::Approx(rc::target_offset - f.x()));
  CHECK(o(5) == doctest::Approx(rc::target_offset - f.y()));
  CHECK(o(6) == doctest::Approx(-rc::target_offset - f.x()));
  CHECK(o(7) == doctest::Approx(-rc::target_offset - f.y()));
  PixelEnv penv;
  const auto frame = penv.reset_to(s);
  std::array<std::uint8_t, 64 * 64 * 3> expect{};
  rc::Renderer<64, true>().render(s, expect.data());
  CHECK(frame == expect);
  const auto r = penv.step(Eigen::Vector2d(0.5, 0.5), rng);
  rc::Renderer<64, true>().render(penv.state(), expect.data());
  CHECK(r.observation == expect);
}

TEST_CASE("ReacherLoCA: same seed, same episode; save and resume") {
  const auto run = [](PixelEnv& env, loca::Rng& rng, int decisions, std::vector<double>& rewards) {
    PixelEnv::Observation last{};
    for (int k = 0; k < decisions; ++k) {
      auto r = env.step(random_action(rng), rng);
      rewards.push_back(r.reward);
      last = r.observation;
    }
    return last;
  };
  PixelEnv a, b;
  loca::Rng ra(11), rb(11);
  a.set_task(loca::Task::B);
  b.set_task(loca::Task::B);
  CHECK(a.reset(loca::Start::phase2, ra) == b.reset(loca::Start::phase2, rb));
  std::vector<double> ga, gb;
  CHECK(run(a, ra, 200, ga) == run(b, rb, 200, gb));
  CHECK(ga == gb);
  CHECK(a.state() == b.state());
  // Save mid-episode, resume in a fresh environment, continue: identical.
  std::stringstream file;
  loca::save_state(file, a, "ReacherLoCA");
  PixelEnv c;
  loca::load_state(file, c, "ReacherLoCA");
  CHECK(c.state() == a.state());
  CHECK(c.task() == loca::Task::B);
  CHECK(c.steps_in_episode() == 400);
  loca::Rng rc_rng = ra;
  std::vector<double> g1, g2;
  CHECK(run(a, ra, 300, g1) == run(c, rc_rng, 300, g2));
  CHECK(g1 == g2);
  CHECK(a.state() == c.state());
}

// -- the rasteriser --------------------------------------------------------------------------------

namespace {
/// The pixel that holds world point (x, y) at height z in a size x size image.
std::pair<int, int> pixel_of(double x, double y, double z, int size) {
  const Eigen::Vector2d uv = rc::project(x, y, z, size);
  return {static_cast<int>(std::floor(uv.x())), static_cast<int>(std::floor(uv.y()))};
}
std::array<int, 3> rgb_at(const std::vector<std::uint8_t>& img, int size, std::pair<int, int> p) {
  const std::size_t i = (static_cast<std::size_t>(p.second) * size + p.first) * 3;
  return {img[i], img[i + 1], img[i + 2]};
}
bool near(const std::array<int, 3>& a, const std::array<int, 3>& b, int tol) {
  for (int c = 0; c < 3; ++c)
    if (std::abs(a[c] - b[c]) > tol) return false;
  return true;
}
/// Distance (m) from (x, y) to the arm's drawn shapes at angles (q1, q2), minus their radius.
double distance_to_arm(double q1, double q2, const Eigen::Vector2d& p) {
  const auto seg = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
    const Eigen::Vector2d d = b - a;
    const double t = std::clamp((p - a).dot(d) / d.squaredNorm(), 0.0, 1.0);
    return (p - a - t * d).norm();
  };
  const Eigen::Vector2d w = rc::wrist(q1), dir(std::cos(q1 + q2), std::sin(q1 + q2));
  return std::min({seg(Eigen::Vector2d::Zero(), w), seg(w, w + rc::hand_length * dir), (rc::finger(q1, q2) - p).norm()}) -
         rc::link_radius;
}

template <int S, bool AA>
void check_renderer() {
  CAPTURE(S);
  CAPTURE(AA);
  const rc::Renderer<S, AA> renderer;
  std::vector<std::uint8_t> img(static_cast<std::size_t>(S) * S * 3);
  const double zf = rc::target_height;
  // Target centres: the centre colour (255, 163, 163).
  for (const auto& t : {rc::target_t1(), rc::target_t2()}) {
    renderer.render({0.0, 0.0, 0, 0}, img.data());
    CHECK(near(rgb_at(img, S, pixel_of(t.x(), t.y(), zf, S)), {255, 163, 163}, S >= 64 ? 6 : 12));
    // The rim is darker, (200, 90, 90) about: the pixel just inside the disc's edge.
    const double rim = rc::target_radius * 0.9;
    const auto c = rgb_at(img, S, pixel_of(t.x() + rim, t.y(), zf, S));
    CHECK(c[1] < 120);
    CHECK(c[0] > 150);
  }
  // Floor quadrants: MuJoCo's colours, about (the floor is shaded).
  const std::array<int, 3> dark{36, 74, 111}, light{70, 104, 140};
  CHECK(near(rgb_at(img, S, pixel_of(0.2, -0.2, 0.0, S)), dark, 16));
  CHECK(near(rgb_at(img, S, pixel_of(-0.2, 0.2, 0.0, S)), dark, 16));
  CHECK(near(rgb_at(img, S, pixel_of(0.2, 0.25, 0.0, S)), light, 16));
  CHECK(near(rgb_at(img, S, pixel_of(-0.25, -0.2, 0.0, S)), light, 16));
  // Walls at the border: the outermost pixels lie beyond the floor.
  if (!AA || S >= 64) {  // at 32 px the floor's edge cuts the outermost pixels
    CHECK(near(rgb_at(img, S, {0, S / 2}), {40, 66, 92}, 2));
    CHECK(near(rgb_at(img, S, {S / 2, S - 1}), {40, 66, 92}, 2));
  }
  // Arm pixels where forward kinematics puts the arm; background everywhere else.
  loca::Rng rng(17);
  int checked = 0;
  for (int trial = 0; trial < 40; ++trial) {
    const double q1 = rng.uniform(-rc::pi, rc::pi), q2 = rng.uniform(-2.7, 2.7);
    const Eigen::Vector2d w = rc::wrist(q1), f = rc::finger(q1, q2);
    const Eigen::Vector2d mid_arm = 0.5 * w, mid_hand = w + 0.05 * Eigen::Vector2d(std::cos(q1 + q2), std::sin(q1 + q2));
    // Skip poses where a checked point lies under a target or near the base.
    bool hidden = false;
    for (const auto& p : {mid_arm, mid_hand, f})
      for (const auto& t : {rc::target_t1(), rc::target_t2()})
        hidden = hidden || (p - t).norm() < rc::target_radius + 0.02 || p.norm() < 0.03;
    if (hidden) continue;
    renderer.render({q1, q2, 0, 0}, img.data());
    // The pixel holding each point: the shape's colour when its centre lies inside the shape (at
    // 64 px and more it always does); anti-aliased, exactly when the whole pixel is inside, and
    // at least nearer to the shape's colour than the background is otherwise.
    const double r = rc::projected_radius(rc::link_radius, rc::arm_height, S);
    const Eigen::Vector2d dir(std::cos(q1 + q2), std::sin(q1 + q2));
    const std::array<Eigen::Vector2d, 3> point{mid_arm, mid_hand, f};
    const std::array<std::pair<Eigen::Vector2d, Eigen::Vector2d>, 3> axis{
        std::pair{Eigen::Vector2d::Zero().eval(), w}, std::pair{w, (w + rc::hand_length * dir).eval()}, std::pair{f, f}};
    for (int k = 0; k < 3; ++k) {
      const std::array<int, 3> colour = k < 2 ? std::array<int, 3>{204, 168, 114} : std::array<int, 3>{255, 176, 91};
      const auto px = pixel_of(point[k].x(), point[k].y(), rc::arm_height, S);
      const Eigen::Vector2d a = rc::project(axis[k].first.x(), axis[k].first.y(), rc::arm_height, S);
      const Eigen::Vector2d b = rc::project(axis[k].second.x(), axis[k].second.y(), rc::arm_height, S);
      const Eigen::Vector2d c(px.first + 0.5, px.second + 0.5), ab = b - a;
      const double t = ab.squaredNorm() > 0 ? std::clamp((c - a).dot(ab) / ab.squaredNorm(), 0.0, 1.0) : 0.0;
      const double d = (c - a - t * ab).norm();  // pixel centre to the shape's axis, in pixels
      if (S >= 64) CHECK(d < r);
      const auto got = rgb_at(img, S, px);
      const std::size_t i = (static_cast<std::size_t>(px.second) * S + px.first) * 3;
      const std::array<int, 3> back{renderer.background().pixels[i], renderer.background().pixels[i + 1],
                                    renderer.background().pixels[i + 2]};
      const auto l1 = [](const std::array<int, 3>& x, const std::array<int, 3>& y) {
        return std::abs(x[0] - y[0]) + std::abs(x[1] - y[1]) + std::abs(x[2] - y[2]);
      };
      if (!AA && d < r - 1e-9) CHECK(got == colour);
      if (AA && d < r - 0.7072) CHECK(got == colour);
      if (AA && d < r) CHECK(l1(got, colour) < l1(back, colour));
    }
    // Pixels whose centre is more than 1.5 px from the arm show the background, exactly.
    const double px_m = (rc::camera_height - rc::arm_height) / rc::focal_length(S);  // metres per pixel
    int far = 0, differ = 0;
    for (int y = 0; y < S; ++y)
      for (int x = 0; x < S; ++x) {
        const double wx = (x + 0.5 - S / 2.0) * px_m, wy = (S / 2.0 - y - 0.5) * px_m;
        if (distance_to_arm(q1, q2, {wx, wy}) < 1.5 * px_m) continue;
        ++far;
        const std::size_t i = (static_cast<std::size_t>(y) * S + x) * 3;
        differ += std::memcmp(&img[i], renderer.background().pixels + i, 3) != 0 ? 1 : 0;
      }
    CHECK(far > S * S / 2);
    CHECK(differ == 0);
    ++checked;
  }
  CHECK(checked >= 10);
  // A canvas with a stride: the same pixels, the padding untouched.
  const int stride = 3 * S + 7;
  std::vector<std::uint8_t> wide(static_cast<std::size_t>(stride) * S, 0xAB);
  renderer.render({1.0, 0.5, 0, 0}, rc::Canvas{wide.data(), S, S, stride});
  renderer.render({1.0, 0.5, 0, 0}, img.data());
  bool same = true, padding = true;
  for (int y = 0; y < S; ++y) {
    same = same && std::memcmp(&wide[static_cast<std::size_t>(y) * stride], &img[static_cast<std::size_t>(y) * 3 * S], 3 * S) == 0;
    for (int k = 3 * S; k < stride; ++k) padding = padding && wide[static_cast<std::size_t>(y) * stride + k] == 0xAB;
  }
  CHECK(same);
  CHECK(padding);
  CHECK_THROWS_AS(renderer.render({0, 0, 0, 0}, rc::Canvas{img.data(), S - 1, S, 3 * S}), loca::Error);
}
}  // namespace

TEST_CASE("reacher rasteriser: target centres, floor quadrants, arm pixels, sizes 32, 64, 84 and 128") {
  check_renderer<32, false>();
  check_renderer<32, true>();
  check_renderer<64, false>();
  check_renderer<64, true>();
  check_renderer<84, false>();
  check_renderer<84, true>();
  check_renderer<128, false>();
  check_renderer<128, true>();
}

TEST_CASE("reacher rasteriser: close to MuJoCo 2.2.2's own renders") {
  // Measured: mean absolute difference per channel 2.1 to 3.0 (anti-aliased); the arm's pixels
  // (outside the targets' discs) overlap MuJoCo's with IoU 0.8 to 0.95.
  struct Ref {
    const char* file;
    double q1, q2;
  };
  const Ref refs[] = {{"reacher_q1_+0p00_q2_+0p00.ppm", 0.0, 0.0},
                      {"reacher_q1_+0p79_q2_+0p00.ppm", 0.79, 0.0},
                      {"reacher_q1_+2p00_q2_-1p20.ppm", 2.0, -1.2},
                      {"reacher_q1_-2p50_q2_+2p60.ppm", -2.5, 2.6}};
  const rc::Renderer<64, true> renderer;
  const auto bg = renderer.background();
  for (const Ref& r : refs) {
    CAPTURE(r.file);
    std::ifstream f(std::string(LOCA_REACHER_REFERENCE_DIR) + "/" + r.file, std::ios::binary);
    REQUIRE_MESSAGE(f, "reference image missing: define LOCA_REACHER_REFERENCE_DIR");
    const auto ref = loca::image::read_ppm(f);
    REQUIRE(ref.width == 64);
    REQUIRE(ref.height == 64);
    std::vector<std::uint8_t> img(64 * 64 * 3);
    renderer.render({r.q1, r.q2, 0, 0}, img.data());
    double mad[3] = {0, 0, 0};
    int both = 0, either = 0;
    for (int p = 0; p < 64 * 64; ++p) {
      int d_ref = 0, d_ours = 0;
      for (int c = 0; c < 3; ++c) {
        mad[c] += std::abs(img[3 * p + c] - ref.rgb[3 * p + c]) / 4096.0;
        d_ref += std::abs(ref.rgb[3 * p + c] - bg.pixels[3 * p + c]);
        d_ours += std::abs(img[3 * p + c] - bg.pixels[3 * p + c]);
      }
      // Arm pixels: far from our background; the targets' discs (whose rims differ) are left out.
      const double u = p % 64 + 0.5, v = p / 64 + 0.5;
      bool on_target = false;
      for (const auto& t : {rc::target_t1(), rc::target_t2()})
        on_target = on_target || (rc::project(t.x(), t.y(), rc::target_height, 64) - Eigen::Vector2d(u, v)).norm() < 6.5;
      if (on_target) continue;
      const bool a = d_ref > 90, b = d_ours > 90;
      both += a && b ? 1 : 0;
      either += a || b ? 1 : 0;
    }
    for (int c = 0; c < 3; ++c) CHECK(mad[c] < 3.5);
    REQUIRE(either > 0);
    CHECK(static_cast<double>(both) / either > 0.75);
  }
}

// -- PPM and PNG ------------------------------------------------------------------------------------

namespace {
/// A minimal PNG reader for what write_png produces: 8-bit RGB, stored deflate blocks, filter 0.
/// Checks the signature, every chunk's CRC-32, the zlib header, block lengths and the Adler-32.
loca::image::Image decode_stored_png(const std::string& bytes) {
  const auto* b = reinterpret_cast<const std::uint8_t*>(bytes.data());
  const auto be32 = [&](std::size_t i) {
    return (std::uint32_t{b[i]} << 24) | (std::uint32_t{b[i + 1]} << 16) | (std::uint32_t{b[i + 2]} << 8) | b[i + 3];
  };
  const std::uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  REQUIRE(bytes.size() > 8);
  REQUIRE(std::memcmp(b, sig, 8) == 0);
  std::size_t pos = 8;
  loca::image::Image im;
  std::vector<std::uint8_t> z;
  bool end = false;
  while (!end) {
    REQUIRE(pos + 12 <= bytes.size());
    const std::uint32_t len = be32(pos);
    const std::string type(bytes, pos + 4, 4);
    REQUIRE(pos + 12 + len <= bytes.size());
    // CRC-32 over type and data, bit by bit (independent of the library's loop).
    std::uint32_t crc = 0xFFFFFFFFu;
    for (std::size_t i = pos + 4; i < pos + 8 + len; ++i) {
      crc ^= b[i];
      for (int k = 0; k < 8; ++k) crc = (crc & 1u) ? (crc >> 1) ^ 0xEDB88320u : crc >> 1;
    }
    REQUIRE((crc ^ 0xFFFFFFFFu) == be32(pos + 8 + len));
    const std::size_t data = pos + 8;
    if (type == "IHDR") {
      im.width = static_cast<int>(be32(data));
      im.height = static_cast<int>(be32(data + 4));
      REQUIRE(b[data + 8] == 8);   // bit depth
      REQUIRE(b[data + 9] == 2);   // RGB
      REQUIRE(b[data + 12] == 0);  // not interlaced
    } else if (type == "IDAT") {
      z.insert(z.end(), b + data, b + data + len);
    } else if (type == "IEND") {
      end = true;
    }
    pos += 12 + len;
  }
  REQUIRE(z.size() >= 6);
  REQUIRE(((z[0] << 8) | z[1]) % 31 == 0);
  REQUIRE((z[0] & 0x0F) == 8);  // deflate
  std::vector<std::uint8_t> raw;
  std::size_t i = 2;
  for (bool last = false; !last;) {
    REQUIRE(i + 5 <= z.size());
    last = (z[i] & 1) != 0;
    REQUIRE(((z[i] >> 1) & 3) == 0);  // stored block
    const unsigned len = z[i + 1] | (z[i + 2] << 8), nlen = z[i + 3] | (z[i + 4] << 8);
    REQUIRE((len ^ 0xFFFFu) == nlen);
    i += 5;
    REQUIRE(i + len <= z.size());
    raw.insert(raw.end(), z.begin() + static_cast<std::ptrdiff_t>(i), z.begin() + static_cast<std::ptrdiff_t>(i + len));
    i += len;
  }
  std::uint32_t s1 = 1, s2 = 0;
  for (std::uint8_t c : raw) {
    s1 = (s1 + c) % 65521u;
    s2 = (s2 + s1) % 65521u;
  }
  REQUIRE(i + 4 == z.size());
  REQUIRE(((s2 << 16) | s1) == ((std::uint32_t{z[i]} << 24) | (std::uint32_t{z[i + 1]} << 16) | (std::uint32_t{z[i + 2]} << 8) | z[i + 3]));
  const std::size_t row = 3 * static_cast<std::size_t>(im.width) + 1;
  REQUIRE(raw.size() == row * im.height);
  for (int y = 0; y < im.height; ++y) {
    REQUIRE(raw[y * row] == 0);  // filter: none
    im.rgb.insert(im.rgb.end(), raw.begin() + static_cast<std::ptrdiff_t>(y * row + 1),
                  raw.begin() + static_cast<std::ptrdiff_t>((y + 1) * row));
  }
  return im;
}
}  // namespace

TEST_CASE("image: CRC-32 and Adler-32 check values") {
  const std::string digits = "123456789", wiki = "Wikipedia";
  const auto* d = reinterpret_cast<const std::uint8_t*>(digits.data());
  CHECK(loca::image::detail::crc32(0, d, digits.size()) == 0xCBF43926u);
  CHECK(loca::image::detail::crc32(loca::image::detail::crc32(0, d, 4), d + 4, 5) == 0xCBF43926u);  // in parts
  CHECK(loca::image::detail::adler32(1, reinterpret_cast<const std::uint8_t*>(wiki.data()), wiki.size()) == 0x11E60398u);
  std::vector<std::uint8_t> ones(100000, 0xFF);  // long input: the modulo is taken in time
  std::uint32_t s1 = 1, s2 = 0;
  for (std::uint8_t c : ones) {
    s1 = (s1 + c) % 65521u;
    s2 = (s2 + s1) % 65521u;
  }
  CHECK(loca::image::detail::adler32(1, ones.data(), ones.size()) == ((s2 << 16) | s1));
}

TEST_CASE("image: PNG and PPM read back; a frame of the renderer") {
  const rc::Renderer<64, true> renderer;
  std::vector<std::uint8_t> frame(64 * 64 * 3);
  renderer.render({2.0, -1.2, 0, 0}, frame.data());
  std::ostringstream png;
  loca::image::write_png(png, {frame.data(), 64, 64, 64 * 3});
  const auto im = decode_stored_png(png.str());
  CHECK(im.width == 64);
  CHECK(im.height == 64);
  CHECK(im.rgb == frame);
  // An image larger than one stored block (65,535 bytes), from a view with a stride.
  const int w = 161, h = 150, stride = 3 * w + 5;
  std::vector<std::uint8_t> big(static_cast<std::size_t>(stride) * h);
  loca::Rng rng(8);
  for (auto& c : big) c = static_cast<std::uint8_t>(rng.integer(256));
  std::ostringstream png2;
  loca::image::write_png(png2, {big.data(), w, h, stride});
  const auto im2 = decode_stored_png(png2.str());
  REQUIRE(im2.width == w);
  REQUIRE(im2.height == h);
  bool same = true;
  for (int y = 0; y < h; ++y)
    same = same && std::memcmp(&im2.rgb[static_cast<std::size_t>(y) * 3 * w], &big[static_cast<std::size_t>(y) * stride], 3 * w) == 0;
  CHECK(same);
  // PPM round trip, with a comment in the header.
  std::stringstream ppm;
  loca::image::write_ppm(ppm, {frame.data(), 64, 64, 64 * 3});
  std::string text = ppm.str();
  text.insert(3, "# a comment\n");
  std::istringstream in(text);
  const auto back = loca::image::read_ppm(in);
  CHECK(back.width == 64);
  CHECK(back.rgb == frame);
  std::istringstream bad("P3\n1 1\n255\n0 0 0\n");
  CHECK_THROWS_AS(loca::image::read_ppm(bad), loca::Error);
  std::istringstream short_data("P6\n2 2\n255\nabc");
  CHECK_THROWS_AS(loca::image::read_ppm(short_data), loca::Error);
}

// -- the oracle --------------------------------------------------------------------------------------

TEST_CASE("reacher oracle: near the ceiling, far above a random policy, and its plan replays") {
  // The ceilings: 4 (task A) or 2 (task B) per physics step for 1000 steps.
  const auto a = rc::oracle_return(loca::Task::A, 6, 1);
  const auto b = rc::oracle_return(loca::Task::B, 6, 1);
  CHECK(a.mean > 3850.0);
  CHECK(a.mean <= 4000.0);
  CHECK(b.mean > 1925.0);
  CHECK(b.mean <= 2000.0);
  CHECK(a.stderr_ > 0.0);
  // The plan's return is what executing its controller in the environment gives.
  Env env;
  loca::Rng rng(1);
  env.set_task(loca::Task::B);
  const auto start = env.sample_start(loca::Start::evaluation, rng);
  const auto plan = rc::oracle_plan(env, start, loca::Task::B);
  env.reset_to(start);
  double g = 0.0, g_random = 0.0;
  for (int k = 0; k < Env::decisions_per_episode; ++k) g += env.step(plan.action(k, env.model(), env.state()), rng).reward;
  CHECK(g == plan.expected_return);
  env.reset_to(start);
  for (int k = 0; k < Env::decisions_per_episode; ++k)
    g_random += env.step(random_action(rng), rng).reward;
  CHECK(g_random < 0.5 * g);
}

TEST_CASE("ReacherLoCA works with the protocol's evaluate_policy (undiscounted)") {
  Env env;
  env.set_task(loca::Task::B);
  const auto random_policy = [](const Env::Observation&, loca::Rng& rng) { return random_action(rng); };
  loca::Rng a(21), b(21);
  const double mean = loca::evaluate_policy(env, random_policy, loca::Start::evaluation, 3, a);
  // The same episodes by hand: reset, then the policy's and the environment's draws in turn.
  double total = 0.0;
  for (int i = 0; i < 3; ++i) {
    auto obs = env.reset(loca::Start::evaluation, b);
    for (;;) {
      const auto r = env.step(random_policy(obs, b), b);
      total += r.reward;
      if (r.truncated) break;
      obs = r.observation;
    }
  }
  CHECK(mean == total / 3);
  CHECK(a == b);
}
