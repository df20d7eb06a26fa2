// Sweeps: ids cover the grid exactly once, sweep files are parsed strictly, shards partition the
// ids, the JSON reader reads what the library writes.
#include <doctest/doctest.h>

#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <set>
#include <sstream>

#include "loca.hpp"
#include "aggregate.hpp"  // examples/driver/: the driver's sweeps and aggregate

namespace {
driver::Sweep parse(const std::string& text) {
  std::istringstream is(text);
  return driver::parse_sweep(is, "test.sweep");
}
}  // namespace

TEST_CASE("the paper's sweep: every (setting, run) pair has exactly one id") {
  const auto sw = driver::mountaincar_paper_sweep();
  // adaptive linear Dyna 3 p x 3 tilings x 3 eps x 5 alpha x 5 beta x 3 buffers; linear Dyna
  // 3 x 3 x 3 x 6 x 5; Sarsa(lambda) 3 x 3 x 5 x 3, 10 runs each; nonlinear Dyna Q (Table C.4)
  // 5 alpha x 5 beta x 3 eps x 2 buffers x 2 samplings, 5 runs.
  CHECK(sw.settings() == 2025 + 810 + 135 + 300);
  CHECK(sw.count() == 29700 + 1500);
  std::set<std::pair<std::string, int>> seen;
  std::map<std::string, int> per_key;
  for (std::size_t id = 0; id < sw.count(); ++id) {
    const auto pt = sw.point(id);
    REQUIRE(pt.id == id);
    REQUIRE(seen.emplace(pt.key() + "#" + pt.method, pt.run).second);
    ++per_key[pt.key()];
  }
  CHECK(per_key.size() == sw.settings());
  for (const auto& [key, n] : per_key) CHECK(n == (key.rfind("nonlinear-dyna-q/", 0) == 0 ? 5 : 10));
  const auto nl = sw.point(sw.count() - 1);
  CHECK(nl.method == "nonlinear-dyna-q");
  CHECK(nl.run == 4);
  CHECK(nl.steps_per_phase == 1500000);
  CHECK(nl.nonlinear.alpha == 5e-5);
  CHECK(nl.nonlinear.sampling == loca::BufferSampling::reward_emphasis);
  CHECK(nl.key() == "nonlinear-dyna-q/p0/alpha5e-05_beta1e-04_epsilon1_learning3000000_planning3000000_reward-emphasis");
  CHECK_THROWS_WITH_AS(sw.point(sw.count()), doctest::Contains("out of range"), loca::Error);
  // Runs of one setting are consecutive ids, run r uses the streams of (seed, r).
  CHECK(sw.point(0).key() == sw.point(9).key());
  CHECK(sw.point(9).run == 9);
  CHECK(sw.point(10).key() != sw.point(0).key());
}

TEST_CASE("a sweep file: nested alternatives, defaults from the paper's best, last axis fastest") {
  const auto sw = parse(R"(# comment
runs = 3
[adaptive-linear-dyna]
stochasticity = 0.3          # trailing comment
tilings/tiles = 3/18, 10/10
alpha = 0.01, 0.1
[sarsa-lambda]
lambda = 0, 0.9
trace = replacing
[nonlinear-dyna-q]
runs = 2
steps_per_phase = 5000
learning_buffer/planning_buffer = 1000/2000, 3000/4000
)");
  CHECK(sw.runs == 3);
  CHECK(sw.settings() == 4 + 2 + 2);
  CHECK(sw.count() == 18 + 4);
  const auto a = sw.point(0), b = sw.point(3), c = sw.point(6), last = sw.point(17);
  CHECK_THROWS_AS(sw.point(22), loca::Error);
  CHECK(a.method == "adaptive-linear-dyna");
  CHECK(a.stochasticity == 0.3);
  CHECK(a.settings.coding.tilings == 3);
  CHECK(a.settings.coding.tiles == 18);
  CHECK(a.settings.dyna.alpha == 0.01);
  CHECK(a.settings.dyna.epsilon == 1.0);  // the paper's best for p = 0.3
  CHECK(a.settings.dyna.beta == 0.01);
  CHECK(b.settings.dyna.alpha == 0.1);    // alpha varies fastest
  CHECK(b.settings.coding.tilings == 3);
  CHECK(c.settings.coding.tilings == 10);
  CHECK(c.settings.coding.tiles == 10);
  CHECK(last.method == "sarsa-lambda");
  CHECK(last.settings.sarsa.lambda == 0.9);
  CHECK(last.settings.sarsa.trace == loca::Trace::replacing);
  CHECK(last.run == 2);
  CHECK(last.stochasticity == 0.0);
  const auto deep = sw.point(21);  // block runs: 2 settings x 2 runs after the 18 ids before
  CHECK(deep.method == "nonlinear-dyna-q");
  CHECK(deep.run == 1);
  CHECK(deep.setting == 7);
  CHECK(deep.nonlinear.learning_buffer == 3000);
  CHECK(deep.nonlinear.planning_buffer == 4000);
  CHECK(deep.steps_per_phase == 5000);
  CHECK(deep.nonlinear.alpha == 5e-6);  // the paper's best where the block is silent
}

