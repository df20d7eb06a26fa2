// `loca reacher --method planet|dreamerv2`: usage errors name the flag (exit 2); a short study
// writes its files, both variants and the heatmaps; the same seed gives the same CSV on 1 or 2
// threads; a killed run resumes to the same curves; variants that agree but for the replay share
// phase 1 through the checkpoint folder, to the same curves, and a keep run's phase-1 state takes
// a longer phase 1 (--reschedule); a diverging run names the run, the step and the term and
// leaves its checkpoint intact; `--report` reads saved states and writes nothing; the paper
// configurations run end to end; `--sweep` runs the study's runs id by id, and `loca aggregate`
// selects among them.
#include <doctest/doctest.h>

#include <algorithm>
#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <sys/wait.h>
#include <vector>

#ifndef LOCA_DRIVER
#error "LOCA_DRIVER (the path of the loca executable) must be defined by the build"
#endif

namespace {
struct Outcome {
  int code;
  std::string output;
};
Outcome run(const std::string& args) {
  const std::string cmd = std::string("'") + LOCA_DRIVER + "' " + args + " 2>&1";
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
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}
// A tiny study: phase 1 holds 2 random episodes and 100 planned decisions; the planner and the
// updates are tiny so that the whole protocol runs in seconds.
std::string tiny_with(int updates) {
  return "reacher --method planet --phase-steps 1100,300,300 --eval-interval 550 --eval-episodes 1"
         " --seed-episodes 2 --updates-per-episode " + std::to_string(updates) +
         " --horizon 3 --iterations 2 --candidates 10 --top 2 --oracle-episodes 2 --quiet";
}
const std::string tiny = tiny_with(2) + " --runs 1";
}  // namespace

TEST_CASE("reacher planet: usage errors exit with code 2 and name the flag") {
  struct Case {
    const char* args;
    const char* message;
  };
  const Case cases[] = {
      {"reacher --method dreamer", "'--method' must be one of planet|dreamerv2, got 'dreamer'"},
      {"reacher --method dreamerv2 --candidates 10", "flag '--candidates' is PlaNet's: it cannot be used with --method dreamerv2"},
      {"reacher --method dreamerv2 --sweep paper", "flag '--sweep' needs '--out DIR'"},
      {"reacher --method dreamerv2 --sweep paper --actor-entropy 0.1 --count",
       "flag '--actor-entropy' cannot be used with --sweep: the sweep sets actor_entropy"},
      {"reacher --method dreamerv2 --sweep paper --discount 0.9 --count", "flag '--discount' cannot be used with --sweep"},
      {"reacher --method dreamerv2 --sweep paper --discount 2 --count", "flag '--discount' cannot be used with --sweep"},
      {"reacher --method dreamerv2 --sweep paper --list --id 320", "id 320 is out of range (the sweep has ids 0 to 319)"},
      {"reacher --method planet --discount 0.9", "flag '--discount' is DreamerV2's"},
      {"reacher --method dreamerv2 --discount 2", "flag '--discount': DreamerV2Params: discount must lie in [0, 1], got 2"},
      {"reacher --method dreamerv2 --actor-entropy -1", "flag '--actor-entropy': DreamerV2Params: actor_entropy must lie in"},
      {"reacher --method dreamerv2 --horizon 1", "flag '--horizon': DreamerV2Params: horizon must lie in [2, 10000], got 1"},
      {"reacher --method dreamerv2 --phase3-steps 0", "'--phase3-steps' needs an integer in"},
      {"reacher --method planet --sweep paper --phase3-steps 10 --count", "flag '--phase3-steps' cannot be used with --sweep"},
      {"reacher --config cpu", "flag '--method' is required"},
      {"reacher --method planet --config gpu", "'--config' must be one of cpu|paper|pixels, got 'gpu'"},
      {"reacher --method planet --buffer sometimes", "'--buffer' must be one of keep|reset|both, got 'sometimes'"},
      {"reacher --method planet --kl-scale -1", "flag '--kl-scale': PlaNetParams: kl_scale must lie in [0, 1000], got -1"},
      {"reacher --method planet --lr 0", "flag '--lr': PlaNetParams: learning_rate must lie in (0, 1e+06], got 0"},
      {"reacher --method planet --horizon 0", "flag '--horizon': CemParams: horizon must lie in [1, 1000], got 0"},
      {"reacher --method planet --candidates 10 --top 20", "flag '--top': CemParams: top must lie in [1, 10], got 20"},
      {"reacher --method planet --candidates 10", "flag '--candidates': CemParams: top must lie in [1, 10], got 15"},
      {"reacher --method planet --iterations x", "'--iterations'"},
      {"reacher --method planet --phase-steps 10,20", "'--phase-steps' needs three numbers"},
      {"reacher --method planet --steps-per-phase 5 --phase-steps 1,2,3", "cannot be combined"},
      {"reacher --method planet --resume", "'--resume' needs '--checkpoint-dir DIR'"},
      {"reacher --method planet --runs 0", "'--runs' needs an integer in [1, 100000], got '0'"},
      {"reacher --method planet --out x", "flag '--out' needs --sweep"},
      {"reacher --method planet --sweep paper --lr 0.1 --count", "flag '--lr' cannot be used with --sweep"},
      {"reacher --method planet --sweep paper --buffer keep --count", "flag '--buffer' cannot be used with --sweep: each block"},
      {"reacher --method planet --sweep paper --runs 2 --count", "flag '--runs' cannot be used with --sweep: a sweep's runs per setting"},
      {"reacher --method planet --sweep paper --csv c.csv --count", "flag '--csv' cannot be used with --sweep: a sweep writes each run's curve"},
      {"reacher --method planet --sweep paper --oracle-episodes 3 --count", "flag '--oracle-episodes' cannot be used with --sweep: the oracle"},
      {"reacher --method planet --warm-start maybe", "flag '--warm-start' must be one of true|false, got 'maybe'"},
      {"reacher --method planet --exploration-noise 11", "flag '--exploration-noise': PlaNetParams: exploration_noise must lie in [0, 10], got 11"},
      {"reacher --method dreamerv2 --kl-balance 2", "flag '--kl-balance': DreamerV2Params: kl_balance must lie in [0, 1], got 2"},
      {"reacher --method planet --sweep paper", "flag '--sweep' needs '--out DIR'"},
      {"reacher --method planet --sweep paper --list --id 120", "id 120 is out of range (the sweep has ids 0 to 119)"},
      {"reacher --method planet --sweep /nonexistent --count", "flag '--sweep': cannot read '/nonexistent'"},
      {"reacher --method planet --behaviour b", "flag '--behaviour' is DreamerV2's: it cannot be used with --method planet"},
      {"reacher --method dreamerv2 --sweep paper --behaviour b --count", "flag '--behaviour' cannot be used with --sweep"},
      {"reacher --method dreamerv2 --add-oracle-episodes 3", "flag '--add-oracle-episodes' needs '--extend N'"},
      {"reacher --method planet --extend 10 --add-oracle-episodes 3", "flag '--add-oracle-episodes' is DreamerV2's"},
      {"reacher --method dreamerv2 --extend 0", "flag '--extend' needs an integer"},
      {"reacher --method dreamerv2 --extend 10 --heatmaps h", "flag '--heatmaps' cannot be used with --extend"},
      {"reacher --method dreamerv2 --extend-actor-entropy 1e-3", "flag '--extend-actor-entropy' needs '--extend N'"},
      {"reacher --method dreamerv2 --extend 10 --extend-actor-entropy -1", "flag '--extend-actor-entropy' needs a number in [0, 100]"},
      {"reacher --method planet --extend 10 --extend-actor-entropy 1e-3", "flag '--extend-actor-entropy' is DreamerV2's"},
      {"reacher --method dreamerv2 --sweep paper --extend 10 --count", "flag '--extend' cannot be used with --sweep"},
  };
  for (const auto& c : cases) {
    CAPTURE(c.args);
    const auto r = run(c.args);
    CHECK(r.code == 2);
    CHECK_MESSAGE(r.output.find(c.message) != std::string::npos, r.output);
  }
  const auto help = run("reacher --method planet --help");
  CHECK(help.code == 0);
  for (const char* f : {"--config", "--buffer", "--kl-scale", "--horizon", "--heatmaps", "--resume"}) CHECK(help.output.find(f) != std::string::npos);
  CHECK(run("reacher --help").output.find("--method planet") != std::string::npos);
}

