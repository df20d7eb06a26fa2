// State files of gigabytes (a replay buffer of whole 64 x 64 x 3 frames; PlaNet and DreamerV2
// store theirs as FrameDiffs, some 40 times smaller), one thread:
//     save: N GiB/s                 loca::save_state into a file
//     load: N GiB/s                 loca::load_state from it (checksum pass, then the members)
//     peak memory of a load: N GiB, R x the buffer
// The buffer is built and saved in a forked child, so that the parent, which loads it, starts
// small and its peak resident memory is the load's alone. Usage: bench_state [GiB, default 1] [folder, default /tmp].
#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>

#include "common.hpp"
#include "loca.hpp"

namespace {

using Frame = std::array<std::uint8_t, 64 * 64 * 3>;
using Replay = loca::EpisodeReplay<Frame, 2>;
constexpr std::size_t frames_per_episode = 501;  // a DreamerV2 episode: 500 decisions and the first frame

double gib(double bytes) { return bytes / double(1ULL << 30); }

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

/// Episodes of random bytes (nothing compresses or repeats) filling about `size` GiB.
Replay make_replay(double size) {
  const auto episodes = static_cast<std::size_t>(size * double(1ULL << 30) / double(frames_per_episode * sizeof(Frame)) + 0.5);
  loca::Rng rng(7);
  Replay r;
  r.episodes.resize(std::max<std::size_t>(episodes, 1));
  for (auto& e : r.episodes) {
    e.observations.resize(frames_per_episode);
    for (auto& f : e.observations)
      for (std::size_t i = 0; i < f.size(); i += 8) {
        const std::uint64_t x = rng.next();
        std::memcpy(f.data() + i, &x, 8);
      }
    e.actions.assign(2 * frames_per_episode, 0.25f);
    e.rewards.assign(frames_per_episode, 1.0f);
  }
  return r;
}

}  // namespace

int main(int argc, char** argv) {
  const double size = argc > 1 ? std::atof(argv[1]) : 1.0;
  const std::string dir = argc > 2 ? argv[2] : "/tmp";
  if (!(size > 0 && size <= 64)) {
    std::fprintf(stderr, "bench_state: the size must be a number of GiB in (0, 64], not '%s'\n", argv[1]);
    return 2;
  }
  bench::print_machine();
  const std::string path = dir + "/bench_state_" + std::to_string(::getpid()) + ".state";
  const double baseline = bench::peak_mib() / 1024.0;

  std::fflush(stdout);
  const pid_t writer = ::fork();  // the buffer is built and saved in a child, so that the loader starts small
  if (writer == 0) {
    const Replay r = make_replay(size);
    std::ofstream f(path, std::ios::binary | std::ios::trunc);
    const auto t0 = std::chrono::steady_clock::now();
    loca::save_state(f, r, "bench replay");
    f.close();
    const double sec = seconds_since(t0);
    const double bytes = static_cast<double>(std::filesystem::file_size(path));
    std::printf("state of a pixel replay buffer: %.2f GiB (%zu episodes of %zu frames of 64 x 64 x 3)\n", gib(bytes),
                r.episodes.size(), frames_per_episode);
    std::printf("save: %.2f GiB/s (%.1f s)\n", gib(bytes) / sec, sec);
    std::fflush(stdout);
    std::_Exit(f ? 0 : 1);
  }
  int status = 0;
  ::waitpid(writer, &status, 0);
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
    std::fprintf(stderr, "bench_state: writing '%s' failed\n", path.c_str());
    std::filesystem::remove(path);
    return 1;
  }
  const double bytes = static_cast<double>(std::filesystem::file_size(path));
  Replay r;
  try {
    std::ifstream f(path, std::ios::binary);
    const auto t0 = std::chrono::steady_clock::now();
    loca::load_state(f, r, "bench replay");
    const double sec = seconds_since(t0);
    std::printf("load: %.2f GiB/s (%.1f s; the file is read twice, first for its checksum)\n", gib(bytes) / sec, sec);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench_state: loading '%s' failed: %s\n", path.c_str(), e.what());
    std::filesystem::remove(path);
    return 1;
  }
  const double peak = bench::peak_mib() / 1024.0 - baseline;
  std::printf("peak memory of a load: %.2f GiB, %.2f x the buffer\n", peak, peak / gib(bytes));
  std::filesystem::remove(path);
  return r.episodes.empty() ? 1 : 0;
}