TEST_CASE("bad sweep files are refused with the line and the parameter") {
  const std::pair<const char*, const char*> cases[] = {
      {"[adaptive-linear-dyna]\nlambda = 0.5\n", "test.sweep:2: unknown parameter 'lambda' for adaptive-linear-dyna"},
      {"[adaptive-linear-dyna]\nalpha = 0.5, x\n", "test.sweep:2: parameter 'alpha' needs a number, got 'x'"},
      {"[adaptive-linear-dyna]\nalpha = 0\n", "test.sweep:2: parameter 'alpha': LinearDynaParams: alpha must lie in (0, 1], got 0"},
      {"[adaptive-linear-dyna]\nalpha = 0.1,\n", "test.sweep:2: empty value"},
      {"[nonsense]\n", "test.sweep:1: unknown method 'nonsense'"},
      {"alpha = 0.1\n", "test.sweep:1: parameter 'alpha' outside a block"},
      {"[sarsa-lambda]\nruns = 0\n", "test.sweep:2: parameter 'runs' needs a whole number in [1, 100000]"},
      {"runs = 0\n[sarsa-lambda]\n", "parameter 'runs' needs a whole number in [1, 100000]"},
      {"runs = 2.5\n[sarsa-lambda]\n", "parameter 'runs' needs a whole number"},
      {"[sarsa-lambda]\ntilings/tiles = 3\n", "test.sweep:2: '3' needs 2 value(s) for 'tilings/tiles'"},
      {"[sarsa-lambda]\ntilings/tiles = 4/18\n", "4 tilings of 18 tiles, which are not compiled in"},
      {"[sarsa-lambda]\nalpha = 0.1\nalpha = 0.2\n", "test.sweep:3: parameter 'alpha' given twice"},
      {"[sarsa-lambda]\nalpha 0.1\n", "test.sweep:2: expected 'name = value"},
      {"[sarsa-lambda\n", "test.sweep:1: a block header looks like [method]"},
      {"[sarsa-lambda]\ntrace = sometimes\n", "parameter 'trace' must be one of dutch|accumulating|replacing"},
      {"[adaptive-linear-dyna]\nbuffer = 10.5\n", "parameter 'buffer' needs a whole number"},
      {"# only a comment\n", "the sweep has no [method] block"},
      {"[nonlinear-dyna-q]\nlambda = 0.5\n", "unknown parameter 'lambda' for nonlinear-dyna-q"},
      {"[nonlinear-dyna-q]\nsampling = often\n", "parameter 'sampling' must be one of uniform|reward-emphasis"},
      {"[nonlinear-dyna-q]\nalpha = 1.5\n", "parameter 'alpha': NonlinearDynaParams: alpha must lie in (0, 1), got 1.5"},
      {"[nonlinear-dyna-q]\nruns = 2\nruns = 3\n", "test.sweep:3: 'runs' given twice in [nonlinear-dyna-q]"},
      {"steps_per_phase = 100\n[sarsa-lambda]\n", "'steps_per_phase' belongs inside a block"},
      {"[sarsa-lambda]\nstochasticity = 1.5\n", "parameter 'stochasticity': MountainCar: stochasticity must lie in [0, 1], got 1.5"},
      {"[sarsa-lambda]\nlambda = 0.5, 0.9, 0.50\n", "test.sweep:2: '0.50' is given twice for 'lambda'"},
      {"[sarsa-lambda]\ntrace = dutch, dutch\n", "test.sweep:2: 'dutch' is given twice for 'trace'"},
      {"[sarsa-lambda]\ntilings/tiles = 3/18, 5/14, 3/18\n", "'3/18' is given twice for 'tilings/tiles'"},
  };
  for (const auto& c : cases) {
    const char* text = c.first;  // not a structured binding: clang 14 cannot capture one in CAPTURE
    CAPTURE(text);
    CHECK_THROWS_WITH_AS(parse(text), doctest::Contains(c.second), loca::Error);
  }
}