TEST_CASE("reacher planet: a short study writes both variants, its files and one heatmap per variant and phase") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const auto r = run(tiny + " --csv '" + dir + "/p.csv' --json '" + dir + "/p.json' --svg '" + dir + "/p.svg' --heatmaps '" +
                     dir + "/heat'");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("planet-keep") != std::string::npos);
  CHECK(r.output.find("planet-reset") != std::string::npos);
  CHECK(r.output.find("oracle return") != std::string::npos);
  const std::string json = slurp(dir + "/p.json");
  CHECK(json.find("\"planet-keep\": {\"runs\": 1") != std::string::npos);
  CHECK(json.find("\"planet-reset\": {\"runs\": 1") != std::string::npos);
  CHECK(json.find("\"fraction_of_optimal\"") != std::string::npos);
  // Both variants' settings at the CPU configuration (KL scale 1: see planet_cpu_params), once.
  CHECK(json.find("\"kl_scale\": 1, \"learning_rate\": 0.001, \"adam_epsilon\": 1e-04") != std::string::npos);
  CHECK(json.find("\"variants\"") == std::string::npos);
  CHECK(r.output.find("  kl_scale 1, learning_rate 0.001, adam_epsilon 1e-04, grad_clip 1000") != std::string::npos);
  const std::string csv = slurp(dir + "/p.csv");
  CHECK(csv.rfind("method,run,phase,step,return", 0) == 0);
  CHECK(csv.find("planet-reset,0,3,1700,") != std::string::npos);
  CHECK(slurp(dir + "/p.svg").find("average undiscounted return") != std::string::npos);  // the reacher's discount is 1
  for (const char* v : {"keep", "reset"})
    for (int ph = 1; ph <= 3; ++ph) {
      const std::string f = dir + "/heat/planet-" + v + "_phase" + std::to_string(ph);
      CAPTURE(f);
      CHECK(slurp(f + ".svg").find("predicted reward per physics step") != std::string::npos);
      CHECK(slurp(f + ".csv").rfind("finger_x,finger_y,predicted_reward\n", 0) == 0);
    }
  // The paper's reward-model figure: five maps, phase 1 (the reset's), then each variant's 2 and 3.
  const std::string figure = slurp(dir + "/heat/planet_reward_model.svg");
  std::size_t at = 0;
  for (const char* title : {"end of phase 1, planet-reset", "end of phase 2, planet-keep", "end of phase 3, planet-keep",
                            "end of phase 2, planet-reset", "end of phase 3, planet-reset"}) {
    CAPTURE(title);
    const std::size_t next = figure.find(title, at);
    REQUIRE(next != std::string::npos);
    at = next;
  }
}

TEST_CASE("reacher planet: resuming a study under other hyperparameters is refused, naming the state") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet-refuse";
  std::filesystem::remove_all(dir);
  const std::string ck = " --buffer keep --checkpoint-every 500 --checkpoint-dir '" + dir + "/ck'";
  REQUIRE(run(tiny + ck).code == 0);
  const std::pair<const char*, const char*> others[] = {{" --kl-scale 3", "kl_scale: the state's 1, this command's 3"},
                                                         {" --lr 1e-4", "learning_rate: the state's 0.001, this command's 1e-04"},
                                                         {" --batch 8", "batch: the state's 16, this command's 8"},
                                                         {" --action-repeat 2", "action_repeat: the state's 4, this command's 2"}};
  for (const auto& flag_and_reason : others) {
    const auto& [other, why] = flag_and_reason;
    CAPTURE(flag_and_reason.first);  // a binding cannot be captured by clang 14
    const auto r = run(tiny + ck + other + " --resume");
    CHECK(r.code == 2);
    CHECK_MESSAGE(r.output.find("planet-keep_run0.state") != std::string::npos, r.output);
    CHECK_MESSAGE(r.output.find(why) != std::string::npos, r.output);
  }
  CHECK(run(tiny + ck + " --resume").code == 0);
}

TEST_CASE("reacher planet: the same seed gives the same curves on 1 and 2 threads, and from a kept state") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet-same";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  REQUIRE(run(tiny_with(2) + " --runs 2 --threads 1 --csv '" + dir + "/t1.csv'").code == 0);
  REQUIRE(run(tiny_with(2) + " --runs 2 --threads 2 --csv '" + dir + "/t2.csv'").code == 0);
  CHECK(slurp(dir + "/t1.csv") == slurp(dir + "/t2.csv"));
  // The complete run's state is kept: resuming reuses it and prints the same curves (resuming
  // from a state saved mid-run is tests/test_planet.cpp's).
  REQUIRE(run(tiny + " --buffer keep --checkpoint-every 600 --checkpoint-dir '" + dir + "/ck' --csv '" + dir + "/a.csv'").code == 0);
  REQUIRE(std::filesystem::exists(dir + "/ck/planet-keep_run0.state"));
  REQUIRE(run(tiny + " --buffer keep --checkpoint-every 600 --checkpoint-dir '" + dir + "/ck' --resume --csv '" + dir +
              "/b.csv'").code == 0);
  CHECK(slurp(dir + "/a.csv") == slurp(dir + "/b.csv"));
}

