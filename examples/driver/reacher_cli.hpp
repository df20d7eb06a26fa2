// The `loca reacher` subcommands (ReacherLoCA, Section 4 of the paper):
//     loca reacher simulate --q1 A --q2 B [--qd1 C] [--qd2 D] --controls FILE|-
//     loca reacher render --q1 A --q2 B [--size 32|64|84|128] [--aa on|off] --out FILE.ppm|FILE.png
//     loca reacher episode [--policy random|oracle] [--phase 1|2|3|eval] [--task A|B] [--seed S]
//                          [--size 32|64|84|128] [--aa on|off] --frames DIR
// Included by examples/loca.cpp after cli.hpp; main() dispatches `loca reacher ...` to
// reacher_command(args) with the words after "reacher". Usage errors throw cli::UsageError
// (exit code 2 in main), naming the flag and the allowed values.
//
// simulate: no action repeat, no T1-zone, task A's reward; the output line after step k is
// "k q1 q2 qd1 qd2 finger_x finger_y reward" with %.17g numbers (they read back exactly).
// Choice: blank lines and lines starting with '#' in the controls are skipped (and counted in the
// line numbers of error messages); lines are stepped as they are read, so a malformed line stops
// the run after the lines before it were printed. Controls outside [-1, 1] are clipped, as
// MuJoCo's ctrllimited motors do.
// episode: Choice: --phase also takes `eval` (the evaluation distribution, the oracle's); the task
// defaults to the phase's (A in phase 1, B otherwise); --frames DIR is created when missing and
// receives frame_0000.png (the start) to frame_0500.png (after the last decision).
#pragma once

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include "cli.hpp"
#include "files.hpp"
#include "driver.hpp"

