// The LoCA protocol: schedule, evaluation, phases, frozen learning, determinism across threads,
// save and resume, the verdict and the LoCA regret, and a short end-to-end run.
#include <doctest/doctest.h>

#include <array>
#include <optional>
#include <set>
#include <sstream>

#include "loca.hpp"
#include "studies.hpp"  // examples/driver/: the driver's studies

namespace {
loca::Schedule small_schedule() {
  loca::Schedule s;
  s.phases = loca::loca_phases(3000, 1500, 1500);
  s.eval_interval = 500;
  s.eval_episodes = 20;
  s.top_terminal_episodes = 5;
  return s;
}
std::string csv_of(const std::vector<loca::RunResult>& runs) {
  std::ostringstream os;
  loca::io::write_csv(os, runs);
  return os.str();
}
}  // namespace

TEST_CASE("the schedule: evaluation steps, phases and the closing evaluation") {
  loca::GridWorldLoCA env;
  loca::Schedule s = small_schedule();
  s.phases = loca::loca_phases(1200, 700, 600);  // not multiples of the interval
  loca::Experiment exp(env, loca::MB1R(100, 4, env.discount()), s, 1, 0);
  CHECK(!exp.done());
  exp.run();
  CHECK(exp.done());
  CHECK(exp.steps() == 2500);
  std::vector<std::pair<int, std::int64_t>> got;
  for (const auto& e : exp.evaluations()) got.emplace_back(e.phase, e.step);
  const std::vector<std::pair<int, std::int64_t>> want{{1, 0},    {1, 500},  {1, 1000}, {1, 1200}, {2, 1500},
                                                       {2, 1900}, {3, 2000}, {3, 2500}};
  CHECK(got == want);
  CHECK(static_cast<std::int64_t>(exp.evaluations().size()) == s.evaluation_count());
  CHECK(loca::gridworld_schedule().evaluation_count() == 401);
  for (const auto& e : exp.evaluations()) CHECK((e.top_terminal_fraction >= 0 && e.top_terminal_fraction <= 1));
}

TEST_CASE("phases set the task and the training start distribution") {
  // An agent that records what it sees.
  struct Recorder {
    std::vector<int> starts;
    std::vector<double> rewards;
    std::vector<bool> cuts;
    void begin_episode(int s, loca::Rng&) { starts.push_back(s); }
    int act(int, loca::Rng& rng) { return rng.integer(4); }
    void observe(const loca::Transition<int, int>& t, loca::Rng&) {
      rewards.push_back(t.reward);
      cuts.push_back(t.truncated);
    }
    loca::TabularGreedyPolicy evaluation_policy() const {
      return loca::TabularGreedyPolicy(100, 4, [](int, int) { return 0.0; });
    }
  };
  static_assert(loca::Agent<Recorder, loca::GridWorldLoCA>);
  loca::Schedule s = small_schedule();
  s.phases = loca::loca_phases(4000, 4000, 4000);
  loca::Experiment exp(loca::GridWorldLoCA(), Recorder{}, s, 2, 0);
  std::vector<std::size_t> episodes_at_phase_end;
  while (!exp.done()) {
    exp.step();
    if (exp.steps() == 4000 || exp.steps() == 8000) episodes_at_phase_end.push_back(exp.agent().starts.size());
  }
  const auto& rec = exp.agent();
  const std::size_t p1 = episodes_at_phase_end[0], p2 = episodes_at_phase_end[1];
  bool all_zone_in_phase2 = true, some_outside_in_1 = false, some_outside_in_3 = false;
  for (std::size_t i = 0; i < rec.starts.size(); ++i) {
    const bool zone = loca::GridWorldLoCA::in_t1_zone(rec.starts[i]);
    if (i < p1) some_outside_in_1 = some_outside_in_1 || !zone;
    else if (i < p2) all_zone_in_phase2 = all_zone_in_phase2 && zone;
    else some_outside_in_3 = some_outside_in_3 || !zone;
  }
  CHECK(all_zone_in_phase2);
  CHECK(some_outside_in_1);
  CHECK(some_outside_in_3);
  // Task A in phase 1 (T1 pays 4), task B afterwards (T1 pays 1), T2 pays 2 throughout.
  std::set<double> r1(rec.rewards.begin(), rec.rewards.begin() + 4000), r2(rec.rewards.begin() + 4000, rec.rewards.end());
  CHECK(r1.count(4.0) == 1);
  CHECK(r2.count(4.0) == 0);
  CHECK(r2.count(1.0) == 1);
  // The episode running at the end of a phase is cut.
  CHECK(rec.cuts[3999]);
  CHECK(rec.cuts[7999]);
}

