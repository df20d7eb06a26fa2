// Shared by the benchmarks: the process's peak resident memory, and the machine line that every
// benchmark prints first (the README's figures differ between two machines of the same kind by
// 1.2-4.1x, so a figure means little without its processor).
#pragma once

#include <cstdio>
#include <fstream>
#include <string>
#include <thread>

namespace bench {
/// VmHWM from /proc/self/status in MiB (-1 where the file does not exist).
inline double peak_mib() {
  std::ifstream f("/proc/self/status");
  std::string line;
  while (std::getline(f, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::stod(line.substr(6)) / 1024.0;
  return -1;
}

/// The value of the first "key : value" line of /proc/cpuinfo ("?" where there is none).
inline std::string cpuinfo(const std::string& key) {
  std::ifstream f("/proc/cpuinfo");
  std::string line;
  while (std::getline(f, line)) {
    const auto colon = line.find(':');
    if (colon == std::string::npos) continue;
    auto name = line.substr(0, colon);
    while (!name.empty() && (name.back() == ' ' || name.back() == '\t')) name.pop_back();
    if (name == key) return line.substr(colon + (colon + 1 < line.size() ? 2 : 1));
  }
  return "?";
}

/// The vector instructions this binary was compiled for (what Eigen's kernels use).
inline const char* compiled_simd() {
#if defined(__AVX512F__)
  return "AVX-512";
#elif defined(__AVX2__) && defined(__FMA__)
  return "AVX2+FMA";
#elif defined(__AVX__)
  return "AVX";
#elif defined(__SSE2__)
  return "SSE2";
#else
  return "none";
#endif
}

/// Prints "machine: <cpu model> (family F, model M), N hardware threads, compiled for <SIMD>".
inline void print_machine() {
  std::printf("machine: %s (family %s, model %s), %u hardware threads, compiled for %s\n",
              cpuinfo("model name").c_str(), cpuinfo("cpu family").c_str(), cpuinfo("model").c_str(),
              std::thread::hardware_concurrency(), compiled_simd());
}
}  // namespace bench