TEST_CASE("the JSON reader reads what the library writes") {
  const auto v = driver::json::parse(R"({"a": [1, 2.5, -3e2], "b": {"c": "x\"y\\z\n\u00e9"}, "t": true, "n": null})");
  CHECK(v.at("a").items.size() == 3);
  CHECK(v.at("a").items[2].as_number() == -300.0);
  CHECK(v.at("b").at("c").as_string() == "x\"y\\z\n\xc3\xa9");
  CHECK(v.at("t").b);
  CHECK(v.at("n").kind == driver::json::Value::null);
  for (const char* bad : {"{", "[1,]", "{\"a\" 1}", "tru", "\"open", "{} x", "[1 2]"}) {
    CAPTURE(bad);
    CHECK_THROWS_AS(driver::json::parse(bad), loca::Error);
  }
  // A summary written by io::write_summary_json parses and keeps its numbers.
  driver::StudyResult s;
  s.domain = "test";
  s.schedule = loca::gridworld_schedule();
  s.optimal_a = 2.5961;
  s.optimal_b = 0.1 + 0.2;
  std::ostringstream os;
  driver::io::write_summary_json(os, s);
  const auto j = driver::json::parse(os.str());
  CHECK(j.at("optimal").at("B").as_number() == 0.1 + 0.2);
  CHECK(j.at("schedule").at("phase_steps").items.size() == 3);
}

namespace {
std::string read_file(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}
/// The schedule of the fabricated runs below: phases of 500 steps, evaluations every 100.
loca::Schedule tiny_schedule() {
  loca::Schedule s = loca::mountaincar_schedule(500);
  s.eval_interval = 100;
  return s;
}
/// Writes a run record and its learning curve as run_sweep_point does, for the setting of
/// `method` with step size `alpha`: phase 1 evaluations all at `p1`, phase 2 at `p2`. Returns
/// the run's file stem.
std::string write_run(const std::filesystem::path& dir, const std::string& method, double alpha, int run, double p1, double p2,
                      std::uint64_t seed = 1, int runs = 2) {
  driver::SweepPoint pt;
  pt.method = method;
  pt.run = run;
  pt.runs = runs;
  pt.settings = driver::mountaincar_best_settings(method, 0.0);
  driver::with_method_params(method, pt.settings, pt.nonlinear, [&](auto& q) { q.alpha = alpha; });
  const loca::Schedule s = tiny_schedule();
  loca::RunResult r;
  r.method = method;
  r.run = run;
  for (const auto& [phase, step] : s.evaluation_points()) r.evaluations.push_back({phase, step, phase == 1 ? p1 : p2, std::nan("")});
  const auto folder = dir / pt.key();
  std::filesystem::create_directories(folder);
  std::ostringstream csv;
  loca::io::write_csv(csv, {r});
  const std::string stem = (folder / ("run" + std::to_string(run))).string();
  loca::io::write_file_atomically(stem + ".csv", csv.str());
  loca::io::write_file_atomically(stem + ".json", driver::run_record("test", pt, s, seed, loca::EvalRegion::paper, r, csv.str()));
  return stem;
}
}  // namespace