TEST_CASE("reacher planet: variants that agree but for the replay share phase 1 in the checkpoint folder, to the same curves") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet-share";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string study = tiny_with(2) + " --runs 2";
  const auto ck = [&](const std::string& name) {
    std::filesystem::create_directories(dir + "/" + name);
    return " --checkpoint-every 10000 --checkpoint-dir '" + dir + "/" + name + "'";
  };
  const std::string shared_line = "planet-reset runs 0, 1 went on from planet-keep's state at the end of phase 1";
  // Without a checkpoint folder each variant trains its own phase 1: the reference.
  const auto apart = run(study + " --csv '" + dir + "/apart.csv' --json '" + dir + "/apart.json' --heatmaps '" + dir + "/heat-apart'");
  REQUIRE(apart.code == 0);
  CHECK(apart.output.find("went on from") == std::string::npos);
  const std::string reference = slurp(dir + "/apart.csv");
  // Both variants in one process, on 1, 2 and 4 threads (4: every reset run starts at once and
  // waits for its keep run's phase 1).
  for (const char* threads : {" --threads 1", " --threads 2", " --threads 4"}) {
    CAPTURE(threads);
    const std::string name = std::string("both") + threads[sizeof(" --threads ") - 1];
    const auto r = run(study + threads + ck(name) + " --csv '" + dir + "/" + name + ".csv' --json '" + dir + "/" + name +
                       ".json' --heatmaps '" + dir + "/heat-" + name + "'");
    REQUIRE_MESSAGE(r.code == 0, r.output);
    CHECK_MESSAGE(r.output.find(shared_line) != std::string::npos, r.output);
    CHECK(slurp(dir + "/" + name + ".csv") == reference);
    CHECK(std::filesystem::exists(dir + "/" + name + "/planet-keep_run1.phase1.state"));
    std::string a = slurp(dir + "/apart.json"), b = slurp(dir + "/" + name + ".json");  // the same but for the seconds
    const auto no_seconds = [](std::string j) {
      std::string out;
      std::istringstream in(j);
      for (std::string line; std::getline(in, line);)
        if (line.find("\"seconds\"") == std::string::npos) out += line + "\n";
      return out;
    };
    CHECK(no_seconds(a) == no_seconds(b));  // the phase ends' means and verdicts
    for (const char* v : {"keep", "reset"})
      for (int ph = 1; ph <= 3; ++ph) {
        const std::string f = std::string("/planet-") + v + "_phase" + std::to_string(ph) + ".csv";
        CAPTURE(f);
        REQUIRE(!slurp(dir + "/heat-apart" + f).empty());
        CHECK(slurp(dir + "/heat-" + name + f) == slurp(dir + "/heat-apart" + f));
      }
  }
  // The keep variant in one process, the reset in a later one: from the file, with --resume only.
  const auto keep = run(study + " --buffer keep" + ck("apart-processes"));
  REQUIRE(keep.code == 0);
  CHECK(keep.output.find("went on from") == std::string::npos);
  const auto fresh = run(study + " --buffer reset" + ck("apart-processes") + " --csv '" + dir + "/fresh.csv'");
  REQUIRE(fresh.code == 0);
  CHECK(fresh.output.find("went on from") == std::string::npos);  // a study started afresh reads no earlier file
  for (const char* f : {"planet-reset_run0.state", "planet-reset_run1.state"})
    std::filesystem::remove(dir + "/apart-processes/" + f);
  const auto reset = run(study + " --buffer reset" + ck("apart-processes") + " --resume --csv '" + dir + "/reset.csv'");
  REQUIRE(reset.code == 0);
  CHECK_MESSAGE(reset.output.find(shared_line) != std::string::npos, reset.output);
  const auto rows_of = [](const std::string& csv, const std::string& method) {
    std::string out;
    std::istringstream in(csv);
    for (std::string line; std::getline(in, line);)
      if (line.rfind(method, 0) == 0) out += line + "\n";
    return out;
  };
  REQUIRE(!rows_of(reference, "planet-reset,").empty());
  CHECK(rows_of(slurp(dir + "/reset.csv"), "planet-reset,") == rows_of(reference, "planet-reset,"));
  CHECK(rows_of(slurp(dir + "/fresh.csv"), "planet-reset,") == rows_of(reference, "planet-reset,"));
  // A keep run resumed past phase 1 whose phase-1 state is gone: its reset run trains phase 1
  // itself (run 1's reset run has its own state, complete).
  std::filesystem::remove(dir + "/both1/planet-keep_run0.phase1.state");
  std::filesystem::remove(dir + "/both1/planet-reset_run0.state");
  const auto alone = run(study + ck("both1") + " --resume --csv '" + dir + "/alone.csv'");
  REQUIRE(alone.code == 0);
  CHECK_MESSAGE(alone.output.find("went on from") == std::string::npos, alone.output);
  CHECK(slurp(dir + "/alone.csv") == reference);
  // In one command that resumes: a reset run whose state is gone goes on from the phase-1 file.
  std::filesystem::remove(dir + "/both2/planet-reset_run0.state");
  std::filesystem::remove(dir + "/both2/planet-reset_run0.state.probes");
  const auto again = run(study + ck("both2") + " --resume --csv '" + dir + "/again.csv'");
  REQUIRE(again.code == 0);
  CHECK_MESSAGE(again.output.find("planet-reset run 0 went on from planet-keep's state") != std::string::npos, again.output);
  CHECK(slurp(dir + "/again.csv") == reference);
  // A phase-1 file saved under other settings is passed over: the reset run trains phase 1.
  REQUIRE(run(study + " --buffer keep --lr 3e-4" + ck("stale")).code == 0);
  REQUIRE(std::filesystem::exists(dir + "/stale/planet-keep_run0.phase1.state"));
  const auto stale = run(study + " --buffer reset --resume" + ck("stale") + " --csv '" + dir + "/stale.csv'");
  REQUIRE_MESSAGE(stale.code == 0, stale.output);
  CHECK(stale.output.find("went on from") == std::string::npos);
  CHECK_MESSAGE(stale.output.find("planet-reset run 0: the phase-1 state '" + dir + "/stale/planet-keep_run0.phase1.state' was "
                                  "saved under other settings (learning_rate: the state's 3e-04, this command's 0.001), so it "
                                  "trained its own phase 1") != std::string::npos,
                stale.output);
  CHECK(rows_of(slurp(dir + "/stale.csv"), "planet-reset,") == rows_of(reference, "planet-reset,"));
  // A keep run that fails in phase 1 stops the study, and the reset runs waiting for it, with its
  // error (on 1 thread the reset runs never start).
  for (const char* threads : {" --threads 1", " --threads 4"}) {
    CAPTURE(threads);
    const auto failed = run(tiny_with(30) + " --runs 2 --lr 1000000" + threads + ck(std::string("fail") + threads[11]));
    CHECK(failed.code == 1);
    CHECK_MESSAGE(failed.output.find("planet-keep run ") != std::string::npos, failed.output);
    CHECK(failed.output.find("PlaNet: non-finite") != std::string::npos);
  }
  // Variants with settings of their own (DreamerV2's) share nothing.
  const auto dreamer = run("reacher --method dreamerv2 --phase-steps 1100,300,300 --eval-interval 550 --eval-episodes 1"
                           " --seed-episodes 2 --oracle-episodes 2 --quiet --runs 1" + ck("dreamer"));
  REQUIRE(dreamer.code == 0);
  CHECK(dreamer.output.find("went on from") == std::string::npos);
  CHECK(!std::filesystem::exists(dir + "/dreamer/dreamerv2-keep_run0.phase1.state"));
  CHECK(std::filesystem::exists(dir + "/dreamer/dreamerv2-reset_run0.state"));
}

