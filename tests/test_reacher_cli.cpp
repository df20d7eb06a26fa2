// `loca reacher` subcommands, called in-process: output against the library, usage errors.
#include <doctest/doctest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "reacher_cli.hpp"

namespace {

/// Runs reacher_command with std::cout captured.
std::string run(const std::vector<std::string>& args, int* code = nullptr) {
  std::ostringstream out;
  auto* old = std::cout.rdbuf(out.rdbuf());
  try {
    const int rc = driver::reacher_command(args);
    if (code) *code = rc;
  } catch (...) {
    std::cout.rdbuf(old);
    throw;
  }
  std::cout.rdbuf(old);
  return out.str();
}

/// The message of the usage error that `args` raise ("" when none).
std::string usage_error(const std::vector<std::string>& args) {
  try {
    run(args);
  } catch (const driver::cli::UsageError& e) {
    return e.message;
  }
  return "";
}

std::filesystem::path temp_dir() {
  const auto dir = std::filesystem::temp_directory_path() / "loca_reacher_cli_test";
  std::filesystem::create_directories(dir);
  return dir;
}

}  // namespace

TEST_CASE("loca reacher simulate: one line per physics step, the library's numbers") {
  const auto file = temp_dir() / "controls.txt";
  {
    std::ofstream f(file);
    f << "# u1 u2\n0.5 -1\n\n3 0.25\n-1 1\n";
  }
  const std::string out = run({"simulate", "--q1", "0.3", "--q2", "-1", "--qd2", "2", "--controls", file.string()});
  std::istringstream in(out);
  const loca::reacher::Model model;
  loca::reacher::Joints s{0.3, -1.0, 0.0, 2.0};
  const double u[3][2] = {{0.5, -1}, {3, 0.25}, {-1, 1}};
  for (int k = 0; k < 3; ++k) {
    loca::reacher::step(model, s, u[k][0], u[k][1]);
    int step = 0;
    double q1, q2, qd1, qd2, fx, fy, reward;
    REQUIRE(static_cast<bool>(in >> step >> q1 >> q2 >> qd1 >> qd2 >> fx >> fy >> reward));
    CHECK(step == k + 1);
    CHECK(q1 == s.q1);  // %.17g reads back exactly
    CHECK(q2 == s.q2);
    CHECK(qd1 == s.qd1);
    CHECK(qd2 == s.qd2);
    CHECK(fx == loca::reacher::finger(s).x());
    CHECK(fy == loca::reacher::finger(s).y());
    CHECK(reward == 0.0);
  }
  std::string rest;
  CHECK(!(in >> rest));
  // Task A's reward at T1: 4 per step.
  const auto q = loca::reacher::inverse_kinematics(loca::reacher::target_t1(), 1);
  REQUIRE(q.has_value());
  {
    std::ofstream f(file);
    f << "0 0\n";
  }
  const std::string at_t1 =
      run({"simulate", "--q1", std::to_string((*q)(0)), "--q2", std::to_string((*q)(1)), "--controls", file.string()});
  CHECK(at_t1.substr(at_t1.rfind(' ') + 1) == "4\n");
}

TEST_CASE("loca reacher: usage errors name the flag, the allowed values or the line") {
  const auto file = temp_dir() / "bad.txt";
  {
    std::ofstream f(file);
    f << "0 0\n0.1 0.2\n1 nan\n";
  }
  CHECK(usage_error({"simulate", "--q1", "0", "--q2", "0", "--controls", file.string()}).find("line 3") !=
        std::string::npos);
  {
    std::ofstream f(file);
    f << "0 0 0\n";
  }
  CHECK(usage_error({"simulate", "--q1", "0", "--q2", "0", "--controls", file.string()}).find("line 1") !=
        std::string::npos);
  CHECK(usage_error({"simulate", "--q2", "0", "--controls", "-"}).find("--q1") != std::string::npos);
  CHECK(usage_error({"simulate", "--q1", "abc", "--q2", "0", "--controls", "-"}).find("--q1") != std::string::npos);
  CHECK(usage_error({"simulate", "--q1", "0", "--q2", "0", "--controls", "/nonexistent/x"}).find("--controls") !=
        std::string::npos);
  CHECK(usage_error({"simulate", "--q1", "0", "--q2", "0", "--controls", temp_dir().string()}).find("is a folder") !=
        std::string::npos);
  CHECK(usage_error({"render", "--q1", "0", "--q2", "0", "--out", temp_dir().string() + "/"}).find("--out") != std::string::npos);
  CHECK(usage_error({"render", "--q1", "0", "--q2", "0", "--size", "48", "--out", "x.png"}).find("32|64|84|128") !=
        std::string::npos);
  CHECK(usage_error({"render", "--q1", "0", "--q2", "0", "--out", "x.jpg"}).find(".ppm or .png") != std::string::npos);
  CHECK(usage_error({"render", "--q1", "0", "--q2", "0", "--aa", "yes", "--out", "x.png"}).find("on|off") !=
        std::string::npos);
  CHECK(usage_error({"episode", "--policy", "greedy", "--frames", "d"}).find("random|oracle") != std::string::npos);
  CHECK(usage_error({"episode", "--phase", "4", "--frames", "d"}).find("1|2|3|eval") != std::string::npos);
  CHECK(usage_error({"episode", "--task", "C", "--frames", "d"}).find("A|B") != std::string::npos);
  CHECK(usage_error({"episode", "--policy", "random"}).find("--frames") != std::string::npos);
  CHECK(usage_error({"episode", "--frames", "d", "--bogus", "1"}).find("--bogus") != std::string::npos);
  CHECK(usage_error({"jump"}).find("simulate, render, episode") != std::string::npos);
  int code = -1;
  CHECK(run({"render", "--help"}, &code).find("usage: loca reacher render") != std::string::npos);
  CHECK(code == 0);
}

TEST_CASE("loca reacher render and episode write the frames the library draws") {
  const auto dir = temp_dir();
  const std::string ppm = (dir / "frame.ppm").string();
  run({"render", "--q1", "0.5", "--q2", "1.25", "--size", "84", "--aa", "off", "--out", ppm});
  std::ifstream f(ppm, std::ios::binary);
  const auto im = loca::image::read_ppm(f);
  REQUIRE(im.width == 84);
  std::vector<std::uint8_t> expect(84 * 84 * 3);
  loca::reacher::Renderer<84, false>().render({0.5, 1.25, 0, 0}, expect.data());
  CHECK(im.rgb == expect);

  const auto frames = dir / "episode";
  std::filesystem::remove_all(frames);
  const std::string out = run({"episode", "--policy", "oracle", "--phase", "eval", "--task", "A", "--seed", "3",
                               "--size", "32", "--frames", frames.string()});
  CHECK(std::filesystem::exists(frames / "frame_0000.png"));
  CHECK(std::filesystem::exists(frames / "frame_0500.png"));
  CHECK(!std::filesystem::exists(frames / "frame_0501.png"));
  // The printed return is the oracle's plan from the same start.
  loca::ReacherLoCA<> env;
  loca::Rng rng(3);
  env.set_task(loca::Task::A);
  env.reset(loca::Start::evaluation, rng);
  const auto plan = loca::reacher::oracle_plan(env, env.state(), loca::Task::A);
  char expect_text[64];
  std::snprintf(expect_text, sizeof expect_text, "return %.17g ", plan.expected_return);
  CHECK(out.find(expect_text) != std::string::npos);
  std::filesystem::remove_all(dir);
}