TEST_CASE("aggregate: the paper's selection rule, its 80 % relaxation, and the fallback") {
  const auto dir = std::filesystem::temp_directory_path() / "loca-aggregate-rule-test";
  std::filesystem::remove_all(dir);
  // Optimal returns: A 2, B 1. adaptive: s2 has the best phase 2 among the settings >= 90 % in phase 1.
  for (int r = 0; r < 2; ++r) {
    write_run(dir, "adaptive-linear-dyna", 0.01, r, 1.9, 0.6);
    write_run(dir, "adaptive-linear-dyna", 0.02, r, 1.85, 0.8);
    write_run(dir, "adaptive-linear-dyna", 0.03, r, 1.5, 0.99);  // best phase 2, but 75 % in phase 1
    write_run(dir, "sarsa-lambda", 0.04, r, 1.7, 0.3);           // nothing reaches 90 %: relax to 80 %
    write_run(dir, "sarsa-lambda", 0.05, r, 1.65, 0.5);
    write_run(dir, "linear-dyna", 0.06, r, 1.0, 0.9);            // nothing reaches 80 %: best phase 1
    write_run(dir, "linear-dyna", 0.07, r, 1.2, 0.1);
  }
  const auto agg = driver::aggregate_sweep(dir.string(), [](const std::string&, double, loca::EvalRegion) { return std::pair{2.0, 1.0}; });
  CHECK(agg.files == 14);
  REQUIRE(agg.best.size() == 3);
  auto best_of = [&](const std::string& method) {
    for (const auto& b : agg.best)
      if (b.method == method) return b;
    FAIL("no selection for " << method);
    return agg.best.front();
  };
  const auto a = best_of("adaptive-linear-dyna"), s = best_of("sarsa-lambda"), l = best_of("linear-dyna");
  CHECK(agg.settings[a.setting].key.find("_alpha0.02_") != std::string::npos);
  CHECK(a.threshold == doctest::Approx(0.9));
  CHECK(a.candidates == 3);
  CHECK(agg.settings[a.setting].phase_end[0] == doctest::Approx(1.85));
  CHECK(agg.settings[s.setting].key.find("_alpha0.05_") != std::string::npos);
  CHECK(s.threshold == doctest::Approx(0.8));
  CHECK(agg.settings[l.setting].key.find("_alpha0.07_") != std::string::npos);
  CHECK(l.threshold == 0.0);
  std::ostringstream table;
  driver::io::write_aggregate_table(table, agg);
  CHECK(table.str().find("aggregate: 14 runs of 7 settings") != std::string::npos);
  // Runs of one setting made with another schedule or seed are not merged.
  write_run(dir, "sarsa-lambda", 0.04, 1, 1.7, 0.3, /*seed=*/2);  // replaces run 1's record
  CHECK_THROWS_WITH_AS(driver::aggregate_sweep(dir.string(), [](const std::string&, double, loca::EvalRegion) { return std::pair{2.0, 1.0}; }),
                       doctest::Contains("aggregate them separately"), loca::Error);
  std::filesystem::remove_all(dir);
}

namespace {
/// Writes a ReacherLoCA run record as run_sweep_point does: phases of 500, 1000 and 500 steps,
/// evaluations every 100; phase 1 at p1, phase 2 at p2a for its first 5 evaluations and p2b for
/// its last 5 (the mean over all of phase 2 is their average), phase 3 at p3.
void write_reacher_run(const std::filesystem::path& dir, const std::string& method, double kl_scale, int run, double p1,
                       double p2a, double p2b, double p3) {
  driver::SweepPoint pt;
  pt.method = method;
  pt.run = run;
  pt.runs = 2;
  pt.reacher.planet = loca::planet_cpu_params(loca::ReplayMode::keep);
  pt.reacher.planet.kl_scale = kl_scale;
  loca::Schedule s = loca::planet_cpu_schedule();
  s.phases = loca::loca_phases(500, 1000, 500);
  s.eval_interval = 100;
  loca::RunResult r;
  r.method = method;
  r.run = run;
  for (const auto& [phase, step] : s.evaluation_points())
    r.evaluations.push_back({phase, step, phase == 1 ? p1 : phase == 3 ? p3 : step <= 1000 ? p2a : p2b, std::nan("")});
  const auto folder = dir / pt.key();
  std::filesystem::create_directories(folder);
  std::ostringstream csv;
  loca::io::write_csv(csv, {r});
  const std::string stem = (folder / ("run" + std::to_string(run))).string();
  loca::io::write_file_atomically(stem + ".csv", csv.str());
  loca::io::write_file_atomically(stem + ".json", driver::run_record("test", pt, s, 1, loca::EvalRegion::paper, r, csv.str()));
}
}  // namespace

