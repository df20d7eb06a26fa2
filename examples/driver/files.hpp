// files.hpp - how the `loca` driver writes and guards its files: output files written whole or
// not at all (buffered, then loca::io::write_file_atomically), two outputs refused on one path,
// temporary files of killed processes cleaned up, and a lock per sweep run so that two processes
// never train or write the same run at once.
#ifndef LOCA_DRIVER_FILES_HPP
#define LOCA_DRIVER_FILES_HPP

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#if !defined(_WIN32)
#include <fcntl.h>
#include <signal.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>
#endif

#include "driver.hpp"
#include "cli.hpp"

namespace driver::files {

/// As loca::io::write_file_atomically, with the content written by `write(std::ostream&)`
/// straight into the temporary file, so that a large checkpoint (a paper-configuration agent's
/// replay buffer and networks) is not also held in memory whole. Throws loca::Error naming the path.
template <class Write>
void write_stream_atomically(const std::string& path, Write&& write) {
  namespace df = loca::io::detail_file;
  const bool special = df::is_special_file(path);
  const std::string target = special ? path : df::temporary_path(path);
  const auto fail = [&](int error) {
    if (!special) std::remove(target.c_str());
    throw Error("cannot write '" + path + "': " + (error ? std::strerror(error) : "unknown error"));
  };
  {
    errno = 0;  // a failure that sets none reads "unknown error", not an earlier call's
    std::ofstream f(target, std::ios::binary | std::ios::trunc);
    if (!f) fail(errno);
    try {
      write(f);
    } catch (...) {
      const int error = errno;
      const bool stream_failed = !f;  // a full disk: reported as the file's error
      f.close();
      if (stream_failed) fail(error);
      if (!special) std::remove(target.c_str());
      throw;
    }
    f.flush();
    const int error = errno;
    if (!f) fail(error);
    f.close();
    if (f.fail()) fail(errno);
  }
  if (!special && std::rename(target.c_str(), path.c_str()) != 0) fail(errno);
}

/// Removes the temporary files of write_file_atomically (`<name>.loca-tmp-<pid>-<token>`) in
/// `dir` (and below it, when `recursive`) whose writing process is gone: a process killed while
/// writing leaves one behind. Another live process's are kept; so are all of them where process
/// ids cannot be checked (Windows). Returns how many were removed.
inline std::size_t remove_stale_temporaries(const std::string& dir, bool recursive) {
#if defined(_WIN32)
  (void)dir, (void)recursive;
  return 0;
#else
  namespace fs = std::filesystem;
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) return 0;
  std::size_t removed = 0;
  const auto consider = [&](const fs::directory_entry& e) {
    const std::string name = e.path().filename().string();
    const auto at = name.find(loca::io::temporary_marker);
    if (at == std::string::npos || !e.is_regular_file(ec)) return;
    const char* digits = name.c_str() + at + loca::io::temporary_marker.size();
    char* end = nullptr;
    const long pid = std::strtol(digits, &end, 10);
    if (end == digits || *end != '-' || pid <= 0) return;
    if (pid == static_cast<long>(getpid()) || kill(static_cast<pid_t>(pid), 0) == 0 || errno != ESRCH) return;
    if (fs::remove(e.path(), ec)) ++removed;
  };
  if (recursive) {
    for (auto it = fs::recursive_directory_iterator(dir, ec); !ec && it != fs::recursive_directory_iterator(); it.increment(ec))
      consider(*it);
  } else {
    for (auto it = fs::directory_iterator(dir, ec); !ec && it != fs::directory_iterator(); it.increment(ec)) consider(*it);
  }
  return removed;
#endif
}

