// Two translation units include loca.hpp (with this one, test_odr_b.cpp): linking them proves
// that the header defines nothing twice.
#include <doctest/doctest.h>

#include "loca.hpp"

double odr_b_optimal();
std::uint64_t odr_b_first_draw();

TEST_CASE("two translation units agree (no ODR clash)") {
  CHECK(loca::optimal_return(loca::GridWorldLoCA(), loca::Task::A) == odr_b_optimal());
  CHECK(loca::Rng::stream(1, 2, loca::Stream::agent).next() == odr_b_first_draw());
  CHECK(std::string(LOCA_VERSION_STRING) == "0.1.0");
  CHECK(LOCA_VERSION == 100);
}