TEST_CASE("reacher planet: a keep run's phase-1 state takes a longer phase 1 with --reschedule, to that schedule's curves") {
  // Phase 1 of 1000 decisions (2 episodes of 500) ends on an evaluation (every 500); the keep
  // run's state saved there, copied over its final state, goes on under a phase 1 of 1500.
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet-reopen";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const auto study = [](const char* phases, const char* interval) {
    return std::string("reacher --method planet --phase-steps ") + phases + " --eval-interval " + interval +
           " --eval-episodes 1 --seed-episodes 2 --updates-per-episode 2 --horizon 3 --iterations 2 --candidates 10"
           " --top 2 --oracle-episodes 2 --quiet --runs 1";
  };
  const std::string ck = " --checkpoint-every 10000 --checkpoint-dir '" + dir + "/ck'";
  const auto whole =
      run(study("1500,300,300", "500") + " --checkpoint-every 10000 --checkpoint-dir '" + dir + "/ck-whole' --csv '" + dir + "/whole.csv'");
  REQUIRE_MESSAGE(whole.code == 0, whole.output);
  REQUIRE(run(study("1000,300,300", "500") + " --buffer keep" + ck).code == 0);
  std::filesystem::copy_file(dir + "/ck/planet-keep_run0.phase1.state", dir + "/ck/planet-keep_run0.state",
                             std::filesystem::copy_options::overwrite_existing);
  const auto refused = run(study("1500,300,300", "500") + ck + " --resume");
  CHECK(refused.code == 2);
  CHECK_MESSAGE(refused.output.find("add --reschedule") != std::string::npos, refused.output);
  CHECK(!std::filesystem::exists(dir + "/ck/planet-reset_run0.state"));  // its reset run stopped too
  const auto longer = run(study("1500,300,300", "500") + ck + " --resume --reschedule --csv '" + dir + "/longer.csv'");
  REQUIRE_MESSAGE(longer.code == 0, longer.output);
  CHECK_MESSAGE(longer.output.find("planet-reset run 0 went on from planet-keep's state at the end of phase 1") != std::string::npos,
                longer.output);
  REQUIRE(slurp(dir + "/whole.csv").find("planet-keep,0,1,1500,") != std::string::npos);
  CHECK(slurp(dir + "/longer.csv") == slurp(dir + "/whole.csv"));  // both variants
  // The final states, and the reward probes kept with them (one at each phase end of the longer
  // schedule, none at step 1000), are the longer run's.
  for (const std::string f : {"planet-keep_run0.state", "planet-keep_run0.state.probes", "planet-reset_run0.state",
                              "planet-reset_run0.state.probes", "planet-keep_run0.phase1.state"}) {
    CAPTURE(f);
    REQUIRE(std::filesystem::exists(dir + "/ck-whole/" + f));
    CHECK(slurp(dir + "/ck/" + f) == slurp(dir + "/ck-whole/" + f));
  }
  // Phase 1 of 1000 with evaluations every 300: its end was no evaluation of the longer run's.
  const std::string ck2 = " --checkpoint-every 10000 --checkpoint-dir '" + dir + "/ck2'";
  REQUIRE(run(study("1000,300,300", "300") + " --buffer keep" + ck2).code == 0);
  std::filesystem::copy_file(dir + "/ck2/planet-keep_run0.phase1.state", dir + "/ck2/planet-keep_run0.state",
                             std::filesystem::copy_options::overwrite_existing);
  const auto between = run(study("1500,300,300", "300") + " --buffer keep" + ck2 + " --resume --reschedule");
  CHECK(between.code == 2);
  CHECK_MESSAGE(between.output.find("cannot take this command's schedule: loca::Experiment::reschedule: phase 1 ended at step "
                                    "1000; it can be lengthened only where its end fell on an evaluation (every 300 steps)") !=
                    std::string::npos,
                between.output);
}

TEST_CASE("reacher planet: a diverging run names the run, the step and the term, and keeps its checkpoint") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet-diverge";
  std::filesystem::remove_all(dir);
  const auto r = run(tiny_with(30) + " --runs 1 --buffer keep --lr 1000000 --checkpoint-every 800 --checkpoint-dir '" + dir +
                     "'");
  CHECK(r.code == 1);
  CHECK_MESSAGE(r.output.find("planet-keep run 0, training step ") != std::string::npos, r.output);
  CHECK(r.output.find("PlaNet: non-finite") != std::string::npos);
  CHECK(r.output.find("at world-model update") != std::string::npos);
  CHECK(std::filesystem::file_size(dir + "/planet-keep_run0.state") > 1000);  // the state of decision 800
}

TEST_CASE("reacher planet: the paper configuration (64 x 64 pixels, PlaNet's networks) runs end to end") {
  // The paper's networks and observations; a tiny planner, batch and schedule keep it short.
  const auto r = run("reacher --method planet --config paper --buffer reset --runs 1 --phase-steps 1100,300,300"
                     " --eval-interval 1100 --eval-episodes 1 --seed-episodes 2 --updates-per-episode 1 --batch 2 --length 4"
                     " --horizon 3 --iterations 1 --candidates 10 --top 2 --oracle-episodes 2 --quiet");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("paper configuration (64x64 pixel observations)") != std::string::npos);
  CHECK(r.output.find("planet-reset") != std::string::npos);
}

TEST_CASE("reacher planet: the pixel configuration (64 x 64 pixels, the CPU's parameters, a longer phase 1) runs end to end") {
  const std::string json = std::string(LOCA_TEST_TMPDIR) + "/planet-pixels.json", dir = std::string(LOCA_TEST_TMPDIR) + "/planet-pixels";
  std::filesystem::remove_all(dir);
  const auto r = run("reacher --method planet --config pixels --buffer keep --runs 1 --phase-steps 1100,300,300"
                     " --eval-interval 1100 --eval-episodes 1 --seed-episodes 2 --updates-per-episode 1 --batch 2 --length 4"
                     " --iterations 1 --candidates 10 --top 2 --oracle-episodes 2 --quiet --json '" + json + "'" + " --checkpoint-dir '" + dir +
                     "' --checkpoint-every 100000");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("PlaNet, pixels configuration (64x64 pixel observations)") != std::string::npos);
  CHECK_MESSAGE(r.output.find("action_repeat 4, horizon 15") != std::string::npos, r.output);  // the CPU's, not the paper's 2, 50
  std::ifstream f(json);
  const std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  CHECK(text.find("\"config\": \"pixels\"") != std::string::npos);
  CHECK(text.find("\"observations\": \"pixels\"") != std::string::npos);
  // The state holds the pixel networks (4.2 MB at depth 8, with Adam's moments) and its frames (about 430)
  // as FrameDiffs, a few hundred bytes each: whole, they would add 5.3 MB.
  const auto planet_state = std::filesystem::file_size(dir + "/planet-keep_run0.state");
  CHECK(planet_state > 4000000);
  CHECK(planet_state < 5000000);
  // Without --phase-steps the schedule is planet_pixel_schedule's, which the saved state's is not.
  const auto other = run("reacher --method planet --config pixels --buffer keep --runs 1 --eval-interval 1100 --eval-episodes 1"
                         " --seed-episodes 2 --updates-per-episode 1 --batch 2 --length 4 --iterations 1 --candidates 10 --top 2"
                         " --oracle-episodes 2 --quiet --report --checkpoint-dir '" + dir + "'");
  CHECK(other.code == 2);
  CHECK_MESSAGE(other.output.find("schedule: the state's A1100_B300_B300, this command's A350000_B295000_B295000") != std::string::npos,
                other.output);
}