TEST_CASE("evaluation is frozen: training does not depend on how much is evaluated") {
  loca::GridWorldLoCA env;
  loca::Schedule a = small_schedule(), b = small_schedule();
  b.eval_episodes = 3;
  b.top_terminal_episodes = 0;
  b.eval_interval = 100;
  loca::Experiment ea(env, loca::MB2R(100, 4, env.discount()), a, 5, 1);
  loca::Experiment eb(env, loca::MB2R(100, 4, env.discount()), b, 5, 1);
  ea.run();
  eb.run();
  for (int s = 0; s < 100; ++s) REQUIRE(ea.agent().value(s) == eb.agent().value(s));
  CHECK(ea.streams().agent == eb.streams().agent);
  CHECK(ea.streams().environment == eb.streams().environment);
  CHECK(!(ea.streams().evaluation == eb.streams().evaluation));
}

TEST_CASE("same seed gives an identical CSV with 1 and 2 threads") {
  driver::GridworldStudy st;
  st.runs = 3;
  st.schedule = small_schedule();
  st.seed = 11;
  st.threads = 1;
  const auto one = driver::run_gridworld_study(st);
  st.threads = 2;
  const auto two = driver::run_gridworld_study(st);
  CHECK(csv_of(one.runs) == csv_of(two.runs));
  st.seed = 12;
  CHECK(csv_of(driver::run_gridworld_study(st).runs) != csv_of(one.runs));
}

TEST_CASE("save, load and resume give exactly the uninterrupted run") {
  loca::GridWorldLoCA env;
  const auto s = small_schedule();
  auto check = [&](auto agent, const char* name) {
    CAPTURE(name);
    loca::Experiment whole(env, agent, s, 9, 2);
    whole.run();
    for (std::int64_t cut : {1, 777, 3000, 4600}) {
      loca::Experiment first(env, agent, s, 9, 2);
      first.run(cut);
      std::stringstream file;
      loca::save_state(file, first, "gridworld");
      loca::Experiment second(env, agent, s, 123, 7);  // different seeds: all replaced by the load
      loca::load_state(file, second, "gridworld");
      second.run();
      REQUIRE(second.evaluations().size() == whole.evaluations().size());
      for (std::size_t i = 0; i < whole.evaluations().size(); ++i) {
        CHECK(second.evaluations()[i].mean_return == whole.evaluations()[i].mean_return);
        CHECK(second.evaluations()[i].step == whole.evaluations()[i].step);
      }
    }
  };
  check(loca::MB2R(100, 4, env.discount()), "mb-2-r");
  check(loca::SarsaLambda(100, 4, env.discount()), "sarsa");
  // Foreign and truncated files are refused.
  loca::Experiment e(env, loca::MB1R(100, 4, env.discount()), s, 1, 0);
  e.run(100);
  std::stringstream file;
  loca::save_state(file, e, "gridworld");
  std::stringstream copy1(file.str()), copy2(file.str().substr(0, file.str().size() / 2)), junk("hello world");
  CHECK_THROWS_WITH_AS(loca::load_state(copy1, e, "mountaincar"), doctest::Contains("not a 'mountaincar'"), loca::Error);
  CHECK_THROWS_WITH_AS(loca::load_state(copy2, e, "gridworld"), doctest::Contains("is corrupt"), loca::Error);
  CHECK_THROWS_WITH_AS(loca::load_state(junk, e, "gridworld"), doctest::Contains("not a loca.hpp state file"), loca::Error);
}

namespace {
struct NoSeek : std::streambuf {  // a pipe's view: reads, no positions
  explicit NoSeek(std::string& s) { setg(s.data(), s.data(), s.data() + s.size()); }
};
}  // namespace

