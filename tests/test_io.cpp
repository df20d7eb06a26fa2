// Output formats: CSV rows, the JSON summary, the SVG plot and the heatmaps; a state file
// written as a stream.
#include <doctest/doctest.h>

#include <filesystem>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <unistd.h>

#include "loca.hpp"
#include "studies.hpp"  // examples/driver/: the driver's studies

namespace {
driver::StudyResult tiny_study() {
  driver::GridworldStudy st;
  st.methods = {"mb-1-r", "sarsa-lambda"};
  st.runs = 2;
  st.schedule.phases = loca::loca_phases(1000, 500, 500);
  st.schedule.eval_interval = 250;
  st.schedule.eval_episodes = 10;
  return driver::run_gridworld_study(st);
}
std::size_t count(const std::string& s, const std::string& what) {
  std::size_t n = 0;
  for (auto p = s.find(what); p != std::string::npos; p = s.find(what, p + 1)) ++n;
  return n;
}
}  // namespace

TEST_CASE("CSV: header, one row per evaluation, phase and step columns") {
  const auto r = tiny_study();
  std::ostringstream os;
  loca::io::write_csv(os, r.runs);
  std::istringstream is(os.str());
  std::string line;
  std::getline(is, line);
  CHECK(line.rfind("method,run,phase,step,return", 0) == 0);
  std::vector<std::string> rows;
  while (std::getline(is, line)) rows.push_back(line);
  CHECK(rows.size() == 2 * 2 * 9);  // methods x runs x (1 + 4 + 2 + 2) evaluations
  CHECK(rows[0].rfind("mb-1-r,0,1,0,", 0) == 0);
  CHECK(rows[4].rfind("mb-1-r,0,1,1000,", 0) == 0);   // the evaluation that closes phase 1
  CHECK(rows[5].rfind("mb-1-r,0,2,1250,", 0) == 0);
  CHECK(rows.back().rfind("sarsa-lambda,1,3,2000,", 0) == 0);
  // Numbers read back to the same double.
  const double x = 0.1 + 0.2;
  CHECK(std::stod(loca::io::number(x)) == x);
}

TEST_CASE("JSON summary: optimal values, methods, verdicts") {
  const auto r = tiny_study();
  std::ostringstream os;
  driver::io::write_summary_json(os, r);
  const std::string j = os.str();
  CHECK(j.find("\"optimal\": {\"A\": 2.59609") != std::string::npos);
  CHECK(j.find("\"mb-1-r\": {\"runs\": 2, \"phase_end\": [") != std::string::npos);
  CHECK(count(j, "\"verdict\": ") == 2);
  CHECK(count(j, "\"fraction_of_optimal\": [") == 2);
  CHECK(count(j, "{") == count(j, "}"));
  CHECK(count(j, "[") == count(j, "]"));
  CHECK(j.find("nan") == std::string::npos);
  CHECK(loca::io::json_string("a\"b\\c\n") == "\"a\\\"b\\\\c\\n\"");
  CHECK(loca::io::json_number(std::nan("")) == "null");
}

TEST_CASE("a study's reference (the paper's Sarsa baseline): fractions and verdict in the table and the JSON") {
  auto r = tiny_study();
  const auto& m = r.summaries[0];  // phases A, B, B
  r.reference_a = m.phase_end[0] / 0.95;
  r.reference_b = m.phase_end[1] / 0.5;
  r.reference_name = "paper_baseline";
  const auto f = driver::detail::fractions_of_reference(r, m);
  REQUIRE(f.size() == 3);
  CHECK(f[0] == doctest::Approx(0.95));
  CHECK(f[1] == doctest::Approx(0.5));
  CHECK(f[2] == doctest::Approx(m.phase_end[2] / r.reference_b));
  std::ostringstream table, json;
  driver::io::write_table(table, r);
  driver::io::write_summary_json(json, r);
  CHECK(table.str().find("verdict vs paper baseline (A, B)") != std::string::npos);
  CHECK(table.str().find("non-adaptive (0.950, 0.500)") != std::string::npos);
  CHECK(json.str().find("\"verdict_vs_paper_baseline\": \"non-adaptive\"") != std::string::npos);
}

