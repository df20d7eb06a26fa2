// The `loca` driver: usage errors exit with code 2 and name the flag; --help documents every
// flag; a short run writes its files.
#include <doctest/doctest.h>

#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>
#include <sys/wait.h>

#include "../examples/driver/cli.hpp"

#ifndef LOCA_DRIVER
#error "LOCA_DRIVER (the path of the loca executable) must be defined by the build"
#endif

namespace {
struct Outcome {
  int code;
  std::string output;  // stdout and stderr together
};
/// Runs the driver with `args`; `redirect` says where its output goes (default: both streams).
Outcome run(const std::string& args, const std::string& redirect = "2>&1") {
  const std::string cmd = std::string("'") + LOCA_DRIVER + "' " + args + " " + redirect;
  FILE* pipe = popen(cmd.c_str(), "r");
  REQUIRE(pipe != nullptr);
  std::string out;
  std::array<char, 4096> buf{};
  std::size_t n;
  while ((n = std::fread(buf.data(), 1, buf.size(), pipe)) > 0) out.append(buf.data(), n);
  const int status = pclose(pipe);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, out};
}
std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  REQUIRE(f.good());
  return {std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>()};
}
}  // namespace

TEST_CASE("usage errors exit with code 2 and a message naming the flag") {
  struct Case {
    const char* args;
    const char* message;
  };
  const Case cases[] = {
      {"gridworld --runs 0", "'--runs' needs an integer in [1, 100000], got '0'"},
      {"gridworld --runs abc", "'--runs'"},
      {"gridworld --runs", "'--runs' needs a value"},
      {"gridworld --bogus 3", "unknown flag '--bogus'"},
      {"gridworld --method foo", "'--method' must be one of mb-1-r|mb-1-c|mb-2-r|sarsa-lambda|all, got 'foo'"},
      {"gridworld --method mb-1-r,,mb-1-c", "'--method' has an empty item"},
      {"gridworld --stochasticity 1.5", "flag '--stochasticity': GridWorld: stochasticity must lie in [0, 1], got 1.5"},
      {"gridworld --stochasticity nan", "'--stochasticity'"},
      {"gridworld --seed -1", "'--seed' needs a non-negative integer"},
      {"gridworld --threads 5000", "'--threads'"},
      {"gridworld --trace sometimes", "'--trace' must be one of dutch|accumulating|replacing"},
      {"gridworld --phase-steps 10,20", "'--phase-steps' needs three numbers"},
      {"gridworld --eval-interval 0", "'--eval-interval'"},
      {"gridworld --runs 2 --runs 3", "'--runs' given twice"},
      {"gridworld --quiet=yes", "'--quiet' takes no value"},
      {"gridworld stray", "unexpected argument 'stray'"},
      {"gridworld --csv /nonexistent-dir/x.csv", "'--csv': cannot write '/nonexistent-dir/x.csv'"},
      {"mountaincar --heatmap-run 1", "flag '--heatmap-run' needs '--heatmaps DIR'"},
      {"mountaincar --runs 2 --heatmaps /tmp/loca-h --heatmap-run 2", "'--heatmap-run' needs an integer in [0, 1], got '2'"},
      {"mountaincar --heatmaps /tmp/loca-h --heatmap-every 0", "'--heatmap-every' needs an integer in [1, "},
      {"gridworld --csv X --json X --svg X", "flags '--csv' and '--json' name the same file 'X'"},
      {"gridworld --csv /tmp", "'--csv': '/tmp' is a folder, not a file"},
      {"gridworld --method mb-1-r,mb-1-r", "'--method' names 'mb-1-r' twice"},
      {"mountaincar --stochasticity 0,0.3,0", "'--stochasticity' names 0 twice"},
      {"mountaincar --stochasticity 0.3,0.30", "'--stochasticity' names 0.3 twice"},
      {"mountaincar --stochasticity 0.3 --probes P --probes-svg P", "flags '--probes' and '--probes-svg' name the same file 'P'"},
      {"mountaincar --tilings 4", "'--tilings' must name a tile coding compiled in (3 of 18x18, 5 of 14x14, 10 of 10x10), got '4'"},
      {"mountaincar --tilings 3 --tiles 14", "'--tiles' must name a tile coding compiled in (3 of 18x18, 5 of 14x14, 10 of 10x10) with --tilings 3, got '14'"},
      {"mountaincar --tiles 12", "'--tiles' must name a tile coding compiled in"},
      {"mountaincar --eval-region middle", "'--eval-region' must be one of paper|full, got 'middle'"},
      {"mountaincar --alpha 0", "flag '--alpha': LinearSarsaParams: alpha must lie in (0, 1], got 0"},
      {"mountaincar --beta 2", "flag '--beta': LinearDynaParams: beta must lie in (0, 1], got 2"},
      {"mountaincar --epsilon -0.5", "flag '--epsilon': LinearSarsaParams: epsilon must lie in [0, 1], got -0.5"},
      {"mountaincar --method nonlinear-dyna-q --alpha 1", "flag '--alpha': NonlinearDynaParams: alpha must lie in (0, 1), got 1"},
      {"mountaincar --lambda x", "'--lambda'"},
      {"mountaincar --method linear-sarsa", "'--method' must be one of sarsa-lambda|linear-dyna|adaptive-linear-dyna"},
      {"mountaincar --stochasticity 0,2", "flag '--stochasticity': MountainCar: stochasticity must lie in [0, 1], got 2"},
      {"mountaincar --steps-per-phase 0", "'--steps-per-phase'"},
      {"mountaincar --buffer 0", "'--buffer'"},
      {"mountaincar --optimal-grid 3", "'--optimal-grid'"},
      {"mountaincar --heatmaps /proc/loca-test", "'--heatmaps': cannot create the folder"},
      {"mountaincar --json /nonexistent-dir/m.json", "'--json': cannot write"},
      {"mountaincar --method nonlinear-dyna-q,sarsa-lambda", "nonlinear-dyna-q runs on a schedule of its own"},
      {"mountaincar --method nonlinear-dyna-q --tilings 5", "'--tilings' does not apply to nonlinear-dyna-q"},
      {"mountaincar --method nonlinear-dyna-q --lambda 0.5", "'--lambda' does not apply to nonlinear-dyna-q (it sets a parameter of sarsa-lambda)"},
      {"mountaincar --queue-drop 0", "flag '--queue-drop': LinearDynaParams: queue_drop must lie in (0, 1], got 0"},
      {"gridworld --model-alpha 0", "flag '--model-alpha': TabularModelParams: alpha must lie in (0, 1], got 0"},
      {"gridworld --sarsa-lambda 2", "flag '--sarsa-lambda': SarsaParams: lambda must lie in [0, 1], got 2"},
      {"nonlinear-diagnosis --batch 0", "flag '--batch': NonlinearDynaParams: batch must lie in [1, 1e+06], got 0"},
      {"mountaincar --sweep paper --out /tmp/loca-sweep-unused --csv x.csv", "'--csv' cannot be used with --sweep: a sweep writes each run's curve under --out"},
      {"mountaincar --sampling uniform", "'--sampling' does not apply to sarsa-lambda, linear-dyna, adaptive-linear-dyna (it sets a parameter of nonlinear-dyna-q)"},
      {"mountaincar --method nonlinear-dyna-q --sampling sometimes", "'--sampling' must be one of uniform|reward-emphasis"},
      {"mountaincar --method nonlinear-dyna-q --learning-buffer 0", "'--learning-buffer'"},
      {"mountaincar --method nonlinear-dyna-q --planning-buffer x", "'--planning-buffer'"},
      {"mountaincar --q-network per-action", "'--q-network' does not apply to sarsa-lambda, linear-dyna, adaptive-linear-dyna (it sets a parameter of nonlinear-dyna-q)"},
      {"mountaincar --method nonlinear-dyna-q --q-network separate", "'--q-network' must be one of per-action|shared, got 'separate'"},
      {"nonlinear-diagnosis --q-network one", "'--q-network' must be one of per-action|shared"},
      {"mountaincar --sweep paper --out /tmp/loca-sweep-unused --q-network per-action", "'--q-network' cannot be used with --sweep"},
      {"mountaincar --inputs raw", "'--inputs' does not apply to sarsa-lambda, linear-dyna, adaptive-linear-dyna (it sets a parameter of nonlinear-dyna-q)"},
      {"mountaincar --net-init paper-code", "'--net-init' does not apply to sarsa-lambda, linear-dyna, adaptive-linear-dyna (it sets a parameter of nonlinear-dyna-q)"},
      {"mountaincar --method nonlinear-dyna-q --inputs scaled", "'--inputs' must be one of normalised|raw, got 'scaled'"},
      {"mountaincar --method nonlinear-dyna-q --net-init xavier", "'--net-init' must be one of pytorch|paper-code, got 'xavier'"},
      {"nonlinear-diagnosis --inputs normalized", "'--inputs' must be one of normalised|raw, got 'normalized'"},
      {"nonlinear-diagnosis --net-init kaiming", "'--net-init' must be one of pytorch|paper-code"},
      {"mountaincar --sweep paper --out /tmp/loca-sweep-unused --inputs raw", "'--inputs' cannot be used with --sweep"},
      {"nonlinear-diagnosis --every 0", "'--every' needs an integer in [1, 3000000], got '0'"},
      {"nonlinear-diagnosis --steps 3000001", "'--steps' needs an integer in [1, 3000000]"},
      {"nonlinear-diagnosis --run -1", "'--run'"},
      {"nonlinear-diagnosis --bogus", "unknown flag '--bogus'"},
      {"mountaincar --sweep /tmp --count", "flag '--sweep': '/tmp' is a folder, not a sweep file"},
      {"frobnicate", "unknown command 'frobnicate'"},
      {"", "usage: loca <command>"},
  };
  for (const auto& c : cases) {
    CAPTURE(c.args);
    const auto r = run(c.args);
    CHECK(r.code == 2);
    CHECK(r.output.find(c.message) != std::string::npos);
  }
}

