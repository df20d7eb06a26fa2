#include "loca.hpp"
#include "loca.hpp"  // a second inclusion is harmless

double odr_b_optimal() { return loca::optimal_return(loca::GridWorldLoCA(), loca::Task::A); }
std::uint64_t odr_b_first_draw() { return loca::Rng::stream(1, 2, loca::Stream::agent).next(); }