TEST_CASE("reacher planet --sweep: the paper's grid, ids that are the study's runs, records, refusals and aggregate") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/planet-sweep";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  // Appendix B's grid: 4 KL scales x 3 step sizes x 2 variants x 5 runs.
  CHECK(run("reacher --method planet --sweep paper --count").output == "120\n");
  CHECK(run("reacher --method planet --sweep paper --list --id 59-60").output ==
        "59 planet-keep/kl_scale10_learning_rate0.001 run 4\n60 planet-reset/kl_scale0_learning_rate1e-04 run 0\n");
  {
    std::ofstream f(dir + "/grid.txt");
    f << "runs = 2\n[planet-keep]\nlearning_rate = 1e-3, 1e-2\n[planet-reset]\nlearning_rate = 1e-3\n";
  }
  auto r = run("mountaincar --sweep '" + dir + "/grid.txt' --count");
  CHECK(r.code == 2);
  CHECK_MESSAGE(r.output.find("sweeps ReacherLoCA methods: run it with 'loca reacher --method planet --sweep'") != std::string::npos,
                r.output);
  const std::string flags = " --phase-steps 1100,300,300 --eval-interval 550 --eval-episodes 1 --seed-episodes 2"
                            " --updates-per-episode 2 --horizon 3 --iterations 2 --candidates 10 --top 2 --quiet";
  const std::string sweep = "reacher --method planet --sweep '" + dir + "/grid.txt'" + flags;
  r = run(sweep + " --out '" + dir + "/a' --threads 2");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("6 of 6 ids selected; 6 ran") != std::string::npos);
  // Id by id, in another order, in separate processes: the same files.
  for (const char* id : {"5", "0-2", "3-4"}) REQUIRE(run(sweep + " --out '" + dir + "/b' --id " + id).code == 0);
  const auto curve = [&](const std::string& out, const std::string& key, int run_index) {
    return slurp(dir + "/" + out + "/" + key + "/run" + std::to_string(run_index) + ".csv");
  };
  // The keep variant's KL scale is its own default (1 at the CPU configuration).
  const std::string keep = "planet-keep/kl_scale1_learning_rate0.001", fast = "planet-keep/kl_scale1_learning_rate0.01",
                    reset = "planet-reset/kl_scale1_learning_rate0.001";
  for (const auto& key : {keep, fast, reset})
    for (int k = 0; k < 2; ++k) {
      CAPTURE(key);
      CHECK(!curve("a", key, k).empty());
      CHECK(curve("a", key, k) == curve("b", key, k));
    }
  CHECK(curve("a", keep, 0) != curve("a", fast, 0));  // the swept step size is applied
  // Run r of a setting is run r of the study with the same flags.
  REQUIRE(run("reacher --method planet --runs 2 --oracle-episodes 2 --csv '" + dir + "/study.csv'" + flags).code == 0);
  const std::string study = slurp(dir + "/study.csv");
  const auto header = std::string("method,run,phase,step,return,top_terminal_fraction\n");
  CHECK(study == header + curve("a", keep, 0).substr(header.size()) + curve("a", keep, 1).substr(header.size()) +
                     curve("a", reset, 0).substr(header.size()) + curve("a", reset, 1).substr(header.size()));
  // A complete id is not run again; another configuration on the same folder is refused.
  r = run(sweep + " --out '" + dir + "/a'");
  CHECK(r.output.find("0 ran, 6 already complete") != std::string::npos);
  r = run(sweep + " --out '" + dir + "/a' --length 8 --id 0");
  CHECK(r.code == 1);
  CHECK_MESSAGE(r.output.find("run0.json' was made with seed 1") != std::string::npos, r.output);
  CHECK(r.output.find("batch 16, length 32, updates_per_episode 2") < r.output.find(", not seed 1"));
  CHECK(r.output.find(", not seed 1") < r.output.find("batch 16, length 8, updates_per_episode 2"));
  // The selection: per variant, among the settings, against the reacher oracle.
  r = run("aggregate '" + dir + "/a' --json '" + dir + "/agg.json'");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("aggregate: 6 runs of 3 settings") != std::string::npos);
  CHECK(r.output.find("planet-keep            -     2 ") != std::string::npos);
  CHECK(r.output.find("planet-reset           -     1 ") != std::string::npos);
  const std::string agg = slurp(dir + "/agg.json");
  CHECK(agg.find("\"setting\": \"" + reset + "\"") != std::string::npos);
}

namespace {
// A tiny DreamerV2 study: 2 random episodes, then one update of 4 x 8 sequences every 10 decisions.
std::string tiny_dreamer(const std::string& extra) {
  return "reacher --method dreamerv2 --phase-steps 1100,300,300 --eval-interval 550 --eval-episodes 1 --seed-episodes 2"
         " --batch 4 --length 8 --horizon 3 --train-every 10 --pretrain 5 --oracle-episodes 2 --quiet " + extra;
}
}  // namespace

TEST_CASE("reacher dreamerv2: a short study writes both variants, its files and the heatmaps; 1 and 2 threads agree") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const auto r = run(tiny_dreamer("--runs 2 --threads 2 --csv '" + dir + "/d.csv' --json '" + dir + "/d.json' --svg '" + dir +
                                  "/d.svg' --heatmaps '" + dir + "/heat'"));
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("ReacherLoCA, DreamerV2, cpu configuration") != std::string::npos);
  const std::string json = slurp(dir + "/d.json");
  CHECK(json.find("\"dreamerv2-keep\": {\"runs\": 2") != std::string::npos);
  CHECK(json.find("\"dreamerv2-reset\": {\"runs\": 2") != std::string::npos);
  CHECK(json.find("\"variants\": {\"dreamerv2-keep\": {\"kl_scale\": 1, \"actor_entropy\": 3e-04}, "
                  "\"dreamerv2-reset\": {\"kl_scale\": 0.1, \"actor_entropy\": 1e-04}}") != std::string::npos);
  CHECK(json.find("\"discount\": 0.99") != std::string::npos);
  const std::string csv = slurp(dir + "/d.csv");
  CHECK(csv.find("dreamerv2-reset,1,3,1700,") != std::string::npos);
  // Each variant runs with its own setting: the kept buffer's runs are those of its setting given
  // explicitly, and not those of the reset's.
  const auto rows = [](const std::string& text, const std::string& method) {
    std::string out;
    std::size_t at = 0;
    while ((at = text.find("\n" + method + ",", at)) != std::string::npos) {
      const std::size_t end = text.find('\n', at + 1);
      out += text.substr(at, end - at);
      at = end;
    }
    return out;
  };
  REQUIRE(run(tiny_dreamer("--runs 2 --buffer keep --kl-scale 1 --actor-entropy 3e-4 --csv '" + dir + "/k.csv'")).code == 0);
  REQUIRE(run(tiny_dreamer("--runs 2 --buffer keep --kl-scale 0.1 --actor-entropy 1e-4 --csv '" + dir + "/r.csv'")).code == 0);
  CHECK(!rows(csv, "dreamerv2-keep").empty());
  CHECK(rows(slurp(dir + "/k.csv"), "dreamerv2-keep") == rows(csv, "dreamerv2-keep"));
  CHECK(rows(slurp(dir + "/r.csv"), "dreamerv2-keep") != rows(csv, "dreamerv2-keep"));
  for (const char* v : {"keep", "reset"})
    for (int ph = 1; ph <= 3; ++ph) {
      const std::string f = dir + "/heat/dreamerv2-" + v + "_phase" + std::to_string(ph) + ".svg";
      CAPTURE(f);
      CHECK(slurp(f).find("predicted reward per physics step") != std::string::npos);
    }
  REQUIRE(run(tiny_dreamer("--runs 2 --threads 1 --csv '" + dir + "/t1.csv'")).code == 0);
  CHECK(slurp(dir + "/t1.csv") == csv);
  // --behaviour: a probe per run, in a file and in the printout.
  const auto probed = run(tiny_dreamer("--runs 1 --buffer reset --behaviour '" + dir + "/beh'"));
  REQUIRE_MESSAGE(probed.code == 0, probed.output);
  CHECK_MESSAGE(probed.output.find("behaviour at the end, task B, 100 evaluation starts") != std::string::npos, probed.output);
  CHECK(probed.output.find("\ndreamerv2-reset     0 ") != std::string::npos);
  CHECK(slurp(dir + "/beh/dreamerv2-reset_run0_behaviour.csv").rfind("starts,actor_return,oracle_return,", 0) == 0);
  // --phase3-steps lengthens phase 3 alone (Figure B.3).
  REQUIRE(run(tiny_dreamer("--runs 1 --buffer keep --phase3-steps 600 --csv '" + dir + "/long.csv'")).code == 0);
  const std::string longer = slurp(dir + "/long.csv");
  CHECK(longer.find("dreamerv2-keep,0,3,2000,") != std::string::npos);
  CHECK(longer.find(",3,2050,") == std::string::npos);
}