TEST_CASE("terminal escape codes in a bad flag value are shown as text, not sent to the terminal") {
  const auto r = run("gridworld --method \"$(printf 'red\\033[31m')\"");
  CHECK(r.code == 2);
  CHECK(r.output.find('\x1b') == std::string::npos);
  CHECK(r.output.find("got 'red\\x1b[31m'") != std::string::npos);
}

TEST_CASE("--help documents every flag and exits with 0") {
  const auto r = run("gridworld --help");
  CHECK(r.code == 0);
  for (const char* flag : {"--method", "--runs", "--seed", "--threads", "--stochasticity", "--csv", "--json", "--svg",
                           "--quiet", "--trace", "--phase-steps", "--eval-interval", "--eval-episodes", "--help"})
    CHECK(r.output.find(flag) != std::string::npos);
  CHECK(run("--help").code == 0);
  const auto mc = run("mountaincar --help");
  CHECK(mc.code == 0);
  for (const char* flag : {"--method", "--stochasticity", "--runs", "--seed", "--threads", "--steps-per-phase",
                           "--eval-interval", "--eval-episodes", "--eval-region", "--alpha", "--beta", "--epsilon",
                           "--lambda", "--tilings", "--tiles", "--buffer", "--csv", "--json", "--svg", "--heatmaps",
                           "--quiet"})
    CHECK(mc.output.find(flag) != std::string::npos);
  CHECK(run("--version").output.find("loca.hpp 0.1.0") != std::string::npos);
  const auto nd = run("nonlinear-diagnosis --help");
  CHECK(nd.code == 0);
  for (const char* flag : {"--run", "--seed", "--steps", "--every", "--q-network", "--net-init", "--inputs", "--help"})
    CHECK(nd.output.find(flag) != std::string::npos);
  for (const char* flag : {"--q-network", "--net-init", "--inputs"}) CHECK(mc.output.find(flag) != std::string::npos);
}

