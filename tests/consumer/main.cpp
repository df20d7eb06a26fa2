#include <loca.hpp>

#include <cstdio>

int main() {
  const double a = loca::optimal_return(loca::GridWorldLoCA(), loca::Task::A);
  std::printf("loca %s: optimal return of task A %.4f\n", LOCA_VERSION_STRING, a);
  return a > 2.5 && a < 2.7 ? 0 : 1;
}