TEST_CASE("reacher dreamerv2: a kept state resumes to the same curves; under other hyperparameters it is refused") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer-resume";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string ck = " --runs 1 --buffer keep --checkpoint-every 600 --checkpoint-dir '" + dir + "/ck'";
  REQUIRE(run(tiny_dreamer(ck + " --csv '" + dir + "/a.csv'")).code == 0);
  REQUIRE(std::filesystem::exists(dir + "/ck/dreamerv2-keep_run0.state"));
  REQUIRE(run(tiny_dreamer(ck + " --resume --csv '" + dir + "/b.csv'")).code == 0);
  CHECK(slurp(dir + "/a.csv") == slurp(dir + "/b.csv"));
  const auto r = run(tiny_dreamer(ck + " --resume --discount 0.9"));
  CHECK(r.code == 2);
  CHECK_MESSAGE(r.output.find("dreamerv2-keep_run0.state") != std::string::npos, r.output);
  // The refusal names the parameter that differs, with both values.
  CHECK_MESSAGE(r.output.find("discount: the state's 0.99, this command's 0.9") != std::string::npos, r.output);
}

TEST_CASE("reacher dreamerv2 --extend: finished runs go on from their kept states, which stay as they were") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer-extend";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string ck = " --runs 1 --buffer keep --checkpoint-every 600 --checkpoint-dir '" + dir + "/ck' --resume";
  REQUIRE(run(tiny_dreamer(ck)).code == 0);
  const std::string state = slurp(dir + "/ck/dreamerv2-keep_run0.state");
  REQUIRE(!state.empty());
  const auto plain = run(tiny_dreamer(ck + " --extend 600 --csv '" + dir + "/e.csv'"));
  REQUIRE_MESSAGE(plain.code == 0, plain.output);
  const auto oracle = run(tiny_dreamer(ck + " --extend 600 --add-oracle-episodes 2 --csv '" + dir + "/o.csv' --json '" + dir + "/o.json'"));
  REQUIRE_MESSAGE(oracle.code == 0, oracle.output);
  CHECK(slurp(dir + "/ck/dreamerv2-keep_run0.state") == state);
  const std::string e = slurp(dir + "/e.csv"), o = slurp(dir + "/o.csv");
  // Phase 3 (task B) goes on from decision 1700 to 2300, evaluated at 2200 and at its new end.
  for (const std::string* csv : {&e, &o}) {
    CHECK(csv->find("\ndreamerv2-keep,0,3,1700,") != std::string::npos);
    CHECK(csv->find("\ndreamerv2-keep,0,3,2200,") != std::string::npos);
    CHECK(csv->find("\ndreamerv2-keep,0,3,2300,") != std::string::npos);
  }
  CHECK(e.substr(0, e.find("\ndreamerv2-keep,0,3,2200,")) == o.substr(0, o.find("\ndreamerv2-keep,0,3,2200,")));
  CHECK(e.substr(e.find("\ndreamerv2-keep,0,3,2200,")) != o.substr(o.find("\ndreamerv2-keep,0,3,2200,")));  // learned from them
  CHECK(slurp(dir + "/o.json").find("\"added_oracle_episodes\": 2") != std::string::npos);
  // Another entropy weight for the extension alone: the same curve to the old end, another after.
  REQUIRE(run(tiny_dreamer(ck + " --extend 600 --extend-actor-entropy 0.5 --csv '" + dir + "/h.csv'")).code == 0);
  const std::string h = slurp(dir + "/h.csv");
  CHECK(e.substr(0, e.find("\ndreamerv2-keep,0,3,2200,")) == h.substr(0, h.find("\ndreamerv2-keep,0,3,2200,")));
  CHECK(e.substr(e.find("\ndreamerv2-keep,0,3,2200,")) != h.substr(h.find("\ndreamerv2-keep,0,3,2200,")));
}

TEST_CASE("reacher dreamerv2 --report: where each run stands, from its saved state alone, writing nothing but its curves") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer-report";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  // Evaluations every 100 decisions: 12 in phase 1, so that the window of the last 5 matters.
  const std::string study = "reacher --method dreamerv2 --phase-steps 1100,300,300 --eval-interval 100 --eval-episodes 1"
                            " --seed-episodes 2 --batch 4 --length 8 --horizon 3 --train-every 10 --pretrain 5 --oracle-episodes 2"
                            " --quiet --buffer keep --checkpoint-dir '" + dir + "/ck'";
  const auto full = run(study + " --runs 1 --checkpoint-every 600 --csv '" + dir + "/d.csv' --json '" + dir + "/d.json'");
  REQUIRE_MESSAGE(full.code == 0, full.output);
  const std::string state = slurp(dir + "/ck/dreamerv2-keep_run0.state");
  // The same study with 2 runs: run 1 has no state; no --checkpoint-every is needed.
  const auto rep = run(study + " --runs 2 --report --csv '" + dir + "/r.csv' --json '" + dir + "/r.json' --report-csv '" + dir +
                       "/so-far.csv'");
  REQUIRE_MESSAGE(rep.code == 0, rep.output);
  CHECK(slurp(dir + "/so-far.csv") == slurp(dir + "/d.csv"));  // the curves so far (run 1 has none)
  CHECK(!std::filesystem::exists(dir + "/r.csv"));
  CHECK(!std::filesystem::exists(dir + "/r.json"));
  CHECK(!std::filesystem::exists(dir + "/ck/dreamerv2-keep_run1.state"));  // nothing trained
  CHECK(slurp(dir + "/ck/dreamerv2-keep_run0.state") == state);
  // The expected row: per phase, the last 5 evaluations of the CSV over the JSON's oracle.
  const std::string json = slurp(dir + "/d.json");
  const auto block = json.find("\"optimal\": {\"A\": ");
  REQUIRE(block != std::string::npos);
  const double a = std::stod(json.substr(block + 17)), b = std::stod(json.substr(json.find("\"B\": ", block) + 5));
  const double optimal[3] = {a, b, b};
  std::vector<double> returns[3];
  std::istringstream csv(slurp(dir + "/d.csv"));
  std::string line;
  std::getline(csv, line);
  while (std::getline(csv, line)) {
    std::istringstream cells(line);
    std::string method, run_, phase, step, ret;
    std::getline(cells, method, ',');
    std::getline(cells, run_, ',');
    std::getline(cells, phase, ',');
    std::getline(cells, step, ',');
    std::getline(cells, ret, ',');
    returns[std::stoi(phase) - 1].push_back(std::stod(ret));
  }
  REQUIRE(returns[0].size() == 12);
  char row[200];
  int at = std::snprintf(row, sizeof row, "%-16s %4d %10d %10d", "dreamerv2-keep", 0, 1700, 1700);
  for (int ph = 0; ph < 3; ++ph) {
    const auto& r = returns[ph];
    const std::size_t n = std::min<std::size_t>(r.size(), 5);
    double sum = 0;
    for (std::size_t k = r.size() - n; k < r.size(); ++k) sum += r[k];
    at += std::snprintf(row + at, sizeof row - static_cast<std::size_t>(at), " %9.3f", sum / static_cast<double>(n) / optimal[ph]);
  }
  CHECK_MESSAGE(rep.output.find(std::string(row) + "\n") != std::string::npos, rep.output, "\nexpected: ", row);
  CHECK(rep.output.find("dreamerv2-keep      1  not started (no saved state)\n") != std::string::npos);
  // The reward-model probes of every phase end, saved with the state: the finished study's line.
  const auto probe_line = full.output.find("  dreamerv2-keep run 0:  end of phase 1: T1 ");
  REQUIRE_MESSAGE(probe_line != std::string::npos, full.output);
  const std::string probes = full.output.substr(probe_line, full.output.find('\n', probe_line) + 1 - probe_line);
  CHECK(probes.find("end of phase 3: T1 ") != std::string::npos);
  CHECK_MESSAGE(rep.output.find(probes) != std::string::npos, rep.output, "\nexpected: ", probes);
  // A run stopped at its checkpoint of decision 500 (it diverged after it): phases 2 and 3 not reached.
  const std::string diverging = "--runs 1 --buffer keep --lr 1000000 --checkpoint-dir '" + dir + "/ck2'";
  REQUIRE(run(tiny_dreamer(diverging + " --checkpoint-every 500")).code == 1);
  const auto part = run(tiny_dreamer(diverging + " --report --report-csv '" + dir + "/part.csv'"));
  REQUIRE_MESSAGE(part.code == 0, part.output);
  CHECK_MESSAGE(part.output.find("dreamerv2-keep      0        500       1700") != std::string::npos, part.output);
  CHECK(part.output.find("         -         -\n") != std::string::npos);
  CHECK(part.output.find("end of phase") == std::string::npos);  // no phase has ended: no probes
  {  // the evaluations up to the saved state's decision 500
    std::istringstream rows(slurp(dir + "/part.csv"));
    std::string row;
    REQUIRE(std::getline(rows, row));
    CHECK(row.rfind("method,run,phase,step,return", 0) == 0);
    long last = -1;
    int n = 0;
    while (std::getline(rows, row)) {
      CAPTURE(row);
      REQUIRE(row.rfind("dreamerv2-keep,0,1,", 0) == 0);
      const long step = std::stol(row.substr(19));
      CHECK(step > last);
      CHECK(step <= 500);
      last = step;
      ++n;
    }
    CHECK(n >= 1);  // before training (evaluations every 550 decisions)
  }
  // Refusals.
  const auto missing = run(tiny_dreamer("--report --checkpoint-dir '" + dir + "/nope' --heatmaps '" + dir + "/heat'"));
  CHECK(missing.code == 2);
  CHECK(missing.output.find("flag '--checkpoint-dir': no folder") != std::string::npos);
  CHECK(!std::filesystem::exists(dir + "/nope"));
  CHECK(!std::filesystem::exists(dir + "/heat"));
  const auto alone = run(tiny_dreamer("--report-csv '" + dir + "/x.csv'"));
  CHECK(alone.code == 2);
  CHECK(alone.output.find("flag '--report-csv' needs '--report'") != std::string::npos);
  CHECK(!std::filesystem::exists(dir + "/x.csv"));
  const auto no_dir = run(tiny_dreamer("--report"));
  CHECK(no_dir.code == 2);
  CHECK(no_dir.output.find("flag '--report' needs '--checkpoint-dir DIR'") != std::string::npos);
  const auto ext = run(tiny_dreamer("--report --extend 100 " + diverging.substr(diverging.find("--checkpoint-dir"))));
  CHECK(ext.code == 2);
  CHECK(ext.output.find("flag '--extend' cannot be used with --report") != std::string::npos);
  const auto sweep = run("reacher --method dreamerv2 --report --sweep paper --count");
  CHECK(sweep.code == 2);
  CHECK(sweep.output.find("flag '--report' cannot be used with --sweep") != std::string::npos);
}