TEST_CASE("nonlinear-diagnosis prints one row every --every steps") {
  const auto r = run("nonlinear-diagnosis --steps 1500 --every 1000", "2>/dev/null");
  CHECK(r.code == 0);
  CHECK(r.output.find("nonlinear Dyna Q, run 1 of the Figure-6 study (seed 1), every 1000 steps") != std::string::npos);
  CHECK(r.output.find("\n    1000  1 ") != std::string::npos);
  CHECK(r.output.find("\n    1500  1 ") != std::string::npos);
  CHECK(r.output.find("\n    2000") == std::string::npos);
  // 25 greedy episodes per row: T1 + T2 + none = 25.
  std::istringstream rows(r.output.substr(r.output.find("\n    1000")));
  std::string line;
  std::getline(rows, line);
  std::getline(rows, line);
  std::istringstream cols(line);
  std::vector<std::string> f{std::istream_iterator<std::string>(cols), std::istream_iterator<std::string>()};
  REQUIRE(f.size() == 21);  // step ph eval last5 q-V* |q-V*|, 8 bands, dyn reward term, T1 T2 none, steps
  CHECK(std::stoi(f[17]) + std::stoi(f[18]) + std::stoi(f[19]) == 25);
  // Only the evaluation at the start has been made by step 1500: its last 10 and last 5 agree.
  CHECK(f[2] == f[3]);
  // The paper code's shared value network: named in the header, and a different agent (other weights).
  const auto shared = run("nonlinear-diagnosis --steps 1000 --every 1000 --q-network shared", "2>/dev/null");
  CHECK(shared.code == 0);
  CHECK(shared.output.find("nonlinear Dyna Q (one shared action-value network), run 1") != std::string::npos);
  const auto row = [](const std::string& out) {
    const auto at = out.find("\n    1000  1 ");
    return at == std::string::npos ? std::string() : out.substr(at, out.find('\n', at + 1) - at);
  };
  REQUIRE(!row(shared.output).empty());
  CHECK(row(shared.output) != row(r.output));
  // The paper code's variant: raw inputs and its initialisation, named in the header; other weights.
  const auto raw = run("nonlinear-diagnosis --steps 1000 --every 1000 --inputs raw --net-init paper-code", "2>/dev/null");
  CHECK(raw.code == 0);
  CHECK(raw.output.find("nonlinear Dyna Q (raw state inputs; the paper code's initialisation), run 1") != std::string::npos);
  REQUIRE(!row(raw.output).empty());
  CHECK(row(raw.output) != row(r.output));
}