TEST_CASE("aggregate: ReacherLoCA's rule (Appendix B) per variant, where Appendix C.2's would pick another setting") {
  const auto dir = std::filesystem::temp_directory_path() / "loca-aggregate-reacher-rule-test";
  std::filesystem::remove_all(dir);
  // Optimal returns: A 4, B 2 (fractions: phase 1 / 4, phases 2 and 3 / 2).
  for (int r = 0; r < 2; ++r) {
    // planet-reset: kl 1 and 3 are above 80 % in phases 1 and 3; kl 1 has the best mean over all
    // of phase 2 (1.0 against 0.8), kl 3 the best last 5 (0.8 against 0.4). kl 10 has the best
    // phase 2 of all and 97.5 % in phase 1 (Appendix C.2's pick), but 75 % in phase 3.
    write_reacher_run(dir, "planet-reset", 1, r, 3.6, 1.6, 0.4, 1.7);
    write_reacher_run(dir, "planet-reset", 3, r, 3.8, 0.8, 0.8, 1.8);
    write_reacher_run(dir, "planet-reset", 10, r, 3.9, 1.9, 1.9, 1.5);
    // planet-keep: none is above 80 % in phase 3: the best phase 3 (kl 1, 70 %), not kl 0's
    // better phases 1 and 2.
    write_reacher_run(dir, "planet-keep", 0, r, 3.9, 1.0, 1.0, 1.2);
    write_reacher_run(dir, "planet-keep", 1, r, 3.0, 0.5, 0.5, 1.4);
  }
  const auto agg = driver::aggregate_sweep(dir.string(), [](const std::string&, double, loca::EvalRegion) { return std::pair{4.0, 2.0}; });
  CHECK(agg.files == 10);
  REQUIRE(agg.best.size() == 2);
  const auto& keep = agg.best[0].method == "planet-keep" ? agg.best[0] : agg.best[1];
  const auto& reset = agg.best[0].method == "planet-reset" ? agg.best[0] : agg.best[1];
  CHECK(agg.settings[reset.setting].key == "planet-reset/kl_scale1_learning_rate0.001");
  CHECK(reset.threshold == doctest::Approx(0.8));
  CHECK(reset.rule.find("phases 1 and 3, best phase 2") != std::string::npos);
  CHECK(agg.settings[reset.setting].phase_mean[1] == doctest::Approx(1.0));
  CHECK(agg.settings[keep.setting].key == "planet-keep/kl_scale1_learning_rate0.001");
  CHECK(keep.threshold == 0.0);
  CHECK(keep.rule.find("best phase 3") != std::string::npos);
  std::ostringstream table;
  driver::io::write_aggregate_table(table, agg);
  CHECK_MESSAGE(table.str().find("the paper's rule for Figure 3 (Appendix B)") != std::string::npos, table.str());
  CHECK(table.str().find(">80% 1,3") != std::string::npos);
  std::filesystem::remove_all(dir);
}

TEST_CASE("the reward-model figure: phase 1's map, then each variant's later phases, on one colour scale") {
  const auto map = [](double v) {
    loca::io::Heatmap h = driver::reacher_heatmap_frame<loca::ReacherLoCA<>>("", 2);
    h.values = {0.5, v, std::nan(""), 1.0};
    return h;
  };
  // keep: 1, 2, 3; reset: 4, 5 (above [0, 4]), -1 (below)
  const auto panels = driver::reacher_reward_panels({"planet-keep", "planet-reset"}, {{map(1), map(2), map(3)}, {map(4), map(5), map(-1)}});
  REQUIRE(panels.size() == 5);
  const std::vector<std::pair<std::string, double>> expected{{"end of phase 1, planet-reset", 4}, {"end of phase 2, planet-keep", 2},
                                                             {"end of phase 3, planet-keep", 3}, {"end of phase 2, planet-reset", 5},
                                                             {"end of phase 3, planet-reset", -1}};
  for (std::size_t i = 0; i < panels.size(); ++i) {
    CAPTURE(i);
    CHECK(panels[i].title == expected[i].first);
    CHECK(panels[i].values[1] == expected[i].second);
    REQUIRE(panels[i].colour_range.has_value());
    CHECK(*panels[i].colour_range == std::pair{-1.0, 5.0});
  }
  const std::string svg = driver::reacher_reward_figure("title", panels);
  CHECK(svg.find("<svg", 10) != std::string::npos);
  CHECK(svg.find("<?xml", 10) == std::string::npos);  // one declaration, the figure's
}