TEST_CASE("SVG plot: one band and one line per method, phase boundaries, optimal levels, legend") {
  const auto r = tiny_study();
  std::ostringstream os;
  loca::io::write_svg(os, driver::io::study_plot(r, "test <plot>"));
  const std::string s = os.str();
  CHECK(s.rfind("<?xml", 0) == 0);
  CHECK(s.find("</svg>") != std::string::npos);
  CHECK(count(s, "<polyline") == 2);
  CHECK(count(s, "<polygon") == 2);
  CHECK(count(s, "stroke-dasharray=\"2,3\"") == 2);   // two phase boundaries
  CHECK(count(s, "stroke-dasharray=\"6,4\"") == 4);   // three optimal levels and the legend entry
  CHECK(s.find("test &lt;plot&gt;") != std::string::npos);
  CHECK(s.find(">mb-1-r</text>") != std::string::npos);
  CHECK(s.find(">sarsa-lambda</text>") != std::string::npos);
  CHECK(s.find("training steps") != std::string::npos);
  CHECK(s.find("average discounted return") != std::string::npos);
  // The learning curve is the mean over runs at each evaluation.
  const auto c = loca::io::learning_curve("mb-1-r", r.runs);
  CHECK(c.x.size() == 9);
  CHECK(c.mean[3] == doctest::Approx((r.runs[0].evaluations[3].mean_return + r.runs[1].evaluations[3].mean_return) / 2));
}

namespace {
std::string heatmap_svg(const loca::io::Heatmap& h) {
  std::ostringstream os;
  loca::io::write_heatmap_svg(os, h);
  return os.str();
}
// An agent whose reward model predicts `reward` everywhere: all that mountaincar_heatmaps reads.
struct FlatModelAgent {
  double reward = 0;
  double value(const loca::CarState&) const { return 0.5; }
  int greedy_action(const loca::CarState&, loca::Rng&) const { return 1; }
  double reward_model(const loca::CarState&, int) const { return reward; }
  double expected_next_value(const loca::CarState&, int) const { return 0; }
};
}  // namespace

// As FlatModelAgent, with adaptive linear Dyna's tile coder and a planning buffer holding `held`.
struct BufferAgent : FlatModelAgent {
  using Coder = decltype(loca::mountaincar_tile_coder<5, 14>());
  Coder coder_ = loca::mountaincar_tile_coder<5, 14>();
  std::vector<Coder::Active> held;
  const Coder& coder() const { return coder_; }
  std::span<const Coder::Active> planning_buffer() const { return held; }
};
TEST_CASE("heatmap colours: the values' own range, or a fixed colour range") {
  loca::io::Heatmap h;
  h.title = "two cells";
  h.nx = 2, h.ny = 1;
  h.values = {1.0, 3.0};
  // Viridis's anchors: #440154 at the bottom of the scale, #3b528b a quarter up, #5ec962 three
  // quarters up, #fde725 at the top. Only cells that sit exactly on an anchor have these colours.
  std::string s = heatmap_svg(h);
  CHECK(count(s, "fill=\"#440154\"") == 1);
  CHECK(count(s, "fill=\"#fde725\"") == 1);
  // Colour-bar labels 1, 1.5, 2, 2.5, 3 (the axes of the unit box have ticks from 0 to 1).
  CHECK(s.find(">1.5</text>") != std::string::npos);
  CHECK(s.find(">2.5</text>") != std::string::npos);
  CHECK(s.find(">3</text>") != std::string::npos);
  CHECK(s.find(">4</text>") == std::string::npos);
  h.colour_range = std::pair{0.0, 4.0};
  s = heatmap_svg(h);
  CHECK(count(s, "fill=\"#440154\"") == 0);
  CHECK(count(s, "fill=\"#3b528b\"") == 1);
  CHECK(count(s, "fill=\"#5ec962\"") == 1);
  CHECK(s.find(">1.5</text>") == std::string::npos);  // colour-bar labels 0, 1, 2, 3, 4
  CHECK(s.find(">2</text>") != std::string::npos);
  CHECK(s.find(">4</text>") != std::string::npos);
  h.values = {-1.0, 9.0};                             // beyond the range: widened to them
  s = heatmap_svg(h);
  CHECK(count(s, "fill=\"#440154\"") == 1);
  CHECK(count(s, "fill=\"#fde725\"") == 1);
  CHECK(s.find(">8</text>") != std::string::npos);   // colour-bar labels 0, 2, 4, 6, 8
  h.colour_range = std::pair{2.0, 2.0};
  CHECK_THROWS_WITH_AS(heatmap_svg(h), doctest::Contains("colour_range"), loca::Error);
  h.colour_range = std::pair{0.0, std::numeric_limits<double>::infinity()};
  CHECK_THROWS_AS(heatmap_svg(h), loca::Error);
}