/// An output file named by a flag. Its content is collected in memory and written by commit()
/// whole or not at all, so that a run that fails or is killed leaves an earlier file as it was.
/// The constructor checks at once that the file can be written (its folder exists and takes a
/// file), so that a bad path fails before a long run, without truncating anything.
class OutputFile {
 public:
  OutputFile() = default;
  OutputFile(const std::string& flag, const std::string& path) : flag_(flag), path_(path) {
    namespace fs = std::filesystem;
    std::error_code ec;
    if (path.empty()) cli::fail("flag '" + flag + "' needs a file name");
    if (fs::is_directory(path, ec)) cli::fail("flag '" + flag + "': '" + path + "' is a folder, not a file");
    const fs::path parent = fs::path(path).parent_path();
    const std::string folder = parent.empty() ? "." : parent.string();
    if (loca::io::detail_file::is_special_file(path)) {  // a device or pipe: opened as it will be written
      std::FILE* f = std::fopen(path.c_str(), "ab");
      if (!f) cli::fail("flag '" + flag + "': cannot write '" + path + "': " + std::strerror(errno));
      std::fclose(f);
    } else {
      remove_stale_temporaries(folder, false);
      const std::string probe = path + std::string(loca::io::temporary_marker) + std::to_string(loca::io::detail_file::process_id()) + "-probe";
      std::FILE* f = std::fopen(probe.c_str(), "wb");
      if (!f) cli::fail("flag '" + flag + "': cannot write '" + path + "': " + std::strerror(errno));
      std::fclose(f);
      std::remove(probe.c_str());
    }
    buffer_ = std::make_unique<std::ostringstream>(std::ios::binary);
  }
  explicit operator bool() const { return static_cast<bool>(buffer_); }
  std::ostream& stream() { return *buffer_; }
  const std::string& path() const { return path_; }
  const std::string& flag() const { return flag_; }
  /// Writes the content to the file (see loca::io::write_file_atomically); throws loca::Error
  /// naming the path and the system's reason.
  void commit() {
    if (buffer_) loca::io::write_file_atomically(path_, buffer_->str());
  }

 private:
  std::string flag_, path_;
  std::unique_ptr<std::ostringstream> buffer_;
};

/// The output files of one command: two flags naming the same file are refused (exit 2), where
/// the later one would silently replace the other's content.
class Outputs {
 public:
  /// Opens `flag`'s file at `path` (see OutputFile) after checking that no other output has it.
  OutputFile open(const std::string& flag, const std::string& path) {
    namespace fs = std::filesystem;
    std::error_code ec;
    const std::string same = fs::weakly_canonical(fs::absolute(path, ec), ec).string();
    for (const auto& [other_flag, other] : taken_)
      if (other == same)
        cli::fail("flags '" + other_flag + "' and '" + flag + "' name the same file '" + path + "': give each its own");
    taken_.emplace_back(flag, same);
    return OutputFile(flag, path);
  }

 private:
  std::vector<std::pair<std::string, std::string>> taken_;
};

/// An exclusive lock on a sweep run, `<stem>.lock`: held while the run trains and writes its
/// files, released by release() (which removes the file) or by the system when the holder dies
/// (flock). Where flock is missing (Windows) every lock is granted.
class RunLock {
 public:
  RunLock() = default;
  RunLock(const RunLock&) = delete;
  RunLock& operator=(const RunLock&) = delete;
  ~RunLock() { release(); }
  /// Takes the lock at `path` if no live process holds it; false when another one does. Throws
  /// loca::Error when the lock file cannot be made.
  bool try_lock(const std::string& path) {
    release();
#if defined(_WIN32)
    path_ = path;
    return true;
#else
    for (;;) {
      const int fd = ::open(path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
      if (fd < 0) throw loca::Error("cannot create the lock file '" + path + "': " + std::strerror(errno));
      if (flock(fd, LOCK_EX | LOCK_NB) != 0) {
        const int error = errno;
        ::close(fd);
        if (error == EWOULDBLOCK) return false;
        throw loca::Error("cannot lock '" + path + "': " + std::strerror(error));
      }
      // The holder before us may have removed the file after we opened it: then our lock is on
      // a file no one else will see; take the one now at the path instead.
      struct stat held, now;
      if (fstat(fd, &held) == 0 && stat(path.c_str(), &now) == 0 && held.st_ino == now.st_ino && held.st_dev == now.st_dev) {
        fd_ = fd;
        path_ = path;
        return true;
      }
      ::close(fd);
    }
#endif
  }
  /// Removes the lock file and releases the lock (removal first, so that no one takes a lock on
  /// a file about to disappear).
  void release() {
#if !defined(_WIN32)
    if (fd_ >= 0) {
      ::unlink(path_.c_str());
      ::close(fd_);
      fd_ = -1;
    }
#endif
    path_.clear();
  }

 private:
  int fd_ = -1;
  std::string path_;
};

}  // namespace driver::files

#endif