TEST_CASE("aggregate: a record of an earlier build, without a checksum, is refused with the file named") {
  const auto dir = std::filesystem::temp_directory_path() / "loca-aggregate-builds-test";
  std::filesystem::remove_all(dir);
  const auto optimal = [](const std::string&, double, loca::EvalRegion) { return std::pair{2.0, 1.0}; };
  const std::string stem = write_run(dir, "nonlinear-dyna-q", 5e-6, 0, 1.9, 0.6, 1, 1);
  CHECK(driver::aggregate_sweep(dir.string(), optimal).settings.size() == 1);
  std::string text = read_file(stem + ".json");
  text = text.substr(0, text.rfind(",\n \"crc32\"")) + "}\n";
  loca::io::write_file_atomically(stem + ".json", text);
  CHECK_THROWS_WITH_AS(driver::aggregate_sweep(dir.string(), optimal), doctest::Contains((stem + ".json' has no checksum").c_str()), loca::Error);
  std::filesystem::remove_all(dir);
}

namespace {
/// Rewrites a run's CSV with `edit` and seals its record again with the new CSV's checksum, as a
/// careless edit made with this build's own tools would: the contents, not the checksums, are
/// then what aggregate must refuse.
template <class Edit>
void edit_csv(const std::string& stem, Edit&& edit) {
  std::string csv = read_file(stem + ".csv");
  edit(csv);
  loca::io::write_file_atomically(stem + ".csv", csv);
  std::string record = read_file(stem + ".json");
  record = record.substr(0, record.rfind(",\n \"crc32\""));
  const auto at = record.find("\"csv_crc32\": \"") + 14;
  record.replace(at, 8, loca::detail::crc32_hex(loca::detail::crc32(csv)));
  loca::io::write_file_atomically(stem + ".json", driver::sealed_record(record));
}
std::vector<std::string> lines(const std::string& text) {
  std::vector<std::string> out;
  std::istringstream is(text);
  for (std::string l; std::getline(is, l);) out.push_back(l);
  return out;
}
std::string joined(const std::vector<std::string>& ls) {
  std::string out;
  for (const auto& l : ls) out += l + "\n";
  return out;
}
}  // namespace