TEST_CASE("mountaincar: a short run per stochasticity writes its own files and heatmaps") {
  const std::string dir = LOCA_TEST_TMPDIR;
  const auto r = run("mountaincar --runs 1 --steps-per-phase 2000 --eval-interval 1000 --eval-episodes 2 --buffer 1000"
                     " --sarsa-baseline-steps 2000 --optimal-grid 51 --stochasticity 0,0.5 --quiet --json '" + dir +
                     "/mc.json' --csv '" + dir + "/mc.csv' --heatmaps '" + dir + "/heat'");
  CHECK(r.code == 0);
  CHECK(r.output.find("MountainCarLoCA, stochasticity 0.5") != std::string::npos);
  CHECK(r.output.find("paper's baseline") != std::string::npos);
  CHECK(r.output.find("adaptive-linear-dyna") != std::string::npos);
  for (const char* f : {"/mc_p0.json", "/mc_p0.5.json", "/mc_p0.csv", "/mc_p0.5.csv",
                        "/heat/adaptive-linear-dyna_p0.5_phase2_reward.svg", "/heat/sarsa-lambda_p0_phase1_policy.svg",
                        "/heat/linear-dyna_p0_phase2_next_value.svg"}) {
    CAPTURE(f);
    std::ifstream in(dir + f);
    CHECK(in.good());
  }
  std::ifstream csv(dir + "/mc_p0.csv");
  std::string header;
  std::getline(csv, header);
  CHECK(header.rfind("method,run,phase,step,return", 0) == 0);
  CHECK(run("mountaincar --help").output.find("--heatmaps") != std::string::npos);
}

