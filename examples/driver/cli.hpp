// Command-line parsing for the `loca` driver: strict flags, readable errors, exit code 2.
#pragma once

#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <iostream>
#include <limits>
#include <map>
#include <memory>
#include <optional>
#include <sstream>
#include <string>
#include <string_view>
#include <vector>

namespace driver::cli {

/// Thrown for every usage error; main() prints it and exits with code 2.
struct UsageError {
  std::string message;
};

[[noreturn]] inline void fail(const std::string& message) { throw UsageError{message}; }

/// `text` with control characters shown as \xHH, so that a flag value holding terminal escape
/// codes is printed, not obeyed (newlines are kept).
inline std::string printable(const std::string& text) {
  std::string out;
  for (const char c : text) {
    const auto u = static_cast<unsigned char>(c);
    if ((u < 0x20 && c != '\n') || u == 0x7f) {
      char buf[8];
      std::snprintf(buf, sizeof buf, "\\x%02x", static_cast<unsigned>(u));
      out += buf;
    } else {
      out += c;
    }
  }
  return out;
}

/// A flag's declaration: its name (with the dashes), the metavariable shown in --help (empty for
/// a switch) and its help text.
struct Flag {
  std::string name, meta, help;
};

/// Flags of one command, parsed from argv. Flags take their value as the next argument or after
/// '='; a flag given twice is an error, as is an unknown flag or a stray positional argument.
class Parser {
 public:
  Parser(std::string command, std::string synopsis, std::vector<Flag> flags)
      : command_(std::move(command)), synopsis_(std::move(synopsis)), flags_(std::move(flags)) {
    flags_.push_back({"--help", "", "print this help and exit"});
  }

  /// Parses args; returns false when --help was given (the help is printed to stdout).
  bool parse(const std::vector<std::string>& args) {
    for (std::size_t i = 0; i < args.size(); ++i) {
      std::string name = args[i], value;
      bool inline_value = false;
      if (name.rfind("--", 0) != 0) fail("unexpected argument '" + name + "' for '" + command_ + "'");
      if (const auto eq = name.find('='); eq != std::string::npos) {
        value = name.substr(eq + 1);
        name = name.substr(0, eq);
        inline_value = true;
      }
      const Flag* flag = find(name);
      if (!flag) fail("unknown flag '" + name + "' for '" + command_ + "'" + suggestion());
      if (name == "--help") {
        std::cout << help();
        return false;
      }
      if (values_.count(name)) fail("flag '" + name + "' given twice");
      if (flag->meta.empty()) {
        if (inline_value) fail("flag '" + name + "' takes no value");
        values_[name] = "";
        continue;
      }
      if (!inline_value) {
        if (i + 1 >= args.size()) fail("flag '" + name + "' needs a value: " + name + " " + flag->meta);
        value = args[++i];
      }
      if (value.empty()) fail("flag '" + name + "' needs a non-empty value: " + name + " " + flag->meta);
      values_[name] = value;
    }
    return true;
  }

  bool has(const std::string& name) const { return values_.count(name) != 0; }
  std::optional<std::string> get(const std::string& name) const {
    const auto it = values_.find(name);
    if (it == values_.end()) return std::nullopt;
    return it->second;
  }

  std::string help() const {
    std::ostringstream os;
    os << "usage: loca " << command_ << ' ' << synopsis_ << "\n\n";
    for (const auto& f : flags_) {
      std::string left = "  " + f.name + (f.meta.empty() ? "" : " " + f.meta);
      if (left.size() < 30) left.resize(30, ' ');
      else left += "\n" + std::string(30, ' ');
      std::string text;
      for (char c : f.help) text += c == '\n' ? "\n" + std::string(30, ' ') : std::string(1, c);
      os << left << text << '\n';
    }
    return os.str();
  }

 private:
  const Flag* find(const std::string& name) const {
    for (const auto& f : flags_)
      if (f.name == name) return &f;
    return nullptr;
  }
  std::string suggestion() const {
    std::string out = " (allowed:";
    for (const auto& f : flags_) out += " " + f.name;
    return out + ")";
  }