TEST_CASE("reacher dreamerv2: a diverging run names the run, the step and the term, and keeps its checkpoint") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer-diverge";
  std::filesystem::remove_all(dir);
  const auto r = run(tiny_dreamer("--runs 1 --buffer keep --lr 1000000 --checkpoint-every 500 --checkpoint-dir '" + dir + "'"));
  CHECK(r.code == 1);
  CHECK_MESSAGE(r.output.find("dreamerv2-keep run 0, training step ") != std::string::npos, r.output);
  CHECK(r.output.find("DreamerV2: non-finite") != std::string::npos);
  CHECK(r.output.find("at update") != std::string::npos);
  CHECK(std::filesystem::file_size(dir + "/dreamerv2-keep_run0.state") > 1000);  // the state of decision 500
}

TEST_CASE("reacher dreamerv2: the paper configuration (64 x 64 pixels, DreamerV2's networks) runs end to end") {
  const auto r = run("reacher --method dreamerv2 --config paper --buffer reset --runs 1 --phase-steps 1100,300,300"
                     " --eval-interval 1100 --eval-episodes 1 --seed-episodes 2 --batch 2 --length 4 --horizon 2"
                     " --train-every 100 --pretrain 1 --oracle-episodes 2 --quiet");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("DreamerV2, paper configuration (64x64 pixel observations)") != std::string::npos);
  CHECK(r.output.find("dreamerv2-reset") != std::string::npos);
}

TEST_CASE("reacher dreamerv2: the pixel configuration (64 x 64 pixels, the CPU's parameters and schedule) runs end to end") {
  const std::string json = std::string(LOCA_TEST_TMPDIR) + "/dreamer-pixels.json", dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer-pixels";
  std::filesystem::remove_all(dir);
  const auto r = run("reacher --method dreamerv2 --config pixels --buffer reset --runs 1 --phase-steps 1100,300,300"
                     " --eval-interval 1100 --eval-episodes 1 --seed-episodes 2 --batch 2 --horizon 2"
                     " --train-every 100 --pretrain 1 --oracle-episodes 2 --quiet --json '" + json + "'" + " --checkpoint-dir '" + dir +
                     "' --checkpoint-every 100000");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("DreamerV2, pixels configuration (64x64 pixel observations)") != std::string::npos);
  CHECK_MESSAGE(r.output.find("batch 2, length 16") != std::string::npos, r.output);  // the CPU's length, not the paper's 50
  std::ifstream f(json);
  const std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  CHECK(text.find("\"config\": \"pixels\"") != std::string::npos);
  CHECK(text.find("\"observations\": \"pixels\"") != std::string::npos);
  // The state holds the pixel networks (4.9 MB with the actor, the critic and Adam's moments) and
  // the refill's frames (about 300) as FrameDiffs: whole, they would add 3.7 MB.
  const auto dreamer_state = std::filesystem::file_size(dir + "/dreamerv2-reset_run0.state");
  CHECK(dreamer_state > 4000000);
  CHECK(dreamer_state < 6000000);
  // Without --phase-steps the pixel configuration's schedule is dreamerv2_pixel_schedule: the
  // saved state's is another, and the report says which.
  const auto other = run("reacher --method dreamerv2 --config pixels --buffer reset --runs 1 --eval-interval 1100"
                         " --eval-episodes 1 --seed-episodes 2 --batch 2 --horizon 2 --train-every 100 --pretrain 1"
                         " --oracle-episodes 2 --quiet --report --checkpoint-dir '" + dir + "'");
  CHECK(other.code == 2);
  CHECK_MESSAGE(other.output.find("schedule: the state's A1100_B300_B300, this command's A250000_B125000_B250000") !=
                    std::string::npos,
                other.output);
}