TEST_CASE("mountaincar heatmaps: the reward model's colour scale is 0 to 4 at every phase end") {
  // The reward heatmap of an agent predicting `predicted` everywhere, and its SVG.
  auto reward_map = [](double predicted, loca::Task task) {
    loca::Rng rng(3);
    const auto maps = driver::detail::mountaincar_heatmaps(FlatModelAgent{predicted}, task, 0.0, "t", rng);
    std::optional<loca::io::Heatmap> reward;
    int found = 0;
    for (const auto& [name, h] : maps) {
      if (name == "reward") reward = h, ++found;
      else CHECK_FALSE(h.colour_range.has_value());   // value, next value, policy: their own range
    }
    CHECK(found == 1);
    REQUIRE(reward.has_value());
    return *reward;
  };
  // The same scale for task A (T1 pays 4) and task B (T1 pays 1), so that the two pictures of a
  // run can be compared cell by cell.
  CHECK(reward_map(1.5, loca::Task::A).colour_range == std::pair{0.0, 4.0});
  CHECK(reward_map(1.5, loca::Task::B).colour_range == std::pair{0.0, 4.0});
  const std::string flat = heatmap_svg(reward_map(2.0, loca::Task::B));    // T2's reward
  CHECK(count(flat, "fill=\"#21918c\"") == 60 * 60);        // every cell half-way up viridis
  // Widened, never clipped, where the model predicts beyond it.
  const std::string low = heatmap_svg(reward_map(-2.0, loca::Task::B));
  CHECK(low.find(">-2</text>") != std::string::npos);        // colour-bar labels -2 ... 4
  CHECK(low.find(">4</text>") != std::string::npos);
  const std::string high = heatmap_svg(reward_map(5.0, loca::Task::A));
  CHECK(high.find(">5</text>") != std::string::npos);        // colour-bar labels 0 ... 5
}

TEST_CASE("mountaincar heatmaps: the planning buffer's coverage, the share of each state's tiles it holds") {
  const auto& box = loca::MountainCarLoCA::full_box;
  const auto centre = [&](int c, int r) {  // the heatmap's 60 x 60 cells
    return loca::CarState{box.x0 + (c + 0.5) * (box.x1 - box.x0) / 60, box.v0 + (r + 0.5) * (box.v1 - box.v0) / 60};
  };
  BufferAgent agent;
  agent.held.push_back(agent.coder().active(loca::state_vector(centre(10, 30))));
  loca::Rng rng(3);
  const auto maps = driver::detail::mountaincar_heatmaps(agent, loca::Task::A, 0.0, "t", rng);
  REQUIRE(maps.size() == 5);
  REQUIRE(maps.back().first == "buffer");
  const auto& cover = maps.back().second;
  CHECK(cover.colour_range == std::pair{0.0, 1.0});
  CHECK(cover.values[30 * 60 + 10] == 1.0);   // the state in the buffer: all 5 tiles
  CHECK(cover.values[5 * 60 + 50] == 0.0);    // far away: none
  const auto active = agent.coder().active(loca::state_vector(centre(11, 30)));
  int shared = 0;
  for (auto j : active)
    for (auto k : agent.held[0]) shared += j == k;
  CHECK(cover.values[30 * 60 + 11] == shared / 5.0);  // a neighbour: the tiles it shares
  // An agent without a planning buffer gets no such map.
  CHECK(driver::detail::mountaincar_heatmaps(FlatModelAgent{}, loca::Task::A, 0.0, "t", rng).size() == 4);
}

TEST_CASE("a state written as a stream lands whole or not at all, and a full disk names the file") {
  const std::filesystem::path dir = std::filesystem::temp_directory_path() / ("loca-stream-" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string path = (dir / "run.state").string();
  const auto slurp = [](const std::string& p) {
    std::ifstream in(p, std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  };
  const auto entries = [&] { return std::distance(std::filesystem::directory_iterator(dir), std::filesystem::directory_iterator()); };
  loca::Rng rng(3);
  driver::files::write_stream_atomically(path, [&](std::ostream& os) { loca::save_state(os, rng, "rng"); });
  std::ostringstream whole(std::ios::binary);
  loca::save_state(whole, rng, "rng");
  CHECK(slurp(path) == whole.str());  // the bytes save_state writes to memory
  // A writer that fails halfway leaves the old file and no temporary beside it.
  CHECK_THROWS_WITH_AS(driver::files::write_stream_atomically(path, [](std::ostream& os) {
                         os << "half";
                         throw loca::Error("stopped");
                       }),
                       "stopped", loca::Error);
  CHECK(slurp(path) == whole.str());
  CHECK(entries() == 1);
  CHECK_THROWS_WITH_AS(driver::files::write_stream_atomically("/dev/full", [&](std::ostream& os) {
                         for (int i = 0; i < 100000; ++i) loca::save_state(os, rng, "rng");
                       }),
                       doctest::Contains("cannot write '/dev/full': No space left on device"), loca::Error);
  std::filesystem::remove_all(dir);
}