TEST_CASE("aggregate validates what it reads: each kind of bad file is refused, naming the file") {
  const auto dir = std::filesystem::temp_directory_path() / "loca-aggregate-validate-test";
  const auto optimal = [](const std::string&, double, loca::EvalRegion) { return std::pair{2.0, 1.0}; };
  struct Case {
    const char* what;
    std::function<void(const std::string& stem)> spoil;
    const char* message;
  };
  const auto row = [](std::string& csv, std::size_t i, const std::string& cell4) {  // replace the return of row i
    auto ls = lines(csv);
    auto cells = ls[i];
    std::vector<std::string> c;
    std::istringstream is(cells);
    for (std::string x; std::getline(is, x, ',');) c.push_back(x);
    while (c.size() < 6) c.emplace_back();
    c[4] = cell4;
    ls[i] = c[0] + ',' + c[1] + ',' + c[2] + ',' + c[3] + ',' + c[4] + ',' + c[5];
    csv = joined(ls);
  };
  const std::vector<Case> cases = {
      {"a return no task can pay", [&](const std::string& s) { edit_csv(s, [&](std::string& c) { row(c, 3, "1e9"); }); },
       "return 1e+09 is outside what task A can pay, [0, 4]"},
      {"a negative return", [&](const std::string& s) { edit_csv(s, [&](std::string& c) { row(c, 9, "-0.5"); }); },
       "is outside what task B can pay, [0, 2]"},
      {"nan", [&](const std::string& s) { edit_csv(s, [&](std::string& c) { row(c, 2, "nan"); }); }, "'nan' is not a finite number"},
      {"a duplicated row", [&](const std::string& s) {
         edit_csv(s, [&](std::string& c) { auto ls = lines(c); ls.insert(ls.begin() + 4, ls[4]); c = joined(ls); });
       }, "(a row missing, repeated or out of order)"},
      {"a deleted last row", [&](const std::string& s) {
         edit_csv(s, [&](std::string& c) { auto ls = lines(c); ls.pop_back(); c = joined(ls); });
       }, "holds 10 evaluations; its schedule makes 11"},
      {"rows out of order", [&](const std::string& s) {
         edit_csv(s, [&](std::string& c) { auto ls = lines(c); std::swap(ls[2], ls[3]); c = joined(ls); });
       }, "(a row missing, repeated or out of order)"},
      {"a wrong method column", [&](const std::string& s) {
         edit_csv(s, [&](std::string& c) { auto ls = lines(c); ls[5].replace(0, ls[5].find(','), "linear-dyna"); c = joined(ls); });
       }, "the row is of linear-dyna run 0, the record of sarsa-lambda run 0"},
      {"a flipped byte in a CSV", [&](const std::string& s) {
         std::string c = read_file(s + ".csv");
         c[c.size() / 2] ^= 1;
         loca::io::write_file_atomically(s + ".csv", c);
       }, "is corrupt (its checksum is not the one its record holds)"},
      {"a flipped byte in a record", [&](const std::string& s) {
         std::string j = read_file(s + ".json");
         j[j.size() / 3] ^= 4;
         loca::io::write_file_atomically(s + ".json", j);
       }, "is corrupt (its checksum does not match its contents)"},
      {"settings that are not its setting's", [&](const std::string& s) {
         std::string j = read_file(s + ".json");
         j = j.substr(0, j.rfind(",\n \"crc32\""));
         j.replace(j.find("\"lambda\": 0.5"), 13, "\"lambda\": 0.9");
         loca::io::write_file_atomically(s + ".json", driver::sealed_record(j));
       }, "its settings give the key"},
      {"a record cut short", [&](const std::string& s) {
         const std::string j = read_file(s + ".json");
         loca::io::write_file_atomically(s + ".json", j.substr(0, j.size() / 2));
       }, "is truncated: it ends after"},
      {"a record cut inside its checksum", [&](const std::string& s) {
         const std::string j = read_file(s + ".json");
         loca::io::write_file_atomically(s + ".json", j.substr(0, j.size() - 6));
       }, "is truncated: it ends after"},
      {"two files for one run", [&](const std::string& s) {
         std::filesystem::copy_file(s + ".json", s.substr(0, s.size() - 1) + "7.json");
       }, "holds run 0 but is named otherwise"},
  };
  for (const auto& c : cases) {
    CAPTURE(c.what);
    std::filesystem::remove_all(dir);
    const std::string stem = write_run(dir, "sarsa-lambda", 0.1, 0, 1.9, 0.9);
    write_run(dir, "sarsa-lambda", 0.1, 1, 1.9, 0.9);
    REQUIRE(driver::aggregate_sweep(dir.string(), optimal).files == 2);
    c.spoil(stem);
    CHECK_THROWS_WITH_AS(driver::aggregate_sweep(dir.string(), optimal), doctest::Contains(c.message), loca::Error);
  }
  std::filesystem::remove_all(dir);
}

TEST_CASE("aggregate: a setting with fewer runs than its sweep asked for is reported, and selected only when allowed") {
  const auto dir = std::filesystem::temp_directory_path() / "loca-aggregate-missing-test";
  std::filesystem::remove_all(dir);
  const auto optimal = [](const std::string&, double, loca::EvalRegion) { return std::pair{2.0, 1.0}; };
  write_run(dir, "adaptive-linear-dyna", 0.01, 0, 1.9, 0.6);
  write_run(dir, "adaptive-linear-dyna", 0.01, 1, 1.9, 0.6);
  write_run(dir, "adaptive-linear-dyna", 0.02, 1, 1.95, 0.99);  // the better one, but run 0 is missing
  const auto strict = driver::aggregate_sweep(dir.string(), optimal);
  REQUIRE(strict.best.size() == 1);
  CHECK(strict.settings[strict.best[0].setting].key.find("_alpha0.01_") != std::string::npos);
  std::ostringstream table;
  driver::io::write_aggregate_table(table, strict);
  CHECK(table.str().find("1 of 2 runs (missing: run 0)") != std::string::npos);
  const auto lax = driver::aggregate_sweep(dir.string(), optimal, {}, /*allow_missing=*/true);
  CHECK(lax.settings[lax.best[0].setting].key.find("_alpha0.02_") != std::string::npos);
  // Only incomplete settings: nothing is selected.
  std::filesystem::remove_all(dir / "adaptive-linear-dyna" / "p0" / "tilings5_tiles14_alpha0.01_epsilon0.5_beta0.01_buffer4000000");
  CHECK(driver::aggregate_sweep(dir.string(), optimal).best.empty());
  std::filesystem::remove_all(dir);
}