TEST_CASE("a state loads from where its stream stands, and from a stream that cannot seek") {
  loca::Rng rng(5);
  rng.next();
  std::ostringstream saved(std::ios::binary);
  loca::save_state(saved, rng, "rng");
  std::stringstream after_prefix("prefix" + saved.str());  // read from position 6: only the state is reserved and read
  char prefix[6];
  after_prefix.read(prefix, 6);
  loca::Rng a(0);
  loca::load_state(after_prefix, a, "rng");
  std::string bytes = saved.str();
  NoSeek buf(bytes);
  std::istream pipe(&buf);
  REQUIRE(pipe.tellg() == std::streampos(-1));
  loca::Rng b(0);
  loca::load_state(pipe, b, "rng");
  const std::uint64_t next = rng.next();
  CHECK(a.next() == next);
  CHECK(b.next() == next);
}

namespace {
struct LongerRng {  // an Rng's state file read by a layout with one member more
  loca::Rng rng{0};
  std::uint16_t more = 0;
  template <class Ar>
  void io(Ar& ar) {
    ar(rng, more);
  }
};
}  // namespace

TEST_CASE("an object that reads more than its state holds is told the file ended, not handed the checksum") {
  loca::Rng rng(5);
  std::ostringstream saved(std::ios::binary);
  loca::save_state(saved, rng, "rng");
  LongerRng longer;
  std::istringstream file(saved.str());
  CHECK_THROWS_WITH_AS(loca::load_state(file, longer, "rng"), doctest::Contains("ended early"), loca::Error);
  std::string bytes = saved.str();
  NoSeek buf(bytes);
  std::istream pipe(&buf);
  CHECK_THROWS_WITH_AS(loca::load_state(pipe, longer, "rng"), doctest::Contains("ended early"), loca::Error);
}

namespace {
std::uint32_t bitwise_crc32(const std::string& bytes) {  // the polynomial, one bit at a time
  std::uint32_t c = ~0u;
  for (const char ch : bytes) {
    c ^= static_cast<unsigned char>(ch);
    for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
  }
  return ~c;
}
}  // namespace

TEST_CASE("the state files' CRC-32, eight bytes a step, is the bitwise definition's at every length and split") {
  CHECK(loca::detail::crc32("123456789") == 0xCBF43926u);  // the standard check value
  loca::Rng rng(3);
  std::string bytes(70, '\0');
  for (auto& b : bytes) b = static_cast<char>(rng.next() & 0xFFu);
  for (std::size_t n = 0; n <= bytes.size(); ++n) {
    const std::string part = bytes.substr(0, n);
    CAPTURE(n);
    CHECK(loca::detail::crc32(part) == bitwise_crc32(part));
    for (std::size_t cut : {std::size_t{1}, std::size_t{3}, std::size_t{8}, n / 2})
      if (cut <= n) {
        const auto head = loca::detail::crc32(part.substr(0, cut));
        CHECK(loca::detail::crc32(std::string_view(part).substr(cut), head) == bitwise_crc32(part));
      }
  }
}

namespace {
struct EveryMember {  // one member of each kind the archive stores
  std::uint16_t a = 0x1234;
  bool b = true;
  std::vector<float> v{1.5f, -2.0f};
  Eigen::Vector2d m{0.5, -1.0};
  std::array<std::uint8_t, 3> px{1, 2, 255};
  std::string s = "hi";
  std::optional<std::int32_t> o = -3;
  template <class Ar>
  void io(Ar& ar) {
    ar(a, b, v, m, px, s, o);
  }
};
std::string le(std::uint64_t x, int bytes) {  // little-endian, by hand
  std::string out;
  for (int i = 0; i < bytes; ++i) out += static_cast<char>((x >> (8 * i)) & 0xFFu);
  return out;
}
}  // namespace

TEST_CASE("a state file's bytes are its format's: little-endian members, sizes of 8 bytes, the CRC-32 of all after the magic") {
  std::ostringstream os(std::ios::binary);
  loca::save_state(os, EveryMember{}, "every");
  const std::string members = le(2, 4) + le(LOCA_VERSION, 4) + le(5, 8) + "every" +  // format 2, version, kind
                              le(0x1234, 2) + le(1, 1) +                              // a, b
                              le(2, 8) + le(0x3FC00000u, 4) + le(0xC0000000u, 4) +    // v: 1.5f, -2.0f
                              le(2, 8) + le(1, 8) + le(0x3FE0000000000000u, 8) + le(0xBFF0000000000000u, 8) +  // m
                              le(3, 8) + "\x01\x02\xFF" +                             // px
                              le(2, 8) + "hi" + le(1, 1) + le(0xFFFFFFFDu, 4);         // s, o = -3
  CHECK(os.str() == "LOCASTAT" + members + le(bitwise_crc32(members), 4));
  std::istringstream is(os.str());
  EveryMember back;
  back.a = 0;
  back.b = false;
  back.v.clear();
  back.m.setZero();
  back.px = {};
  back.s.clear();
  back.o.reset();
  loca::load_state(is, back, "every");
  CHECK(back.a == 0x1234);
  CHECK(back.b);
  CHECK(back.v == std::vector<float>{1.5f, -2.0f});
  CHECK(back.m == Eigen::Vector2d(0.5, -1.0));
  CHECK(back.px == std::array<std::uint8_t, 3>{1, 2, 255});
  CHECK(back.s == "hi");
  CHECK(back.o == std::optional<std::int32_t>(-3));
  CHECK(is.tellg() == std::streampos(static_cast<std::streamoff>(os.str().size())));  // at the state's end
}