namespace driver::reacher_cli {

inline const char* const help =
    "usage: loca reacher <subcommand> [flags]\n"
    "\n"
    "subcommands:\n"
    "  simulate   step the arm with one control line per physics step; print the trajectory\n"
    "  render     draw one frame of the top-down camera as PPM or PNG\n"
    "  episode    run one ReacherLoCA episode, write its frames, print its return\n"
    "\n"
    "  loca reacher --method planet [flags]   PlaNet's study of Figure 3 (loca reacher --method planet --help)\n"
    "  loca reacher <subcommand> --help   the flags of a subcommand\n";

/// Calls f(renderer) with the Renderer of the run-time size and anti-aliasing choice.
template <class F>
void with_renderer(int size, bool aa, F&& f) {
  namespace rc = loca::reacher;
  if (size == 32) aa ? f(rc::Renderer<32, true>()) : f(rc::Renderer<32, false>());
  else if (size == 64) aa ? f(rc::Renderer<64, true>()) : f(rc::Renderer<64, false>());
  else if (size == 84) aa ? f(rc::Renderer<84, true>()) : f(rc::Renderer<84, false>());
  else aa ? f(rc::Renderer<128, true>()) : f(rc::Renderer<128, false>());
}

inline int parse_size(const cli::Parser& p) {
  if (auto v = p.get("--size")) return std::stoi(cli::parse_choice("--size", *v, {"32", "64", "84", "128"}));
  return loca::ReacherDefaults::image_size;
}
inline bool parse_aa(const cli::Parser& p) {
  if (auto v = p.get("--aa")) return cli::parse_choice("--aa", *v, {"on", "off"}) == "on";
  return loca::ReacherDefaults::anti_aliasing;
}
inline double required_real(const cli::Parser& p, const std::string& flag, double lo, double hi) {
  const auto v = p.get(flag);
  if (!v) cli::fail("flag '" + flag + "' is required");
  return cli::parse_real(flag, *v, lo, hi);
}

/// Writes the canvas as PNG or PPM, by the file name's extension, whole or not at all. `checked`:
/// the path was checked already (frames of an episode, into a folder the command made).
inline void write_image(const std::string& flag, const std::string& path, const loca::image::View& view,
                        bool checked = false) {
  const auto ends_with = [&](const std::string& suffix) {
    return path.size() > suffix.size() && path.compare(path.size() - suffix.size(), suffix.size(), suffix) == 0;
  };
  const bool png = ends_with(".png"), ppm = ends_with(".ppm");
  if (!png && !ppm) cli::fail("flag '" + flag + "' needs a file name ending in .ppm or .png, got '" + path + "'");
  if (checked) {
    std::ostringstream os(std::ios::binary);
    if (png) loca::image::write_png(os, view);
    else loca::image::write_ppm(os, view);
    loca::io::write_file_atomically(path, os.str());
    return;
  }
  files::OutputFile out(flag, path);
  if (png) loca::image::write_png(out.stream(), view);
  else loca::image::write_ppm(out.stream(), view);
  out.commit();
}

inline int simulate(const std::vector<std::string>& args) {
  cli::Parser p("reacher simulate", "--q1 A --q2 B [--qd1 C] [--qd2 D] --controls FILE|-",
                {{"--q1", "A", "initial shoulder angle (rad)"},
                 {"--q2", "B", "initial wrist angle (rad; the soft limit is +-2.7925)"},
                 {"--qd1", "C", "initial shoulder rate (rad/s, default 0)"},
                 {"--qd2", "D", "initial wrist rate (rad/s, default 0)"},
                 {"--controls", "FILE|-",
                  "one \"u1 u2\" line per physics step (- reads stdin); blank lines\nand lines starting with # are skipped; "
                  "controls are clipped\nto [-1, 1]"}});
  if (!p.parse(args)) return 0;
  loca::reacher::Joints s;
  s.q1 = required_real(p, "--q1", -1e6, 1e6);
  s.q2 = required_real(p, "--q2", -1e6, 1e6);
  if (auto v = p.get("--qd1")) s.qd1 = cli::parse_real("--qd1", *v, -1e6, 1e6);
  if (auto v = p.get("--qd2")) s.qd2 = cli::parse_real("--qd2", *v, -1e6, 1e6);
  const auto path = p.get("--controls");
  if (!path) cli::fail("flag '--controls' is required: a file of \"u1 u2\" lines, or - for stdin");
  std::ifstream file;
  if (*path != "-") {
    std::error_code ec;
    if (std::filesystem::is_directory(*path, ec)) cli::fail("flag '--controls': '" + *path + "' is a folder, not a file");
    file.open(*path);
    if (!file) cli::fail("flag '--controls': cannot read '" + *path + "'");
  }
  std::istream& in = *path == "-" ? std::cin : file;
  const loca::reacher::Model model;
  std::string line;
  long long line_no = 0, step = 0;
  char buf[512];
  while (std::getline(in, line)) {
    ++line_no;
    const auto first = line.find_first_not_of(" \t\r");
    if (first == std::string::npos || line[first] == '#') continue;
    std::istringstream fields(line);
    std::string a, b, extra;
    fields >> a >> b;
    const bool three = static_cast<bool>(fields >> extra);
    char* end_a = nullptr;
    char* end_b = nullptr;
    const double u1 = std::strtod(a.c_str(), &end_a), u2 = b.empty() ? 0.0 : std::strtod(b.c_str(), &end_b);
    if (a.empty() || b.empty() || three || *end_a != '\0' || *end_b != '\0' || !std::isfinite(u1) || !std::isfinite(u2))
      cli::fail("flag '--controls': line " + std::to_string(line_no) + " must hold two finite numbers \"u1 u2\", got '" +
                line + "'");
    loca::reacher::step(model, s, u1, u2);
    ++step;
    const Eigen::Vector2d f = loca::reacher::finger(s);
    const double reward = loca::ReacherLoCA<>::step_reward(loca::Task::A, f);
    std::snprintf(buf, sizeof buf, "%lld %.17g %.17g %.17g %.17g %.17g %.17g %.17g\n", step, s.q1, s.q2, s.qd1, s.qd2,
                  f.x(), f.y(), reward);
    std::cout << buf;
  }
  return 0;
}

inline int render(const std::vector<std::string>& args) {
  cli::Parser p("reacher render", "--q1 A --q2 B [--size 32|64|84|128] [--aa on|off] --out FILE.ppm|FILE.png",
                {{"--q1", "A", "shoulder angle (rad)"},
                 {"--q2", "B", "wrist angle (rad)"},
                 {"--size", "N", "image size: 32|64|84|128 (default: 64)"},
                 {"--aa", "on|off", "4x4 supersampled anti-aliasing (default: on)"},
                 {"--out", "FILE", "the image to write: FILE.ppm or FILE.png"}});
  if (!p.parse(args)) return 0;
  const double q1 = required_real(p, "--q1", -1e6, 1e6), q2 = required_real(p, "--q2", -1e6, 1e6);
  const int size = parse_size(p);
  const bool aa = parse_aa(p);
  const auto out = p.get("--out");
  if (!out) cli::fail("flag '--out' is required: FILE.ppm or FILE.png");
  with_renderer(size, aa, [&](const auto& renderer) {
    std::vector<std::uint8_t> rgb(renderer.bytes);
    renderer.render({q1, q2, 0.0, 0.0}, rgb.data());
    write_image("--out", *out, {rgb.data(), size, size, 3 * std::ptrdiff_t{size}});
  });
  std::cout << "wrote " << *out << '\n';
  return 0;
}

inline int episode(const std::vector<std::string>& args) {
  cli::Parser p("reacher episode", "[--policy random|oracle] [--phase 1|2|3|eval] [--task A|B] [--seed S] --frames DIR",
                {{"--policy", "P", "random|oracle (default: random); the oracle plans with the true\nsimulator"},
                 {"--phase", "K", "initial-state distribution: 1|2|3|eval (default: 1)"},
                 {"--task", "T", "A|B (default: the phase's task: A in phase 1, B otherwise)"},
                 {"--seed", "S", "seed of the initial state and the random policy (default: 1)"},
                 {"--size", "N", "frame size: 32|64|84|128 (default: 64)"},
                 {"--aa", "on|off", "4x4 supersampled anti-aliasing (default: on)"},
                 {"--frames", "DIR", "directory for frame_0000.png ... (created if missing); frame k is\nthe view after k decisions"}});
  if (!p.parse(args)) return 0;
  std::string policy = "random", phase = "1";
  if (auto v = p.get("--policy")) policy = cli::parse_choice("--policy", *v, {"random", "oracle"});
  if (auto v = p.get("--phase")) phase = cli::parse_choice("--phase", *v, {"1", "2", "3", "eval"});
  loca::Task task = phase == "1" ? loca::Task::A : loca::Task::B;
  if (auto v = p.get("--task")) task = cli::parse_choice("--task", *v, {"A", "B"}) == "A" ? loca::Task::A : loca::Task::B;
  std::uint64_t seed = 1;
  if (auto v = p.get("--seed")) seed = cli::parse_unsigned("--seed", *v);
  const int size = parse_size(p);
  const bool aa = parse_aa(p);
  const auto dir = p.get("--frames");
  if (!dir) cli::fail("flag '--frames' is required: the directory for the frames");
  std::error_code ec;
  std::filesystem::create_directories(*dir, ec);
  if (!std::filesystem::is_directory(*dir)) cli::fail("flag '--frames': cannot create the directory '" + *dir + "'");
  files::remove_stale_temporaries(*dir, false);

  const loca::Start start = phase == "1"   ? loca::Start::phase1
                            : phase == "2" ? loca::Start::phase2
                            : phase == "3" ? loca::Start::phase3
                                           : loca::Start::evaluation;
  loca::ReacherLoCA<> env;
  env.set_task(task);
  loca::Rng rng(seed);
  env.reset(start, rng);
  loca::reacher::OraclePlan plan;
  if (policy == "oracle") plan = loca::reacher::oracle_plan(env, env.state(), task);
  double ret = 0.0;
  with_renderer(size, aa, [&](const auto& renderer) {
    std::vector<std::uint8_t> rgb(renderer.bytes);
    char name[32];
    for (int k = 0;; ++k) {
      renderer.render(env.state(), rgb.data());
      std::snprintf(name, sizeof name, "frame_%04d.png", k);
      write_image("--frames", (std::filesystem::path(*dir) / name).string(), {rgb.data(), size, size, 3 * std::ptrdiff_t{size}},
                  /*checked=*/k > 0);
      if (k == loca::ReacherLoCA<>::decisions_per_episode) break;
      Eigen::Vector2d action;
      if (policy == "oracle") {
        action = plan.action(k, env.model(), env.state());
      } else {  // two draws in a fixed order
        action(0) = rng.uniform(-1, 1);
        action(1) = rng.uniform(-1, 1);
      }
      ret += env.step(action, rng).reward;
    }
  });
  char number[32];
  std::snprintf(number, sizeof number, "%.17g", ret);
  std::cout << "ReacherLoCA task " << loca::to_string(task) << ", start "
            << (phase == "eval" ? std::string("evaluation") : "phase " + phase) << ", policy " << policy << ", seed "
            << seed << ": return " << number << " (" << loca::ReacherLoCA<>::decisions_per_episode + 1 << " frames in "
            << *dir << ")\n";
  return 0;
}

}  // namespace driver::reacher_cli

namespace driver {
/// `loca reacher <subcommand> ...`: args are the words after "reacher".
inline int reacher_command(const std::vector<std::string>& args) {
  if (args.empty() || args[0] == "--help" || args[0] == "-h" || args[0] == "help") {
    std::cout << reacher_cli::help;
    return args.empty() ? 2 : 0;
  }
  const std::vector<std::string> rest(args.begin() + 1, args.end());
  if (args[0] == "simulate") return reacher_cli::simulate(rest);
  if (args[0] == "render") return reacher_cli::render(rest);
  if (args[0] == "episode") return reacher_cli::episode(rest);
  cli::fail("unknown subcommand 'reacher " + args[0] + "' (allowed: simulate, render, episode)");
}
}  // namespace driver
