// Shared by the benchmarks: the process's peak resident memory.
#pragma once

#include <fstream>
#include <string>

namespace bench {
/// VmHWM from /proc/self/status in MiB (-1 where the file does not exist).
inline double peak_mib() {
  std::ifstream f("/proc/self/status");
  std::string line;
  while (std::getline(f, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::stod(line.substr(6)) / 1024.0;
  return -1;
}
}  // namespace bench