namespace {
struct Count {  // a length written where another layout reads a container
  std::uint64_t n = 0, m = 0;
  template <class Ar>
  void io(Ar& ar) {
    ar(n, m);
  }
};
struct Doubles {
  std::vector<double> v;
  template <class Ar>
  void io(Ar& ar) {
    ar(v);
  }
};
struct Matrix {
  Eigen::MatrixXd x;
  template <class Ar>
  void io(Ar& ar) {
    ar(x);
  }
};
}  // namespace

TEST_CASE("a container longer than the state's bytes is refused before it is allocated") {
  std::ostringstream vec(std::ios::binary), mat(std::ios::binary);
  loca::save_state(vec, Count{1ULL << 38, 0}, "layout");  // 2 TiB of doubles
  loca::save_state(mat, Count{1ULL << 35, 1ULL << 35}, "layout");  // 2^70 elements: rows x cols overflows 64 bits
  std::istringstream v(vec.str()), m(mat.str());
  Doubles d;
  Matrix x;
  CHECK_THROWS_WITH_AS(loca::load_state(v, d, "layout"), doctest::Contains("ended early"), loca::Error);
  CHECK_THROWS_WITH_AS(loca::load_state(m, x, "layout"), doctest::Contains("ended early"), loca::Error);
}

namespace {
// A seekable stream whose bytes change when it is read again from the first member on, as a file
// rewritten in place between load_state's two passes would.
class ChangesOnReread : public std::streambuf {
 public:
  ChangesOnReread(std::string first, std::string second) : first_(std::move(first)), second_(std::move(second)) {
    setg(first_.data(), first_.data(), first_.data() + first_.size());
  }

 protected:
  pos_type seekoff(off_type off, std::ios_base::seekdir dir, std::ios_base::openmode) override {
    const off_type base = dir == std::ios_base::beg ? 0 : dir == std::ios_base::cur ? gptr() - eback() : egptr() - eback();
    return seekpos(pos_type(base + off), std::ios_base::in);
  }
  pos_type seekpos(pos_type pos, std::ios_base::openmode) override {
    const off_type to = off_type(pos);
    if (to < 0 || to > egptr() - eback()) return pos_type(off_type(-1));
    std::string& now = to == 8 ? second_ : first_;  // the members are read again from byte 8
    if (eback() != now.data()) setg(now.data(), now.data(), now.data() + now.size());
    setg(eback(), eback() + to, egptr());
    return pos;
  }

 private:
  std::string first_, second_;
};
}  // namespace

TEST_CASE("a state file that changes between the checksum pass and the members' is refused") {
  loca::Rng rng(5);
  std::ostringstream saved(std::ios::binary);
  loca::save_state(saved, rng, "rng");
  std::string changed = saved.str();
  changed[changed.size() - 6] = static_cast<char>(changed[changed.size() - 6] ^ 0x10);  // a byte of the Rng's state
  ChangesOnReread same(saved.str(), saved.str()), other(saved.str(), changed);
  std::istream a(&same), b(&other);
  loca::Rng ra(0), rb(0);
  loca::load_state(a, ra, "rng");
  CHECK(ra.next() == loca::Rng(rng).next());
  CHECK_THROWS_WITH_AS(loca::load_state(b, rb, "rng"), doctest::Contains("changed while it was read"), loca::Error);
}