TEST_CASE("mountaincar heatmaps of another run, within a phase too, with the planning buffer's coverage") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/heat-run";
  std::filesystem::remove_all(dir);
  const auto r = run("mountaincar --method adaptive-linear-dyna --runs 2 --steps-per-phase 2000 --eval-interval 1000"
                     " --eval-episodes 2 --buffer 1000 --sarsa-baseline-steps 0 --optimal-grid 51 --stochasticity 0"
                     " --quiet --heatmaps '" + dir + "' --heatmap-run 1 --heatmap-every 1500");
  CHECK(r.code == 0);
  // Run 1's files say so; within-phase maps at steps 1500 and 3000 (not 3000's phase end, 2000 ... 4000).
  for (const char* f : {"/adaptive-linear-dyna_p0_run1_phase1_value.svg", "/adaptive-linear-dyna_p0_run1_phase2_buffer.svg",
                        "/adaptive-linear-dyna_p0_run1_step1500_policy.svg", "/adaptive-linear-dyna_p0_run1_step3000_reward.svg"}) {
    CAPTURE(f);
    CHECK(std::filesystem::exists(dir + f));
  }
  CHECK(!std::filesystem::exists(dir + "/adaptive-linear-dyna_p0_phase1_value.svg"));  // run 0: none
  std::size_t files = 0;
  for ([[maybe_unused]] const auto& e : std::filesystem::directory_iterator(dir)) ++files;
  CHECK(files == 4 * 5);  // 2 phase ends + 2 within, 5 maps each

  // A new study of run 0 removes run 0's old maps (a killed run's), keeps run 1's, counts its own.
  const std::string stale = dir + "/adaptive-linear-dyna_p0_phase7_value.svg";
  std::ofstream(stale) << "<svg/>";
  const auto r0 = run("mountaincar --method adaptive-linear-dyna --runs 2 --steps-per-phase 2000 --eval-interval 1000"
                      " --eval-episodes 2 --buffer 1000 --sarsa-baseline-steps 0 --optimal-grid 51 --stochasticity 0"
                      " --quiet --heatmaps '" + dir + "' --heatmap-every 1500");
  CHECK(r0.code == 0);
  CHECK_MESSAGE(r0.output.find("heatmaps: 20 files in") != std::string::npos, r0.output);
  CHECK(!std::filesystem::exists(stale));
  CHECK(std::filesystem::exists(dir + "/adaptive-linear-dyna_p0_run1_phase1_value.svg"));
  CHECK(std::filesystem::exists(dir + "/adaptive-linear-dyna_p0_phase1_value.svg"));

  // A map depends on its moment alone: without the maps within phases, the phase ends' policy
  // maps (their sample trajectories drawn at random starts) are the same files, byte for byte.
  const std::string alone = dir + "-ends";
  std::filesystem::remove_all(alone);
  const auto r1 = run("mountaincar --method adaptive-linear-dyna --runs 2 --steps-per-phase 2000 --eval-interval 1000"
                      " --eval-episodes 2 --buffer 1000 --sarsa-baseline-steps 0 --optimal-grid 51 --stochasticity 0"
                      " --quiet --heatmaps '" + alone + "'");
  REQUIRE(r1.code == 0);
  for (const char* f : {"/adaptive-linear-dyna_p0_phase1_policy.svg", "/adaptive-linear-dyna_p0_phase2_policy.svg"}) {
    CAPTURE(f);
    CHECK(slurp(alone + f) == slurp(dir + f));
  }
}

TEST_CASE("nonlinear Dyna Q with its task-B baseline and heatmaps") {
  const std::string dir = LOCA_TEST_TMPDIR;
  const auto r = run("mountaincar --method nonlinear-dyna-q --runs 1 --steps-per-phase 600 --eval-interval 300"
                     " --eval-episodes 1 --learning-buffer 500 --planning-buffer 500 --optimal-grid 51 --baseline-task-b"
                     " --quiet --json '" + dir + "/nl.json' --svg '" + dir + "/nl.svg' --heatmaps '" + dir + "/nlheat'" +
                     " --baseline-csv '" + dir + "/nlbase.csv'");
  CHECK(r.code == 0);
  CHECK(r.output.find("task-B baseline") != std::string::npos);
  CHECK(r.output.find("phase 1 (B)") != std::string::npos);
  // The study's own table is printed before the baseline starts, then again with everything.
  const auto early = r.output.find("before the task-B baseline (1 run in");
  CHECK(early != std::string::npos);
  CHECK(r.output.find("phase 2 (B)", early) < r.output.find("task-B baseline: every method"));
  std::ifstream json(dir + "/nl.json");
  std::stringstream j;
  j << json.rdbuf();
  CHECK(j.str().find("\"task_b_baseline\": {\"nonlinear-dyna-q\"") != std::string::npos);
  CHECK(j.str().find("\"learning_buffer\": 500") != std::string::npos);
  std::ifstream svg(dir + "/nl.svg");
  std::stringstream sv;
  sv << svg.rdbuf();
  CHECK(sv.str().find(">task-B baseline</text>") != std::string::npos);
  std::ifstream heat(dir + "/nlheat/nonlinear-dyna-q_p0_phase2_reward.svg");
  CHECK(heat.good());
  // The baseline's learning curve: one phase of 600 steps, evaluated at 0, 300 and 600.
  std::ifstream base(dir + "/nlbase.csv");
  std::vector<std::string> rows;
  for (std::string line; std::getline(base, line);) rows.push_back(line);
  REQUIRE(rows.size() == 4);
  CHECK(rows[0].rfind("method,run,phase,step,return", 0) == 0);
  CHECK(rows[1].rfind("nonlinear-dyna-q,0,1,0,", 0) == 0);
  CHECK(rows[2].rfind("nonlinear-dyna-q,0,1,300,", 0) == 0);
  CHECK(rows[3].rfind("nonlinear-dyna-q,0,1,600,", 0) == 0);
  CHECK(r.output.find("task-B baseline's learning curves (CSV): " + dir + "/nlbase.csv") != std::string::npos);
  // Without the baseline there is nothing to write.
  const auto lone = run("mountaincar --method nonlinear-dyna-q --baseline-csv '" + dir + "/x.csv'");
  CHECK(lone.code == 2);
  CHECK(lone.output.find("flag '--baseline-csv' needs '--baseline-task-b'") != std::string::npos);
}