TEST_CASE("reacher dreamerv2 --sweep: the paper's grid, every swept parameter applied, ids that are the study's runs, aggregate") {
  const std::string dir = std::string(LOCA_TEST_TMPDIR) + "/dreamer-sweep";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  // Appendix B's grid: 4 KL scales x 4 entropy weights x 2 discounts x 2 variants x 5 runs.
  CHECK(run("reacher --method dreamerv2 --sweep paper --count").output == "320\n");
  CHECK(run("reacher --method dreamerv2 --sweep paper --list --id 159-160").output ==
        "159 dreamerv2-keep/kl_scale3_actor_entropy0.001_discount0.999 run 4\n"
        "160 dreamerv2-reset/kl_scale0.1_actor_entropy1e-05_discount0.99 run 0\n");
  {
    std::ofstream f(dir + "/grid.txt");
    // The keep block's first setting is the variant's own (1, 3e-4, 0.99), the reset block's the
    // reset's (0.1, and its defaults 1e-4, 0.99).
    f << "runs = 2\n[dreamerv2-keep]\nkl_scale/actor_entropy/discount = 1/3e-4/0.99, 3/3e-4/0.99, 1/0.1/0.99, 1/3e-4/0.5\n"
         "[dreamerv2-reset]\nkl_scale = 0.1\n";
    std::ofstream g(dir + "/mixed.txt");
    g << "[dreamerv2-keep]\nkl_scale = 1\n[planet-reset]\nkl_scale = 1\n";
    std::ofstream h(dir + "/planet.txt");
    h << "[planet-keep]\nkl_scale = 1\n";
  }
  auto r = run("reacher --method dreamerv2 --sweep '" + dir + "/mixed.txt' --count");
  CHECK(r.code == 2);
  CHECK_MESSAGE(r.output.find("mixed.txt:3: [planet-reset] and [dreamerv2-keep] are methods of different agents") !=
                    std::string::npos,
                r.output);
  r = run("reacher --method dreamerv2 --sweep '" + dir + "/planet.txt' --count");
  CHECK(r.code == 2);
  CHECK_MESSAGE(r.output.find("sweeps planet-keep: run it with 'loca reacher --method planet --sweep'") != std::string::npos,
                r.output);
  r = run("reacher --method planet --sweep '" + dir + "/grid.txt' --count");
  CHECK(r.code == 2);
  CHECK(r.output.find("run it with 'loca reacher --method dreamerv2 --sweep'") != std::string::npos);
  r = run("mountaincar --sweep '" + dir + "/grid.txt' --count");
  CHECK(r.code == 2);
  CHECK(r.output.find("sweeps ReacherLoCA methods: run it with 'loca reacher --method dreamerv2 --sweep'") != std::string::npos);
  const std::string flags = " --phase-steps 1100,300,300 --eval-interval 550 --eval-episodes 1 --seed-episodes 2"
                            " --batch 4 --length 8 --horizon 3 --train-every 2 --pretrain 20 --quiet";  // enough updates to tell the settings apart
  const std::string sweep = "reacher --method dreamerv2 --sweep '" + dir + "/grid.txt'" + flags;
  r = run(sweep + " --out '" + dir + "/a' --threads 2");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("10 of 10 ids selected; 10 ran") != std::string::npos);
  for (const char* id : {"9", "0-4", "5-8"}) REQUIRE(run(sweep + " --out '" + dir + "/b' --id " + id).code == 0);
  const auto curve = [&](const std::string& out, const std::string& key, int run_index) {
    return slurp(dir + "/" + out + "/dreamerv2-" + key + "/run" + std::to_string(run_index) + ".csv");
  };
  const std::string base = "keep/kl_scale1_actor_entropy3e-04_discount0.99", reset = "reset/kl_scale0.1_actor_entropy1e-04_discount0.99";
  const std::string others[] = {"keep/kl_scale3_actor_entropy3e-04_discount0.99", "keep/kl_scale1_actor_entropy0.1_discount0.99",
                                "keep/kl_scale1_actor_entropy3e-04_discount0.5"};
  for (const auto& key : {base, reset, others[0], others[1], others[2]})
    for (int k = 0; k < 2; ++k) {
      CAPTURE(key);
      CHECK(!curve("a", key, k).empty());
      CHECK(curve("a", key, k) == curve("b", key, k));
    }
  for (const auto& key : others) {  // each swept parameter is applied
    CAPTURE(key);
    CHECK(curve("a", key, 0) != curve("a", base, 0));
  }
  // Run r of a setting is run r of the study with the same flags.
  REQUIRE(run("reacher --method dreamerv2 --runs 2 --oracle-episodes 2 --csv '" + dir + "/study.csv'" + flags).code == 0);
  const auto header = std::string("method,run,phase,step,return,top_terminal_fraction\n");
  CHECK(slurp(dir + "/study.csv") == header + curve("a", base, 0).substr(header.size()) + curve("a", base, 1).substr(header.size()) +
                                         curve("a", reset, 0).substr(header.size()) + curve("a", reset, 1).substr(header.size()));
  // A swept value is the study's flag of that name: each setting's run 0 is the study's run 0 under its flag.
  const std::pair<const char*, std::string> flag_of[] = {
      {"--kl-scale 3", others[0]}, {"--actor-entropy 0.1", others[1]}, {"--discount 0.5", others[2]}};
  for (const auto& fk : flag_of) {
    const std::string flag = fk.first, key = fk.second;  // not a structured binding: CAPTURE captures it
    CAPTURE(flag);
    REQUIRE(run("reacher --method dreamerv2 --buffer keep --runs 1 --oracle-episodes 2 --csv '" + dir + "/one.csv' " + flag +
                flags).code == 0);
    CHECK(slurp(dir + "/one.csv") == curve("a", key, 0));
  }
  // --list names the folders a run writes, under the run options: what a block does not set is
  // its variant's own (KL scale 1 without the reset, 0.1 with it).
  {
    std::ofstream f(dir + "/entropy.txt");
    f << "runs = 1\n[dreamerv2-keep]\nactor_entropy = 1e-3\n[dreamerv2-reset]\nactor_entropy = 1e-3\n";
  }
  CHECK(run("reacher --method dreamerv2 --config paper --sweep '" + dir + "/entropy.txt' --list").output ==
        "0 dreamerv2-keep/kl_scale1_actor_entropy0.001_discount0.99 run 0\n"
        "1 dreamerv2-reset/kl_scale0.1_actor_entropy0.001_discount0.99 run 0\n");
  // The record names every fixed hyperparameter; another one on the same folder is refused.
  const std::string record = slurp(dir + "/a/dreamerv2-" + base + "/run0.json");
  CHECK(record.find("\"settings\": {\"kl_scale\": 1, \"actor_entropy\": 3e-04, \"discount\": 0.99, \"config\": \"cpu\", "
                    "\"model_learning_rate\": 3e-04") != std::string::npos);
  r = run(sweep + " --out '" + dir + "/a' --lr 0.001 --id 0");
  CHECK(r.code == 1);
  CHECK_MESSAGE(r.output.find("run0.json' was made with seed 1") != std::string::npos, r.output);
  CHECK(r.output.find("model_learning_rate 3e-04") < r.output.find(", not seed 1"));
  CHECK(r.output.find(", not seed 1") < r.output.find("model_learning_rate 0.001"));
  // The selection: per variant, among the settings, against the reacher oracle.
  r = run("aggregate '" + dir + "/a' --json '" + dir + "/agg.json'");
  REQUIRE_MESSAGE(r.code == 0, r.output);
  CHECK(r.output.find("aggregate: 10 runs of 5 settings") != std::string::npos);
  CHECK(r.output.find("dreamerv2-keep         -     4 ") != std::string::npos);
  CHECK(r.output.find("dreamerv2-reset        -     1 ") != std::string::npos);
  CHECK(slurp(dir + "/agg.json").find("\"setting\": \"dreamerv2-" + reset + "\"") != std::string::npos);
}