TEST_CASE("a state file with any flipped bit, cut short or extended is refused before it is read") {
  loca::GridWorldLoCA env;
  loca::Experiment exp(env, loca::MB1R(100, 4, env.discount()), small_schedule(), 1, 0);
  exp.run(2000);
  std::ostringstream os;
  loca::save_state(os, exp, "protocol test");
  const std::string good = os.str();
  REQUIRE(good.size() > 1000);
  const auto refused = [&](const std::string& bytes) {
    std::istringstream is(bytes);
    auto copy = exp;
    try {
      loca::load_state(is, copy, "protocol test");
    } catch (const loca::Error&) {
      return true;
    }
    return false;
  };
  CHECK(!refused(good));
  // Every byte with one bit flipped (the bit rotating with the offset), every bit of every 61st
  // byte, and the first and last 40 bytes whole.
  int checked = 0, accepted = 0;
  for (std::size_t i = 0; i < good.size(); ++i)
    for (int bit = 0; bit < 8; ++bit) {
      if (!(bit == static_cast<int>(i % 8) || i % 61 == 0 || i < 40 || i + 40 >= good.size())) continue;
      std::string bad = good;
      bad[i] = static_cast<char>(bad[i] ^ (1 << bit));
      ++checked;
      if (!refused(bad)) {
        ++accepted;
        MESSAGE("accepted a flip of bit " << bit << " at byte " << i);
      }
    }
  CHECK(checked > static_cast<int>(good.size()));
  CHECK(accepted == 0);
  for (std::size_t n : {std::size_t{0}, std::size_t{7}, std::size_t{12}, good.size() / 2, good.size() - 4, good.size() - 1})
    CHECK(refused(good.substr(0, n)));
  CHECK(refused(good + '\0'));
  // The checksum comes first: a corrupt file is refused as corrupt, not read as other numbers.
  std::string flipped = good;
  flipped[good.size() / 2] ^= 0x10;
  std::istringstream is(flipped);
  auto copy = exp;
  CHECK_THROWS_WITH_AS(loca::load_state(is, copy, "protocol test"), doctest::Contains("checksum does not match"), loca::Error);
}

TEST_CASE("the progress estimate leaves steps restored from checkpoints out of the speed") {
  using loca::detail::seconds_left;
  CHECK(seconds_left(100, 1e6, 0, 4e6) == doctest::Approx(300));
  // 8.6M of 15M steps restored, 0.1M trained in 100 s: 6.3M to go at 1,000 steps/s.
  CHECK(seconds_left(100, 8.7e6, 8.6e6, 15e6) == doctest::Approx(6300));
  CHECK(seconds_left(5, 8.6e6, 8.6e6, 15e6) < 0);  // nothing trained yet: no estimate
  CHECK(seconds_left(0, 0, 0, 4e6) < 0);
  CHECK(seconds_left(100, 4e6, 0, 4e6) == 0);
  CHECK(seconds_left(100, 1e6, 0, 0) < 0);  // no total: no estimate
  // Random seed episodes cost next to nothing: the rate is that of the training steps. After 100 s,
  // 1e6 steps counted of 4e6, 0.5e6 of them random (of 1e6 random in all): 0.5e6 trained in 100 s,
  // 2.5e6 training steps to go.
  CHECK(seconds_left(100, 1e6, 0, 4e6, 0.5e6, 0, 1e6) == doctest::Approx(500));
  CHECK(seconds_left(10, 0.5e6, 0, 4e6, 0.5e6, 0, 1e6) < 0);  // only random steps so far: no estimate
  // Restored random steps count as neither trained nor to come.
  CHECK(seconds_left(100, 2e6, 1e6, 4e6, 1e6, 0.5e6, 1e6) == doctest::Approx(100 * 2e6 / 0.5e6));
}

TEST_CASE("run_parallel's progress line counts runs, not the helper jobs before them") {
  std::ostringstream line;
  loca::ProgressOptions po;
  po.stream = &line;
  po.label = "study";
  po.total_steps = 3000;
  po.helper_jobs = 2;  // e.g. the two optimal values of a study
  const auto results = loca::run_parallel(
      5, 2,
      [](std::size_t i, std::atomic<std::int64_t>& steps) {
        if (i >= 2) steps.fetch_add(1000);
        return loca::RunResult{};
      },
      po);
  CHECK(results.size() == 5);
  const std::string out = line.str();
  const std::string last = out.substr(out.rfind('\r'));
  CHECK(last.find("study: 3/3 runs, 3.0k/3.0k steps") != std::string::npos);
  CHECK(out.find("/5 runs") == std::string::npos);
  po.helper_jobs = 6;
  CHECK_THROWS_WITH_AS(loca::run_parallel(5, 1, [](std::size_t, std::atomic<std::int64_t>&) { return loca::RunResult{}; }, po),
                       doctest::Contains("more helper jobs than jobs"), loca::Error);
}

