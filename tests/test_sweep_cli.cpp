// Sweeps through the driver: a run killed with SIGKILL and resumed gives the byte-identical
// learning curve; a reduced sweep run with --threads 2 and as separate --id processes in random
// order (one killed and resumed) aggregates to the same table; a nonlinear Dyna Q run's record
// names its value-network layout, and an earlier build's record without it is refused; a study
// killed in phase 1 and resumed under a longer phase 1 (--reschedule) is that schedule's run; a
// study stopped by SIGTERM saves its states and resumes to the same curves; a few
// hundred generated bad argument vectors and sweep files each get a message and exit code 2.
#include <doctest/doctest.h>

#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "loca.hpp"
#include "sweep.hpp"  // examples/driver/: the driver's sweep files

#ifndef LOCA_DRIVER
#error "LOCA_DRIVER (the path of the loca executable) must be defined by the build"
#endif

namespace fs = std::filesystem;

namespace {
const std::string tmp = std::string(LOCA_TEST_TMPDIR) + "/sweep";

std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}
void write(const std::string& path, const std::string& text) {
  std::ofstream f(path, std::ios::binary);
  f << text;
}

/// Starts the driver with `args` (no shell), stdout and stderr into `log`; `file_limit` > 0
/// limits the size of any file it writes (RLIMIT_FSIZE: a write beyond it fails with EFBIG), so
/// that a failing write can be provoked without privileges.
pid_t spawn(const std::vector<std::string>& args, const std::string& log, rlim_t file_limit = 0) {
  std::fflush(nullptr);  // else the child's freopen writes this process's buffered output again
  const pid_t pid = fork();
  REQUIRE(pid >= 0);
  if (pid == 0) {
    std::FILE* out = std::freopen(log.c_str(), "w", stdout);
    if (out) dup2(fileno(stdout), fileno(stderr));
    if (file_limit > 0) {
      signal(SIGXFSZ, SIG_IGN);  // else the write beyond the limit kills the process
      const rlimit limit{file_limit, file_limit};
      setrlimit(RLIMIT_FSIZE, &limit);
    }
    std::vector<char*> argv;
    std::string exe = LOCA_DRIVER;
    argv.push_back(exe.data());
    std::vector<std::string> copy = args;
    for (auto& a : copy) argv.push_back(a.data());
    argv.push_back(nullptr);
    execv(exe.c_str(), argv.data());
    _exit(127);
  }
  return pid;
}
/// Waits for the child; returns its exit code, or -signal, or -1000 on the time limit.
int wait_for(pid_t pid, double limit_s = 300) {
  const auto t0 = std::chrono::steady_clock::now();
  for (;;) {
    int status = 0;
    const pid_t r = waitpid(pid, &status, WNOHANG);
    if (r == pid) return WIFEXITED(status) ? WEXITSTATUS(status) : WIFSIGNALED(status) ? -WTERMSIG(status) : -999;
    if (std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() > limit_s) {
      kill(pid, SIGKILL);
      waitpid(pid, &status, 0);
      return -1000;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
}
int run(const std::vector<std::string>& args, const std::string& log, double limit_s = 300) {
  return wait_for(spawn(args, log), limit_s);
}
/// Waits until `path` exists while the child `pid` runs (its output in `log`), for at most limit_s.
void await_file(pid_t pid, const std::string& path, const std::string& log, double limit_s = 120) {
  const auto t0 = std::chrono::steady_clock::now();
  while (!fs::exists(path)) {
    int status = 0;
    const bool running = waitpid(pid, &status, WNOHANG) == 0;
    if (!running) FAIL("the run ended before '" << path << "' was written: " << slurp(log));
    REQUIRE(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < limit_s);
    std::this_thread::sleep_for(std::chrono::microseconds(500));
  }
}
/// Starts the run, kills it with SIGKILL once its first checkpoint exists.
void run_and_kill(const std::vector<std::string>& args, const std::string& state, const std::string& log) {
  fs::remove(state);
  const pid_t pid = spawn(args, log);
  await_file(pid, state, log);
  kill(pid, SIGKILL);
  int status = 0;
  waitpid(pid, &status, 0);
  CHECK(WIFSIGNALED(status));
}
std::vector<std::string> concat(std::vector<std::string> a, const std::vector<std::string>& b) {
  a.insert(a.end(), b.begin(), b.end());
  return a;
}
}  // namespace

TEST_CASE("a run killed part-way and resumed gives the byte-identical learning curve") {
  fs::remove_all(tmp + "/kill");
  fs::create_directories(tmp + "/kill");
  const std::string sweep = tmp + "/kill/one.sweep";
  write(sweep, "runs = 1\n[adaptive-linear-dyna]\nstochasticity = 0.3\nbuffer = 3000\n");
  const std::vector<std::string> common{"mountaincar", "--sweep", sweep, "--steps-per-phase", "40000", "--eval-interval",
                                        "4000", "--eval-episodes", "3", "--checkpoint-every", "1500", "--quiet"};
  REQUIRE(run(concat(common, {"--out", tmp + "/kill/whole"}), tmp + "/kill/whole.log") == 0);
  const std::string key = "adaptive-linear-dyna/p0.3/tilings5_tiles14_alpha0.05_epsilon1_beta0.01_buffer3000";
  const std::string whole = tmp + "/kill/whole/" + key + "/run0", killed = tmp + "/kill/killed/" + key + "/run0";
  REQUIRE(fs::exists(whole + ".json"));
  CHECK(!fs::exists(whole + ".state"));  // removed once the run is complete
  run_and_kill(concat(common, {"--out", tmp + "/kill/killed"}), killed + ".state", tmp + "/kill/killed.log");
  CHECK(!fs::exists(killed + ".json"));  // nothing that looks complete
  CHECK(!fs::exists(killed + ".csv"));
  REQUIRE(run(concat(common, {"--out", tmp + "/kill/killed", "--resume"}), tmp + "/kill/resumed.log") == 0);
  REQUIRE(fs::exists(killed + ".json"));
  CHECK(slurp(killed + ".csv") == slurp(whole + ".csv"));
  CHECK(slurp(whole + ".csv").size() > 200);
  // Asked again, the complete run is skipped.
  REQUIRE(run(concat(common, {"--out", tmp + "/kill/killed"}), tmp + "/kill/again.log") == 0);
  CHECK(slurp(tmp + "/kill/again.log").find("0 ran, 1 already complete") != std::string::npos);
  // The complete run's steps count as done: the progress line reaches the total.
  auto loud = common;
  loud.pop_back();  // --quiet
  REQUIRE(run(concat(loud, {"--out", tmp + "/kill/killed"}), tmp + "/kill/loud.log") == 0);
  CHECK(slurp(tmp + "/kill/loud.log").find("1/1 runs, 80.0k/80.0k steps") != std::string::npos);
}

TEST_CASE("a DreamerV2 sweep run killed part-way and resumed gives the byte-identical learning curve") {
  fs::remove_all(tmp + "/dreamer-kill");
  fs::create_directories(tmp + "/dreamer-kill");
  const std::string sweep = tmp + "/dreamer-kill/one.sweep";
  write(sweep, "runs = 1\n[dreamerv2-reset]\nactor_entropy = 1e-3\n");
  const std::vector<std::string> common{"reacher", "--method", "dreamerv2", "--sweep", sweep, "--phase-steps", "6000,2000,2000",
                                        "--eval-interval", "1000", "--eval-episodes", "1", "--seed-episodes", "2", "--batch", "4",
                                        "--length", "8", "--horizon", "3", "--train-every", "10", "--pretrain", "5",
                                        "--checkpoint-every", "500", "--quiet"};
  REQUIRE(run(concat(common, {"--out", tmp + "/dreamer-kill/whole"}), tmp + "/dreamer-kill/whole.log") == 0);
  const std::string key = "dreamerv2-reset/kl_scale0.1_actor_entropy0.001_discount0.99";  // the reset's own KL scale
  const std::string whole = tmp + "/dreamer-kill/whole/" + key + "/run0", killed = tmp + "/dreamer-kill/killed/" + key + "/run0";
  REQUIRE(fs::exists(whole + ".json"));
  CHECK(!fs::exists(whole + ".state"));
  run_and_kill(concat(common, {"--out", tmp + "/dreamer-kill/killed"}), killed + ".state", tmp + "/dreamer-kill/killed.log");
  CHECK(!fs::exists(killed + ".json"));
  REQUIRE(run(concat(common, {"--out", tmp + "/dreamer-kill/killed", "--resume"}), tmp + "/dreamer-kill/resumed.log") == 0);
  CHECK(slurp(killed + ".csv") == slurp(whole + ".csv"));
  CHECK(slurp(whole + ".csv").find("dreamerv2-reset,0,3,10000,") != std::string::npos);
}

TEST_CASE("a DreamerV2 study killed in phase 1 and resumed with --reschedule under a longer phase 1 is that schedule's run") {
  fs::remove_all(tmp + "/dreamer-resched");
  fs::create_directories(tmp + "/dreamer-resched");
  const std::string d = tmp + "/dreamer-resched";
  const std::vector<std::string> common{"reacher", "--method", "dreamerv2", "--buffer", "keep", "--runs", "1", "--eval-interval",
                                        "1000", "--eval-episodes", "1", "--seed-episodes", "2", "--batch", "4", "--length", "8",
                                        "--horizon", "3", "--train-every", "10", "--pretrain", "5", "--oracle-episodes", "2",
                                        "--quiet"};
  const std::vector<std::string> longer{"--phase-steps", "6500,2000,2000"}, shorter{"--phase-steps", "4000,2000,2000"};
  REQUIRE(run(concat(concat(common, longer), {"--csv", d + "/whole.csv"}), d + "/whole.log") == 0);
  const std::vector<std::string> ck{"--checkpoint-dir", d + "/ck", "--checkpoint-every", "1500"};
  const std::string state = d + "/ck/dreamerv2-keep_run0.state";
  run_and_kill(concat(concat(common, shorter), ck), state, d + "/killed.log");  // its state of decision 1500
  // Without --reschedule the other schedule is refused, naming both.
  CHECK(run(concat(concat(concat(common, longer), ck), {"--resume"}), d + "/refused.log") == 2);
  CHECK_MESSAGE(slurp(d + "/refused.log").find("schedule: the state's A4000_B2000_B2000, this command's A6500_B2000_B2000") !=
                    std::string::npos,
                slurp(d + "/refused.log"));
  CHECK(slurp(d + "/refused.log").find("add --reschedule") != std::string::npos);
  REQUIRE(run(concat(concat(concat(common, longer), ck), {"--resume", "--reschedule", "--csv", d + "/resumed.csv"}), d + "/resumed.log") ==
          0);
  CHECK(slurp(d + "/resumed.csv") == slurp(d + "/whole.csv"));
  CHECK(slurp(d + "/whole.csv").find("dreamerv2-keep,0,1,6500,") != std::string::npos);
  // The finished run's phase 1 has ended: a longer one is refused, and the message says why.
  CHECK(run(concat(concat(concat(common, {"--phase-steps", "7000,2000,2000"}), ck), {"--resume", "--reschedule"}), d + "/ended.log") == 2);
  CHECK_MESSAGE(slurp(d + "/ended.log").find("cannot take this command's schedule") != std::string::npos, slurp(d + "/ended.log"));
  CHECK(slurp(d + "/ended.log").find("phase 1 has ended") != std::string::npos);
  CHECK(run(concat(concat(common, ck), {"--reschedule"}), d + "/alone.log") == 2);
  CHECK(slurp(d + "/alone.log").find("flag '--reschedule' needs '--resume'") != std::string::npos);
}

TEST_CASE("a reduced sweep: --threads 2, separate --id processes (one killed) and xargs -P aggregate alike") {
  fs::remove_all(tmp + "/grid");
  fs::create_directories(tmp + "/grid");
  const std::string sweep = tmp + "/grid/reduced.sweep";
  write(sweep, R"(runs = 2
[adaptive-linear-dyna]
stochasticity = 0
alpha = 0.05, 0.1
buffer = 2000
[linear-dyna]
stochasticity = 0
alpha = 0.1
[sarsa-lambda]
stochasticity = 0
lambda = 0.5, 0.9
)");
  const std::vector<std::string> common{"mountaincar", "--sweep", sweep, "--steps-per-phase", "12000", "--eval-interval",
                                        "2000", "--eval-episodes", "3", "--quiet"};
  REQUIRE(run(concat(common, {"--out", tmp + "/grid/A", "--threads", "2"}), tmp + "/grid/A.log") == 0);
  // B: each id as its own process, in a shuffled order; id 1 killed after its first checkpoint.
  std::vector<int> ids{0, 1, 2, 3, 4, 5, 6, 7, 8, 9};
  loca::Rng rng(7);
  for (std::size_t i = ids.size(); i-- > 1;) std::swap(ids[i], ids[static_cast<std::size_t>(rng.integer(static_cast<int>(i + 1)))]);
  const std::string key1 = "adaptive-linear-dyna/p0/tilings5_tiles14_alpha0.05_epsilon0.5_beta0.01_buffer2000";
  for (int id : ids) {
    const auto args = concat(common, {"--out", tmp + "/grid/B", "--id", std::to_string(id), "--checkpoint-every", "1000"});
    if (id == 1) {
      run_and_kill(args, tmp + "/grid/B/" + key1 + "/run1.state", tmp + "/grid/B1.log");
      REQUIRE(run(concat(args, {"--resume"}), tmp + "/grid/B1r.log") == 0);
    } else {
      REQUIRE(run(args, tmp + "/grid/B" + std::to_string(id) + ".log") == 0);
    }
  }
  // C: the README's one-machine form, one process per id, two at a time.
  {
    std::string cmd = "seq 0 9 | xargs -P 2 -I{} '" + std::string(LOCA_DRIVER) + "'";
    for (const auto& a : concat(common, {"--out", tmp + "/grid/C", "--id", "{}"})) cmd += " '" + a + "'";
    REQUIRE(std::system((cmd + " > '" + tmp + "/grid/C.log' 2>&1").c_str()) == 0);
  }
  for (const char* out : {"A", "B", "C"})
    REQUIRE(run({"aggregate", tmp + "/grid/" + out, "--optimal-grid", "101"}, tmp + "/grid/agg" + out + ".txt") == 0);
  const std::string a = slurp(tmp + "/grid/aggA.txt"), b = slurp(tmp + "/grid/aggB.txt");
  CHECK(a == b);
  CHECK(a == slurp(tmp + "/grid/aggC.txt"));
  CHECK(a.find("aggregate: 10 runs of 5 settings") != std::string::npos);
  CHECK(a.find("adaptive-linear-dyna") != std::string::npos);
  std::size_t csvs = 0;
  for (const auto& e : fs::recursive_directory_iterator(tmp + "/grid/A"))
    if (e.path().extension() == ".csv") {
      const auto rel = fs::relative(e.path(), tmp + "/grid/A");
      CHECK(slurp(e.path().string()) == slurp((fs::path(tmp + "/grid/B") / rel).string()));
      CHECK(slurp(e.path().string()) == slurp((fs::path(tmp + "/grid/C") / rel).string()));
      ++csvs;
    }
  CHECK(csvs == 10);
}

TEST_CASE("a nonlinear Dyna Q sweep run records its value-network layout; an earlier build's record is refused") {
  fs::remove_all(tmp + "/deep");
  fs::create_directories(tmp + "/deep");
  const std::string sweep = tmp + "/deep/small.sweep";
  write(sweep, "runs = 1\n[nonlinear-dyna-q]\nlearning_buffer = 400\nplanning_buffer = 400\n");
  const std::vector<std::string> args{"mountaincar", "--sweep", sweep, "--steps-per-phase", "300", "--eval-interval", "300",
                                      "--eval-episodes", "1", "--quiet", "--out", tmp + "/deep/out"};
  REQUIRE(run(args, tmp + "/deep/first.log") == 0);
  const std::string record =
      tmp + "/deep/out/nonlinear-dyna-q/p0/alpha5e-06_beta5e-05_epsilon0.5_learning400_planning400_reward-emphasis/run0.json";
  REQUIRE(fs::exists(record));
  const std::string text = slurp(record);
  CHECK(text.find("\"init\": \"pytorch\", \"q_network\": \"per-action\", \"inputs\": \"normalised\"") != std::string::npos);
  const std::string layout = ", q-network per-action";
  const auto at = text.find("eval every 300 x 1" + layout + "\"");
  REQUIRE(at != std::string::npos);
  // A record of an earlier build (one shared value network, the default then; no layout in its
  // signature) is not taken for a per-action run.
  std::string earlier = text.substr(0, at) + text.substr(at).replace(text.substr(at).find(layout), layout.size(), "");
  write(record, driver::sealed_record(earlier.substr(0, earlier.rfind(",\n \"crc32\""))));
  CHECK(run(args, tmp + "/deep/again.log") == 1);  // the id fails; the record is kept
  const std::string log = slurp(tmp + "/deep/again.log");
  CHECK(log.find("was made with seed 1, region paper, phases 300 300, eval every 300 x 1, not seed 1, region paper, phases "
                 "300 300, eval every 300 x 1, q-network per-action; it was made by an earlier build, with the shared "
                 "value network") != std::string::npos);
}

TEST_CASE("hundreds of bad argument vectors and sweep files: a message and exit code 2 each") {
  fs::remove_all(tmp + "/fuzz");
  fs::create_directories(tmp + "/fuzz/out");
  const std::string good = "runs = 2\n[adaptive-linear-dyna]\nstochasticity = 0, 0.3\nalpha = 0.05, 0.1\nbuffer = 2000\n"
                           "[sarsa-lambda]\nlambda = 0.5\n";
  write(tmp + "/fuzz/good.sweep", good);
  // A completed result that no bad call may touch.
  const std::string keep = tmp + "/fuzz/out/keep.txt";
  write(keep, "precious");
  std::vector<std::vector<std::string>> cases;
  const std::vector<std::string> base{"mountaincar", "--sweep", tmp + "/fuzz/good.sweep", "--out", tmp + "/fuzz/out"};
  // 1. Bad values for every flag a sweep takes.
  const std::vector<std::pair<std::string, std::vector<std::string>>> flags{
      {"--id", {"-1", "abc", "10", "100", "3-1", "1-", "-3", "1-99", "1.5", "0x1", " 1", "99999999999999999999"}},
      {"--shard", {"0/2", "3/2", "1/0", "a/b", "1", "/2", "1/", "-1/2", "2/1", "1.5/2"}},
      {"--checkpoint-every", {"0", "-5", "x", "1e3", "99999999999999999999"}},
      {"--steps-per-phase", {"0", "-1", "ten", "2.5"}},
      {"--eval-interval", {"0", "-2", "q"}},
      {"--eval-episodes", {"0", "abc", "-3"}},
      {"--seed", {"-1", "1.5", "x", "18446744073709551616"}},
      {"--threads", {"-1", "5000", "two"}},
      {"--eval-region", {"middle", "PAPER", "0"}},
  };
  for (const auto& [flag, values] : flags)
    for (const auto& v : values) cases.push_back(concat(base, {flag, v}));
  // 2. Flags that do not go with --sweep, unknown flags, missing values, repeated flags.
  for (const char* f : {"--alpha", "--beta", "--epsilon", "--lambda", "--tilings", "--buffer", "--stochasticity", "--runs"})
    cases.push_back(concat(base, {f, "0.1"}));
  for (const char* f : {"--csv", "--json", "--svg", "--heatmaps"}) cases.push_back(concat(base, {f, tmp + "/fuzz/x"}));
  for (const char* f : {"--bogus", "--id", "--shard", "--out", "--sweep"}) cases.push_back(concat(base, {f}));
  cases.push_back(concat(base, {"--id", "1", "--id", "2"}));
  cases.push_back(concat(base, {"--id", "1", "--shard", "1/2"}));
  cases.push_back({"mountaincar", "--id", "3"});
  cases.push_back({"mountaincar", "--resume"});
  cases.push_back({"mountaincar", "--sweep", tmp + "/fuzz/good.sweep"});
  cases.push_back({"mountaincar", "--sweep", tmp + "/fuzz/missing.sweep", "--count"});
  cases.push_back({"mountaincar", "--sweep", tmp + "/fuzz/good.sweep", "--out", "/proc/loca-out"});
  cases.push_back({"mountaincar", "--sweep", tmp + "/fuzz/good.sweep", "--out", keep + "/below-a-file"});
  // 3. Generated bad sweep files: one corruption of the good file each.
  const std::vector<std::string> corruptions{
      "alpha = 0.05, 0.1, 0.05/0.1", "alpha = 0.05, zero", "alpha = 2", "alpha = ,", "alpha = ", "= 0.1", "alpha 0.1",
      "lambda = 0.5", "gamma = 0.9", "tilings/tiles = 5", "tilings/tiles = 7/14", "tilings = 4", "buffer = -1",
      "buffer = 1.5", "stochasticity = 1.1", "stochasticity = -0.1", "[adaptive-linear-dyna", "[linear-sarsa]",
      "[]", "runs = 0", "runs = 2.5", "trace = maybe", "epsilon = 0.5/0.6", "alpha/alpha = 0.1/0.2", "alpha = nan", "alpha = inf",
      "alpha = 1e-400x", "beta = 0", "epsilon = -1", std::string(5000, 'x'), std::string("alpha = 0.1\0x", 14),
      "\xff\xfe junk", "buffer = 0",
  };
  for (std::size_t i = 0; i < corruptions.size(); ++i) {
    // Replace line 4 (alpha) of the good file, or append to the sarsa block.
    for (int where = 0; where < 2; ++where) {
      std::istringstream is(good);
      std::string line, text;
      int n = 0;
      while (std::getline(is, line)) {
        ++n;
        text += (where == 0 && n == 4 ? corruptions[i] : line) + "\n";
      }
      if (where == 1) text += corruptions[i] + "\n";
      const std::string path = tmp + "/fuzz/bad" + std::to_string(i) + "_" + std::to_string(where) + ".sweep";
      write(path, text);
      cases.push_back({"mountaincar", "--sweep", path, "--count"});
    }
  }
  // 4. Randomly garbled copies of the good file (bytes replaced by punctuation and letters).
  loca::Rng rng(11);
  const std::string alphabet = "=,/[]#xz-.9 \n";
  for (int k = 0; k < 120; ++k) {
    std::string text = good;
    const int edits = 1 + rng.integer(4);
    for (int e = 0; e < edits; ++e)
      text[static_cast<std::size_t>(rng.integer(static_cast<int>(text.size())))] =
          alphabet[static_cast<std::size_t>(rng.integer(static_cast<int>(alphabet.size())))];
    // Keep only garbled files that the library itself refuses (some edits are harmless).
    std::istringstream is(text);
    bool refused = false;
    try {
      driver::parse_sweep(is, "garbled");
    } catch (const loca::Error&) {
      refused = true;
    }
    if (!refused) continue;
    const std::string path = tmp + "/fuzz/garbled" + std::to_string(k) + ".sweep";
    write(path, text);
    cases.push_back({"mountaincar", "--sweep", path, "--out", tmp + "/fuzz/out"});
  }
  // 5. aggregate on folders without results or with a corrupt record.
  fs::create_directories(tmp + "/fuzz/empty");
  fs::create_directories(tmp + "/fuzz/corrupt/m/p0/s");
  write(tmp + "/fuzz/corrupt/m/p0/s/run0.json", "{\"key\": \"k\", \"csv\": ");
  cases.push_back({"aggregate", tmp + "/fuzz/empty"});
  cases.push_back({"aggregate", tmp + "/fuzz/corrupt"});
  cases.push_back({"aggregate", tmp + "/fuzz/nonexistent"});
  cases.push_back({"aggregate"});
  cases.push_back({"aggregate", tmp + "/fuzz/empty", "--near-optimal", "2"});
  REQUIRE(cases.size() >= 200);
  int checked = 0;
  for (std::size_t i = 0; i < cases.size(); ++i) {
    std::string shown;
    for (const auto& a : cases[i]) shown += (a.size() > 60 ? a.substr(0, 60) + "..." : a) + " ";
    CAPTURE(shown);
    const std::string log = tmp + "/fuzz/case.log";
    const int code = run(cases[i], log, 60);
    const std::string out = slurp(log);
    CHECK(code == 2);
    CHECK(out.find("loca: ") != std::string::npos);
    ++checked;
  }
  MESSAGE(checked << " bad invocations checked");
  CHECK(slurp(keep) == "precious");
  // Nothing but the untouched file is in the output folder.
  std::size_t entries = 0;
  for (const auto& e : fs::directory_iterator(tmp + "/fuzz/out")) entries += e.path().filename() == "keep.txt" ? 0 : 1;
  CHECK(entries == 0);
}

TEST_CASE("a study killed part-way resumes from --checkpoint-dir to the identical learning curves") {
  fs::remove_all(tmp + "/study");
  fs::create_directories(tmp + "/study");
  const std::vector<std::string> common{"mountaincar", "--method", "adaptive-linear-dyna", "--stochasticity", "0.3",
                                        "--runs", "2", "--threads", "1", "--steps-per-phase", "40000", "--buffer", "3000",
                                        "--eval-interval", "4000", "--eval-episodes", "3", "--sarsa-baseline-steps", "0",
                                        "--optimal-grid", "51", "--quiet"};
  REQUIRE(run(concat(common, {"--csv", tmp + "/study/whole.csv", "--probes", tmp + "/study/whole_probes.csv",
                              "--probes-svg", tmp + "/study/whole_probes.svg"}),
              tmp + "/study/whole.log") == 0);
  const std::vector<std::string> ck{"--checkpoint-dir", tmp + "/study/states", "--checkpoint-every", "1500"};
  const std::string state0 = tmp + "/study/states/adaptive-linear-dyna_p0.3_A40000_B40000_run0.state";
  run_and_kill(concat(concat(common, ck), {"--csv", tmp + "/study/killed.csv"}), state0, tmp + "/study/killed.log");
  CHECK(!fs::exists(tmp + "/study/states/adaptive-linear-dyna_p0.3_A40000_B40000_run1.state"));  // run 1 had not started
  REQUIRE(run(concat(concat(common, ck), {"--resume", "--csv", tmp + "/study/resumed.csv", "--probes",
                                                  tmp + "/study/resumed_probes.csv"}),
              tmp + "/study/resumed.log") == 0);
  CHECK(slurp(tmp + "/study/resumed.csv") == slurp(tmp + "/study/whole.csv"));
  // The reward-model probes taken before the kill were kept beside the state.
  CHECK(slurp(tmp + "/study/resumed_probes.csv") == slurp(tmp + "/study/whole_probes.csv"));
  CHECK(slurp(tmp + "/study/whole_probes.csv").find("adaptive-linear-dyna,0,1,0,") != std::string::npos);
  CHECK(slurp(tmp + "/study/whole_probes.csv").find("adaptive-linear-dyna,1,2,80000,") != std::string::npos);
  CHECK(slurp(tmp + "/study/whole_probes.svg").find("adaptive-linear-dyna: T2") != std::string::npos);
  CHECK(slurp(tmp + "/study/whole.log").find("reward model at the states from which an action enters T1 / T2") !=
        std::string::npos);
  CHECK(slurp(tmp + "/study/whole.csv").size() > 400);
  // Both runs' complete states are kept; resumed again, nothing is trained and the curves are the same.
  CHECK(fs::exists(tmp + "/study/states/adaptive-linear-dyna_p0.3_A40000_B40000_run1.state"));
  REQUIRE(run(concat(concat(common, ck), {"--resume", "--csv", tmp + "/study/again.csv"}), tmp + "/study/again.log") == 0);
  CHECK(slurp(tmp + "/study/again.csv") == slurp(tmp + "/study/whole.csv"));
  // A state made with other settings is refused, naming what differs with both values.
  CHECK(run(concat(concat(common, ck), {"--resume", "--alpha", "0.1"}), tmp + "/study/other.log") == 2);
  CHECK_MESSAGE(slurp(tmp + "/study/other.log").find("alpha: the state's 0.05, this command's 0.1") != std::string::npos,
                slurp(tmp + "/study/other.log"));
  // The flags go together.
  CHECK(run(concat(common, {"--checkpoint-every", "1500"}), tmp + "/study/bad1.log") == 2);
  CHECK(slurp(tmp + "/study/bad1.log").find("'--checkpoint-every' needs '--checkpoint-dir DIR'") != std::string::npos);
  CHECK(run(concat(common, {"--checkpoint-dir", tmp + "/study/states"}), tmp + "/study/bad2.log") == 2);
  CHECK(slurp(tmp + "/study/bad2.log").find("'--checkpoint-dir' needs '--checkpoint-every N'") != std::string::npos);
  CHECK(run(concat(common, {"--probe-every", "-5"}), tmp + "/study/bad3.log") == 2);
  CHECK(slurp(tmp + "/study/bad3.log").find("--probe-every") != std::string::npos);
}

TEST_CASE("a study stopped by SIGTERM saves its runs' states and resumes to the identical curves") {
  const std::string d = tmp + "/stop";
  fs::remove_all(d);
  fs::create_directories(d);
  // PlaNet's two variants share phase 1: the keep run's phase-1 state appears when it is training
  // phase 2 (no periodic checkpoint falls inside the run), and the stop comes then.
  const auto study = [](const std::string& phases) {
    return std::vector<std::string>{"reacher", "--method", "planet", "--phase-steps", phases, "--eval-interval", "550",
                                    "--eval-episodes", "1", "--seed-episodes", "2", "--updates-per-episode", "100",
                                    "--horizon", "3", "--iterations", "2", "--candidates", "10", "--top", "2",
                                    "--oracle-episodes", "2", "--runs", "1", "--threads", "2", "--buffer", "both"};
  };
  const std::vector<std::string> common = study("5500,2000,2000");
  REQUIRE(run(concat(common, {"--quiet", "--csv", d + "/whole.csv"}), d + "/whole.log") == 0);
  const std::vector<std::string> ck{"--checkpoint-dir", d + "/ck", "--checkpoint-every", "1000000"};
  const pid_t pid = spawn(concat(concat(common, ck), {"--csv", d + "/stopped.csv"}), d + "/stopped.log");
  await_file(pid, d + "/ck/planet-keep_run0.phase1.state", d + "/stopped.log", 300);
  kill(pid, SIGTERM);
  const int code = wait_for(pid);
  const std::string log = slurp(d + "/stopped.log");
  REQUIRE_MESSAGE(code == 128 + SIGTERM, log);
  const std::size_t message = log.find("loca: stopped by SIGTERM; each run in training saved its state in its checkpoint "
                                       "folder, and the same command with --resume goes on from there");
  REQUIRE_MESSAGE(message != std::string::npos, log);
  // The progress line is ended before the message, and counts no stopped run as done.
  REQUIRE(message > 0);
  const std::string before = log.substr(0, message - 1);
  const std::string last_line = before.substr(before.find_last_of("\r\n") + 1);
  CHECK_MESSAGE(last_line.find("reacher planet: 0/2 runs, ") == 0, log);
  CHECK_MESSAGE(last_line.find(", 0/") == std::string::npos, log);  // the line of the stop, not the first one
  CHECK(!fs::exists(d + "/stopped.csv"));
  // The keep run saved its state in phase 2 (at its start or later), where no checkpoint was due.
  REQUIRE(run(concat(concat(common, ck), {"--report"}), d + "/report.log") == 0);
  std::istringstream report(slurp(d + "/report.log"));
  std::int64_t decisions = -1;
  for (std::string line; std::getline(report, line);)
    if (line.rfind("planet-keep ", 0) == 0) {
      std::istringstream words(line);
      std::string method;
      int r = -1;
      words >> method >> r >> decisions;
    }
  CHECK_MESSAGE((decisions >= 5500 && decisions < 9500), slurp(d + "/report.log"));
  // The same command with --resume ends with the uninterrupted study's curves.
  REQUIRE(run(concat(concat(common, ck), {"--resume", "--quiet", "--csv", d + "/resumed.csv"}), d + "/resumed.log") == 0);
  CHECK(slurp(d + "/resumed.csv") == slurp(d + "/whole.csv"));
  CHECK(slurp(d + "/whole.csv").size() > 300);
  // A sweep's run too (its job records a failing id and goes on; a stop is not a failure), saved
  // between its checkpoints: the state is rewritten after the first one (at 10,000 steps).
  const std::string sweep = d + "/one.sweep";
  write(sweep, "runs = 1\n[adaptive-linear-dyna]\nstochasticity = 0.3\nbuffer = 3000\n");
  const std::vector<std::string> sw{"mountaincar", "--sweep", sweep, "--steps-per-phase", "40000", "--eval-interval",
                                    "4000", "--eval-episodes", "3", "--checkpoint-every", "10000", "--quiet"};
  REQUIRE(run(concat(sw, {"--out", d + "/whole"}), d + "/sweep-whole.log") == 0);
  const std::string key = "adaptive-linear-dyna/p0.3/tilings5_tiles14_alpha0.05_epsilon1_beta0.01_buffer3000/run0";
  const std::string state = d + "/stopped/" + key + ".state";
  const pid_t id = spawn(concat(sw, {"--out", d + "/stopped"}), d + "/sweep-stopped.log");
  await_file(id, state, d + "/sweep-stopped.log", 300);
  const auto first = fs::last_write_time(state);
  kill(id, SIGTERM);
  CHECK_MESSAGE(wait_for(id) == 128 + SIGTERM, slurp(d + "/sweep-stopped.log"));
  CHECK(fs::last_write_time(state) > first);
  CHECK(!fs::exists(d + "/stopped/" + key + ".json"));
  REQUIRE(run(concat(sw, {"--out", d + "/stopped", "--resume"}), d + "/sweep-resumed.log") == 0);
  CHECK(slurp(d + "/stopped/" + key + ".csv") == slurp(d + "/whole/" + key + ".csv"));
  // Without checkpoints there is nothing to save: the signal acts as by default.
  const pid_t plain = spawn(study("55000,2000,2000"), d + "/plain.log");
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  kill(plain, SIGTERM);
  CHECK(wait_for(plain, 60) == -SIGTERM);
}

namespace {
std::vector<std::string> temporaries(const std::string& dir) {
  std::vector<std::string> out;
  for (const auto& e : fs::recursive_directory_iterator(dir))
    if (e.path().filename().string().find(".loca-tmp-") != std::string::npos) out.push_back(e.path().string());
  return out;
}
/// A process id that is no longer running: a child that has exited and been reaped.
pid_t dead_pid() {
  const pid_t pid = fork();
  if (pid == 0) _exit(0);
  int status = 0;
  waitpid(pid, &status, 0);
  return pid;
}
}  // namespace

TEST_CASE("outputs are written whole or not at all: a killed or failing run leaves the earlier files as they were") {
  const std::string dir = tmp + "/atomic";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string csv = dir + "/k.csv", json = dir + "/k.json", svg = dir + "/k.svg";
  const std::vector<std::string> quick{"gridworld", "--runs", "2", "--quiet", "--csv", csv, "--json", json, "--svg", svg};
  REQUIRE(run(quick, dir + "/first.log") == 0);
  const std::string before_csv = slurp(csv), before_json = slurp(json), before_svg = slurp(svg);
  REQUIRE(before_csv.size() > 65536);
  // 1. Killed while it trains (400 runs take seconds): the files of the first run stay.
  const pid_t pid = spawn({"gridworld", "--runs", "100", "--quiet", "--csv", csv, "--json", json, "--svg", svg}, dir + "/killed.log");
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  kill(pid, SIGKILL);
  CHECK(wait_for(pid) == -SIGKILL);
  CHECK(slurp(csv) == before_csv);
  CHECK(slurp(json) == before_json);
  CHECK(slurp(svg) == before_svg);
  // 2. A write that fails (files limited to 64 KiB; the CSV is larger): the error names the
  // file and the reason, the exit code is not 0, the earlier file is intact, no temporary is left.
  CHECK(wait_for(spawn({"gridworld", "--runs", "2", "--seed", "2", "--quiet", "--csv", csv}, dir + "/full.log", 65536)) != 0);
  CHECK(slurp(dir + "/full.log").find("cannot write '" + csv + "': File too large") != std::string::npos);
  CHECK(slurp(csv) == before_csv);
  CHECK(temporaries(dir).empty());
  // 3. A device that refuses every write.
  CHECK(run({"gridworld", "--runs", "1", "--quiet", "--csv", "/dev/full"}, dir + "/devfull.log") != 0);
  CHECK(slurp(dir + "/devfull.log").find("cannot write '/dev/full': No space left on device") != std::string::npos);
  // 4. A temporary file left by a killed writer is removed by the next run on that folder; one
  // of a live process (this test's) is not.
  const std::string stale = csv + ".loca-tmp-" + std::to_string(dead_pid()) + "-1";
  const std::string live = csv + ".loca-tmp-" + std::to_string(getpid()) + "-1";
  write(stale, "half a file");
  write(live, "being written");
  REQUIRE(run(quick, dir + "/again.log") == 0);
  CHECK(!fs::exists(stale));
  CHECK(fs::exists(live));
  CHECK(slurp(csv) == before_csv);  // the same command writes the same file
}

TEST_CASE("a sweep never stops at one bad id: a corrupt state is named, the other ids finish, the exit code says so") {
  const std::string dir = tmp + "/badstate";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string sweep = dir + "/three.sweep";
  write(sweep, "runs = 3\n[sarsa-lambda]\nstochasticity = 0\n");
  const std::vector<std::string> common{"mountaincar", "--sweep", sweep, "--steps-per-phase", "20000", "--eval-interval",
                                        "5000", "--eval-episodes", "2", "--checkpoint-every", "2000", "--quiet",
                                        "--out", dir + "/out"};
  const std::string stem = dir + "/out/sarsa-lambda/p0/tilings10_tiles10_alpha0.1_epsilon0.1_lambda0.5_dutch/run0";
  run_and_kill(concat(common, {"--id", "0"}), stem + ".state", dir + "/killed.log");
  fs::resize_file(stem + ".state", 1000);
  CHECK(run(concat(common, {"--resume"}), dir + "/resumed.log") == 1);
  const std::string log = slurp(dir + "/resumed.log");
  CHECK(log.find("2 ran, 0 already complete, 0 held by another process, 1 failed") != std::string::npos);
  CHECK(log.find("id 0: the state file '" + stem + ".state' cannot be resumed") != std::string::npos);
  CHECK(fs::exists(stem.substr(0, stem.size() - 1) + "1.json"));
  CHECK(fs::exists(stem.substr(0, stem.size() - 1) + "2.json"));
  CHECK(!fs::exists(stem + ".json"));
  CHECK(temporaries(dir).empty());
}

TEST_CASE("one process per sweep run: a run another live process holds is left to it") {
  const std::string dir = tmp + "/lock";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string sweep = dir + "/two.sweep";
  write(sweep, "runs = 2\n[sarsa-lambda]\nstochasticity = 0\n");
  const std::vector<std::string> args{"mountaincar", "--sweep", sweep, "--steps-per-phase", "5000", "--eval-interval", "5000",
                                      "--eval-episodes", "2", "--quiet", "--out", dir + "/out"};
  const std::string folder = dir + "/out/sarsa-lambda/p0/tilings10_tiles10_alpha0.1_epsilon0.1_lambda0.5_dutch";
  fs::create_directories(folder);
  driver::files::RunLock held;  // as another sweep process running run 1 would hold it
  REQUIRE(held.try_lock(folder + "/run1.lock"));
  CHECK(run(args, dir + "/first.log") == 3);  // not done: run 1 is the other process's
  CHECK(slurp(dir + "/first.log").find("1 ran, 0 already complete, 1 held by another process, 0 failed") != std::string::npos);
  CHECK(slurp(dir + "/first.log").find("1 of the selected ids are held by another live process") != std::string::npos);
  CHECK(fs::exists(folder + "/run0.json"));
  CHECK(!fs::exists(folder + "/run1.json"));
  held.release();  // as when that process ends, or dies
  REQUIRE(run(args, dir + "/second.log") == 0);
  CHECK(slurp(dir + "/second.log").find("1 ran, 1 already complete, 0 held by another process, 0 failed") != std::string::npos);
  CHECK(!fs::exists(folder + "/run1.lock"));
}

TEST_CASE("two sweeps with other settings on one folder: every result belongs to one of them and matches its own run") {
  const std::string dir = tmp + "/concurrent";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string sweep = dir + "/grid.sweep";
  write(sweep, "runs = 2\n[adaptive-linear-dyna]\nstochasticity = 0\nalpha = 0.05, 0.1\nbuffer = 2000\n");
  const auto args = [&](const std::string& episodes, const std::string& out) {
    return std::vector<std::string>{"mountaincar", "--sweep", sweep, "--steps-per-phase", "15000", "--eval-interval", "3000",
                                    "--eval-episodes", episodes, "--quiet", "--threads", "1", "--out", out};
  };
  // Each alone, for reference.
  REQUIRE(run(args("3", dir + "/alone3"), dir + "/alone3.log") == 0);
  REQUIRE(run(args("4", dir + "/alone4"), dir + "/alone4.log") == 0);
  // Both at once on one folder.
  const pid_t a = spawn(args("3", dir + "/shared"), dir + "/a.log"), b = spawn(args("4", dir + "/shared"), dir + "/b.log");
  const int ra = wait_for(a), rb = wait_for(b);
  CHECK((ra == 0 || ra == 1 || ra == 3));
  CHECK((rb == 0 || rb == 1 || rb == 3));
  CHECK((ra != 0 || rb != 0));  // at most one of them finds every id its own
  std::size_t records = 0, of_three = 0;
  for (const auto& e : fs::recursive_directory_iterator(dir + "/shared")) {
    if (e.path().extension() != ".json") continue;
    ++records;
    const std::string text = slurp(e.path().string());
    const bool three = text.find("eval every 3000 x 3\"") != std::string::npos;
    const bool four = text.find("eval every 3000 x 4\"") != std::string::npos;
    CHECK(three != four);
    of_three += three ? 1 : 0;
    const auto rel = fs::relative(e.path(), dir + "/shared");
    const std::string reference = (fs::path(dir) / (three ? "alone3" : "alone4") / rel).string();
    CHECK(slurp(e.path().string()).substr(0, 200) == slurp(reference).substr(0, 200));
    auto csv = e.path();
    csv.replace_extension(".csv");
    CHECK(slurp(csv.string()) == slurp(fs::path(reference).replace_extension(".csv").string()));
  }
  CHECK(records == 4);
  // Exit 0 means that every selected id holds that command's own results.
  if (ra == 0) CHECK(of_three == 4);
  if (rb == 0) CHECK(of_three == 0);
  CHECK(temporaries(dir).empty());
  // Whatever one process found made by the other is reported as failed, never overwritten.
  const std::string logs = slurp(dir + "/a.log") + slurp(dir + "/b.log");
  if (ra == 1 || rb == 1) CHECK(logs.find("it is kept: give another --out or the flags it was made with") != std::string::npos);
}

TEST_CASE("aggregate with missing runs: exit 1, the settings and runs it lacks named, no empty file written") {
  const std::string dir = tmp + "/missing";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string sweep = dir + "/two.sweep";
  write(sweep, "runs = 2\n[sarsa-lambda]\nstochasticity = 0\n");
  REQUIRE(run({"mountaincar", "--sweep", sweep, "--steps-per-phase", "2000", "--eval-interval", "1000", "--eval-episodes", "2",
               "--quiet", "--out", dir + "/out", "--id", "0"},
              dir + "/sweep.log") == 0);
  // An output that is a folder is refused before any record is read.
  CHECK(run({"aggregate", dir + "/out", "--csv", dir}, dir + "/folder.log") == 2);
  CHECK(slurp(dir + "/folder.log").find("flag '--csv': '" + dir + "' is a folder, not a file") != std::string::npos);
  CHECK(run({"aggregate", dir + "/out", "--optimal-grid", "101", "--csv", dir + "/best.csv", "--svg", dir + "/best.svg"},
            dir + "/agg.log") == 1);
  const std::string log = slurp(dir + "/agg.log");
  CHECK_MESSAGE(log.find("1 of 2 runs (missing: run 1)") != std::string::npos, log);
  CHECK(log.find("no setting could be selected") != std::string::npos);
  CHECK(!fs::exists(dir + "/best.csv"));
  CHECK(!fs::exists(dir + "/best.svg"));
  // With --allow-missing the run there is selects.
  CHECK(run({"aggregate", dir + "/out", "--optimal-grid", "101", "--csv", dir + "/best.csv", "--allow-missing"}, dir + "/allow.log") == 0);
  CHECK(slurp(dir + "/best.csv").find("sarsa-lambda,0,2,4000,") != std::string::npos);
}