TEST_CASE("a short run prints the table and writes CSV, JSON and SVG") {
  const std::string dir = LOCA_TEST_TMPDIR;
  const auto r = run("gridworld --method mb-1-r,sarsa-lambda --runs 2 --phase-steps 2000,1000,1000 --eval-episodes 10"
                     " --quiet --csv '" + dir + "/cli.csv' --json '" + dir + "/cli.json' --svg '" + dir + "/cli.svg'");
  CHECK(r.code == 0);
  CHECK(r.output.find("verdict") != std::string::npos);
  CHECK(r.output.find("mb-1-r") != std::string::npos);
  CHECK(r.output.find("task A 2.5961, task B 1.2951") != std::string::npos);
  CHECK(r.output.find("runs,") == std::string::npos);  // --quiet: no progress line
  std::ifstream csv(dir + "/cli.csv"), json(dir + "/cli.json"), svg(dir + "/cli.svg");
  std::string header;
  std::getline(csv, header);
  CHECK(header.rfind("method,run,phase,step,return", 0) == 0);
  std::stringstream j, s;
  j << json.rdbuf();
  s << svg.rdbuf();
  CHECK(j.str().find("\"sarsa-lambda\"") != std::string::npos);
  CHECK(s.str().find("</svg>") != std::string::npos);
  // Without --quiet the progress line goes to stderr.
  const auto loud = run("gridworld --method mb-1-r --runs 1 --phase-steps 1000,500,500 --eval-episodes 5", "2>&1 >/dev/null");
  CHECK(loud.output.find("gridworld: 1/1 runs") != std::string::npos);
  // stderr is a pipe here, not a terminal: whole lines, none rewritten with '\r'.
  CHECK(loud.output.find('\r') == std::string::npos);
  CHECK(loud.output.back() == '\n');
}

TEST_CASE("off a terminal the progress line becomes one line a minute and the final report") {
  std::ostringstream file;
  double t = 0;
  driver::cli::ProgressLog log(file, 60.0, [&] { return t; });
  std::ostream progress(&log);
  // run_parallel's reports: '\r', the line, padding; the last one ends in a newline.
  const auto report = [&](double at, const std::string& line, bool last = false) {
    t = at;
    progress << '\r' << line << "     " << (last ? "\n" : "") << std::flush;
  };
  report(0.0, "study: 0/5 runs, 0/1.00M steps, 0.0 s elapsed");
  report(0.25, "study: 0/5 runs, 1.0k/1.00M steps, 0.3 s elapsed");  // completes the first line: out
  report(30.0, "study: 0/5 runs, 40.0k/1.00M steps, 30.0 s elapsed");
  report(59.0, "study: 0/5 runs, 80.0k/1.00M steps, 59.0 s elapsed");
  // 60.75 s after the first went out: the newest complete line (the 59 s one) goes out.
  report(61.0, "study: 1/5 runs, 82.0k/1.00M steps, 61.0 s elapsed");
  report(62.0, "study: 5/5 runs, 1.00M/1.00M steps, 62.0 s elapsed", true);
  CHECK(file.str() ==
        "study: 0/5 runs, 0/1.00M steps, 0.0 s elapsed\n"
        "study: 0/5 runs, 80.0k/1.00M steps, 59.0 s elapsed\n"
        "study: 5/5 runs, 1.00M/1.00M steps, 62.0 s elapsed\n");
}