TEST_CASE("stats: standard error, phase-end means, verdicts and LoCA regret") {
  const std::vector<double> x{1, 2, 3, 4};
  CHECK(loca::stats::mean(x) == 2.5);
  CHECK(loca::stats::standard_error(x) == doctest::Approx(std::sqrt(5.0 / 3.0 / 4.0)));
  CHECK(loca::stats::standard_error(std::vector<double>{7}) == 0.0);
  std::vector<loca::Evaluation> ev;
  for (int i = 0; i < 10; ++i) ev.push_back({1, i * 10, double(i), 0.5});
  for (int i = 0; i < 4; ++i) ev.push_back({3, 100 + i * 10, 1.0, i < 2 ? 0.0 : 1.0});
  CHECK(loca::stats::phase_end_return(ev, 1, 5) == 7.0);      // mean of 5..9
  CHECK(loca::stats::phase_end_return(ev, 3, 5) == 1.0);      // fewer than 5: all of them
  CHECK(loca::stats::loca_regret(ev, 3, 10) == 20.0);          // (1 + 1 + 0 + 0) * 10
  CHECK(std::isnan(loca::stats::phase_end_return(ev, 2, 5)));
  CHECK(loca::stats::verdict(0.95, 0.91, 0.9) == "adaptive");
  CHECK(loca::stats::verdict(0.95, 0.89, 0.9) == "non-adaptive");
  CHECK(loca::stats::verdict(0.85, 0.99, 0.9) == "no assessment");
  CHECK(loca::stats::verdict(0.85, 0.99, 0.8) == "adaptive");
  CHECK(loca::stats::single_phase_verdict(0.92, 0.9) == "near-optimal");
  CHECK(loca::stats::single_phase_verdict(0.89, 0.9) == "not near-optimal");
  CHECK(loca::stats::single_phase_verdict(std::nan(""), 0.9) == "not near-optimal");
  CHECK(loca::stats::verdict(std::vector<double>{0.95, 0.5}, 0.9) == "non-adaptive");
  CHECK(loca::stats::verdict(std::vector<double>{0.95}, 0.9) == "near-optimal");
  CHECK(loca::stats::verdict(std::vector<double>{}, 0.9) == "no assessment");
  // A one-phase schedule (the task-B baseline) is judged by that phase, not by the LoCA verdict.
  loca::Schedule one;
  one.phases = {{loca::Task::B, loca::Start::phase3, 100}};
  loca::RunResult r;
  for (int i = 0; i < 5; ++i) r.evaluations.push_back({1, 20 * i, 0.46, std::nan("")});
  const std::vector<const loca::RunResult*> runs{&r};
  const auto optimal = [](loca::Task t) { return t == loca::Task::B ? 0.5 : 1.0; };
  CHECK(loca::summarize("m", runs, one, optimal).verdict == "near-optimal");  // 0.92 of optimal
  CHECK(loca::summarize("m", runs, one, [](loca::Task) { return 0.52; }).verdict == "not near-optimal");
}

TEST_CASE("end to end: mb-1-r adapts, mb-1-c and mb-2-r do not (shortened schedule)") {
  driver::GridworldStudy st;
  st.methods = {"mb-1-r", "mb-1-c", "mb-2-r"};
  st.runs = 3;
  st.seed = 2022;
  st.schedule.phases = loca::loca_phases(40000, 20000, 20000);
  st.schedule.eval_interval = 1000;
  st.schedule.eval_episodes = 50;
  const auto r = driver::run_gridworld_study(st);
  REQUIRE(r.summaries.size() == 3);
  CHECK(r.summaries[0].verdict == "adaptive");
  CHECK(r.summaries[1].verdict == "non-adaptive");
  CHECK(r.summaries[2].verdict == "non-adaptive");
  for (const auto& m : r.summaries) {
    CAPTURE(m.method);
    CHECK(m.fraction[0] > 0.9);
    CHECK(m.fraction[2] > 0.9);
  }
  CHECK(r.summaries[1].fraction[1] < 0.7);
  CHECK(r.summaries[0].loca_regret < r.summaries[1].loca_regret);
}