  std::string command_, synopsis_;
  std::vector<Flag> flags_;
  std::map<std::string, std::string> values_;
};

inline long long parse_integer(const std::string& flag, const std::string& text, long long lo, long long hi) {
  long long v = 0;
  const auto r = std::from_chars(text.data(), text.data() + text.size(), v);
  if (r.ec != std::errc() || r.ptr != text.data() + text.size() || v < lo || v > hi)
    fail("flag '" + flag + "' needs an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "], got '" +
         text + "'");
  return v;
}

inline std::uint64_t parse_unsigned(const std::string& flag, const std::string& text) {
  std::uint64_t v = 0;
  const auto r = std::from_chars(text.data(), text.data() + text.size(), v);
  if (r.ec != std::errc() || r.ptr != text.data() + text.size())
    fail("flag '" + flag + "' needs a non-negative integer below 2^64, got '" + text + "'");
  return v;
}

inline double parse_real(const std::string& flag, const std::string& text, double lo, double hi,
                         bool open_lo = false) {
  char* end = nullptr;
  const double v = std::strtod(text.c_str(), &end);
  std::ostringstream range;
  range << (open_lo ? "(" : "[") << lo << ", " << hi << "]";
  if (end != text.c_str() + text.size() || !std::isfinite(v) || v < lo || v > hi || (open_lo && v == lo))
    fail("flag '" + flag + "' needs a number in " + range.str() + ", got '" + text + "'");
  return v;
}

/// Any finite number: for a value whose range the library checks (see loca::detail::Range).
inline double parse_number(const std::string& flag, const std::string& text) {
  char* end = nullptr;
  const double v = std::strtod(text.c_str(), &end);
  if (text.empty() || end != text.c_str() + text.size() || !std::isfinite(v))
    fail("flag '" + flag + "' needs a number, got '" + text + "'");
  return v;
}

inline std::string parse_choice(const std::string& flag, const std::string& text,
                                const std::vector<std::string>& allowed) {
  for (const auto& a : allowed)
    if (a == text) return text;
  std::string list;
  for (const auto& a : allowed) list += (list.empty() ? "" : "|") + a;
  fail("flag '" + flag + "' must be one of " + list + ", got '" + text + "'");
}

/// Splits "a,b,c" into its parts (no empty parts allowed).
inline std::vector<std::string> split_list(const std::string& flag, const std::string& text) {
  std::vector<std::string> out;
  std::string part;
  std::istringstream is(text);
  while (std::getline(is, part, ','))
    if (part.empty()) fail("flag '" + flag + "' has an empty item in '" + text + "'");
    else out.push_back(part);
  if (out.empty() || text.back() == ',') fail("flag '" + flag + "' has an empty item in '" + text + "'");
  return out;
}

/// The driver's progress line when stderr is not a terminal. The library rewrites its progress line
/// in place about four times a second ('\r' and the new line); in a file (a long study under
/// nohup, as the README runs Figure 6) every rewrite stays, about 1 MB an hour on a single line
/// that `tail` cannot cut. This filter, put between that line and the file, keeps the line being
/// written and lets through at most one complete line every `every_s` seconds (the newest), each
/// ending in a newline and without the padding meant for the terminal, plus every line that ends
/// itself (the final report). `now` returns seconds; tests pass their own clock.
class ProgressLog : public std::streambuf {
 public:
  ProgressLog(std::ostream& out, double every_s, std::function<double()> now)
      : out_(out), every_(every_s), now_(std::move(now)) {}

 protected:
  int_type overflow(int_type ch) override {
    if (traits_type::eq_int_type(ch, traits_type::eof())) return traits_type::not_eof(ch);
    const char c = traits_type::to_char_type(ch);
    if (c == '\r' || c == '\n') {
      if (c == '\n' || now_() - last_ >= every_) emit();
      line_.clear();
    } else {
      line_ += c;
    }
    return ch;
  }
  int sync() override {
    out_.flush();
    return 0;
  }

 private:
  void emit() {
    const auto end = line_.find_last_not_of(' ');
    if (end == std::string::npos) return;
    out_ << std::string_view(line_).substr(0, end + 1) << '\n' << std::flush;
    last_ = now_();
  }
  std::ostream& out_;
  double every_;
  std::function<double()> now_;
  double last_ = -std::numeric_limits<double>::infinity();
  std::string line_;
};

}  // namespace driver::cli
