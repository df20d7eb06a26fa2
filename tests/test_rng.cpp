// loca::Rng: the generator against an independent transcription of xoshiro256**, streams, and
// the library's distributions.
#include <doctest/doctest.h>

#include <cmath>
#include <set>
#include <sstream>

#include "loca.hpp"

namespace {
// Reference xoshiro256** written from the published algorithm (Blackman and Vigna), independent
// of the library's code: used to check the raw outputs.
struct Xoshiro {
  std::uint64_t s[4];
  static std::uint64_t rotl(std::uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  std::uint64_t next() {
    const std::uint64_t result = rotl(s[1] * 5, 7) * 9, t = s[1] << 17;
    s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl(s[3], 45);
    return result;
  }
};
std::uint64_t splitmix(std::uint64_t& x) {
  std::uint64_t z = (x += 0x9E3779B97F4A7C15ULL);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}
}  // namespace

TEST_CASE("Rng matches xoshiro256** seeded by splitmix64") {
  for (std::uint64_t seed : {0ULL, 1ULL, 12345ULL, 0xFFFFFFFFFFFFFFFFULL}) {
    std::uint64_t x = seed;
    Xoshiro ref{{splitmix(x), splitmix(x), splitmix(x), splitmix(x)}};
    loca::Rng rng(seed);
    for (int i = 0; i < 1000; ++i) REQUIRE(rng.next() == ref.next());
  }
  // The first output from the state {1, 2, 3, 4} of the reference paper's test vector: 11520.
  Xoshiro ref{{1, 2, 3, 4}};
  CHECK(ref.next() == 11520);
}

TEST_CASE("same seed, same numbers; streams differ") {
  loca::Rng a(7), b(7), c(8);
  bool differ = false;
  for (int i = 0; i < 100; ++i) {
    const auto x = a.next();
    CHECK(x == b.next());
    differ = differ || x != c.next();
  }
  CHECK(differ);
  std::set<std::uint64_t> first;
  for (std::uint64_t run = 0; run < 50; ++run)
    for (auto s : {loca::Stream::environment, loca::Stream::agent, loca::Stream::evaluation})
      first.insert(loca::Rng::stream(3, run, s).next());
  CHECK(first.size() == 150);
  const auto s1 = loca::RunStreams::derive(3, 4), s2 = loca::RunStreams::derive(3, 4);
  CHECK(s1.environment == s2.environment);
  CHECK(s1.agent == s2.agent);
  CHECK(!(s1.agent == s1.evaluation));
}

TEST_CASE("uniform lies in [0, 1) with the right mean and variance") {
  loca::Rng rng(1);
  double sum = 0, sq = 0;
  const int n = 200000;
  for (int i = 0; i < n; ++i) {
    const double u = rng.uniform();
    REQUIRE(u >= 0.0);
    REQUIRE(u < 1.0);
    sum += u;
    sq += u * u;
  }
  // Tolerances of about 5 standard errors (0.00065 for the mean, 0.00017 for the variance), absolute:
  // doctest's Approx(x).epsilon(e) allows e * (1 + |x|), far more than e * |x| for small x.
  CHECK(std::abs(sum / n - 0.5) < 0.0035);
  CHECK(std::abs(sq / n - (sum / n) * (sum / n) - 1.0 / 12) < 0.001);
  const double v = rng.uniform(-2.0, 3.0);
  CHECK(v >= -2.0);
  CHECK(v < 3.0);
}

TEST_CASE("integer(n) is unbiased: chi-square over n = 7 and a huge n") {
  loca::Rng rng(2);
  const int n = 7, draws = 70000;
  std::vector<int> count(n, 0);
  for (int i = 0; i < draws; ++i) {
    const int k = rng.integer(n);
    REQUIRE(k >= 0);
    REQUIRE(k < n);
    ++count[static_cast<std::size_t>(k)];
  }
  double chi2 = 0;
  for (int c : count) chi2 += (c - draws / double(n)) * (c - draws / double(n)) / (draws / double(n));
  CHECK(chi2 < 22.5);  // 99.9 % quantile of chi-square with 6 degrees of freedom
  // n close to 2^64 exercises the rejection branch; values stay below n.
  const std::uint64_t big = (1ULL << 63) + 12345;
  for (int i = 0; i < 1000; ++i) CHECK(rng.integer(big) < big);
  CHECK(rng.integer(std::uint64_t{1}) == 0);
}

TEST_CASE("normal has mean 0, variance 1 and the right tails") {
  loca::Rng rng(3);
  const int n = 200000;
  double sum = 0, sq = 0;
  int beyond2 = 0;
  for (int i = 0; i < n; ++i) {
    const double z = rng.normal();
    sum += z;
    sq += z * z;
    beyond2 += std::abs(z) > 2.0 ? 1 : 0;
  }
  CHECK(std::abs(sum / n) < 0.01);
  CHECK(sq / n == doctest::Approx(1.0).epsilon(0.01));
  CHECK(std::abs(beyond2 / double(n) - 0.0455) < 0.0025);  // P(|z| > 2); standard error 0.00047
  CHECK(rng.normal(10.0, 0.0) == 10.0);
}

TEST_CASE("categorical follows its weights and skips zero weights") {
  loca::Rng rng(4);
  const std::vector<double> w{1.0, 0.0, 3.0, 4.0};
  std::vector<int> count(4, 0);
  const int n = 80000;
  for (int i = 0; i < n; ++i) ++count[rng.categorical(w)];
  CHECK(count[1] == 0);
  // Within 5 standard errors of the weights' shares (0.006, 0.0086, 0.0088).
  const auto within = [&](int c, double p) { return std::abs(c / double(n) - p) < 5 * std::sqrt(p * (1 - p) / n); };
  CHECK(within(count[0], 0.125));
  CHECK(within(count[2], 0.375));
  CHECK(within(count[3], 0.5));
  CHECK_THROWS_AS(rng.categorical(std::vector<double>{0.0, 0.0}), loca::Error);
}

TEST_CASE("the generator's state saves and loads, spare normal included") {
  loca::Rng rng(5);
  rng.normal();  // leaves a spare
  std::stringstream ss;
  loca::save_state(ss, rng, "rng");
  loca::Rng back;
  loca::load_state(ss, back, "rng");
  CHECK(back == rng);
  CHECK(back.normal() == rng.normal());
  CHECK(back.next() == rng.next());
}
