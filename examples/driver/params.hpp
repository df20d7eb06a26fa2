// params.hpp - the driver's side of the library's parameter descriptions (P::fields(),
// loca::for_each_field): each hyperparameter's flag, help with its defaults, parsing, and its
// value as the printout, JSON, checkpoint names and sweep records write it. Nothing here names a
// field but the alias table: a field added to a struct's fields() reaches every one of them.
#ifndef LOCA_DRIVER_PARAMS_HPP
#define LOCA_DRIVER_PARAMS_HPP

#include <algorithm>
#include <array>
#include <functional>
#include <limits>
#include <string>
#include <string_view>
#include <type_traits>
#include <vector>

#include "cli.hpp"
#include "driver.hpp"

namespace driver::params {

/// A flag whose name is not the field's: (struct, field) -> flag.
struct Alias {
  std::string_view owner, field, flag;
};
inline constexpr std::array aliases{Alias{"PlaNetParams", "learning_rate", "--lr"},
                                    Alias{"DreamerV2Params", "model_learning_rate", "--lr"},
                                    Alias{"NonlinearDynaParams", "init", "--net-init"},
                                    Alias{"SarsaParams", "trace", "--trace"}};

/// The flag of field `field` of struct `owner`: "--" and the name with '-' for '_' (after
/// `prefix`, for a command that takes two structs with fields of one name), or its alias.
inline std::string flag_of(std::string_view owner, std::string_view field, std::string_view prefix = "") {
  for (const auto& a : aliases)
    if (a.owner == owner && a.field == field) return std::string(a.flag);
  std::string f = "--" + std::string(prefix) + std::string(field);
  std::replace(f.begin(), f.end(), '_', '-');
  return f;
}
inline std::string flag_of(const FieldInfo& i, std::string_view prefix = "") { return flag_of(i.owner, i.name, prefix); }

/// A value as the printout and checkpoint names write it: numbers shortest, true/false, names.
template <class V>
std::string text(const V& v) {
  if constexpr (std::is_same_v<V, bool>) return v ? "true" : "false";
  else if constexpr (NamedEnum<V>) return to_string(v);
  else if constexpr (std::is_integral_v<V>) return std::to_string(v);
  else return io::number(v);
}
/// A value as JSON: as text() but names quoted and numbers as JSON writes them.
template <class V>
std::string json(const V& v) {
  if constexpr (NamedEnum<V>) return io::json_string(to_string(v));
  else if constexpr (std::is_floating_point_v<V>) return io::json_number(v);
  else return text(v);
}
/// The metavariable of a value's flag in --help.
template <class V>
std::string meta() {
  if constexpr (std::is_same_v<V, bool>) return "true|false";
  else if constexpr (NamedEnum<V>) return enum_names_joined<V>();
  else if constexpr (std::is_integral_v<V>) return "N";
  else return "X";
}
/// Parses the value of `flag` into v. A number's range is the struct's (validate() checks it);
/// what the type cannot hold is refused here.
template <class V>
void parse(const std::string& flag, const std::string& s, V& v) {
  if constexpr (std::is_same_v<V, bool>) {
    v = cli::parse_choice(flag, s, {"true", "false"}) == "true";
  } else if constexpr (NamedEnum<V>) {
    if (const auto e = from_string<V>(s)) v = *e;
    else cli::fail("flag '" + flag + "' must be one of " + enum_names_joined<V>() + ", got '" + s + "'");
  } else if constexpr (std::is_integral_v<V>) {
    constexpr long long hi = std::numeric_limits<V>::max() > 1000000000000000LL ? 1000000000000000LL
                                                                                  : static_cast<long long>(std::numeric_limits<V>::max());
    constexpr long long lo = std::is_signed_v<V> ? -hi : 0;
    v = static_cast<V>(cli::parse_integer(flag, s, lo, hi));
  } else {
    v = static_cast<V>(cli::parse_number(flag, s));
  }
}

/// The value of field `name` of p as text; empty when p has no such field.
template <class P>
std::string value_of(const P& p, std::string_view name) {
  std::string out;
  for_each_field(p, [&](const FieldInfo& i, const auto& v) {
    if (i.name == name) out = text(v);
  });
  return out;
}
/// The defaults of a field over named configurations, for --help: one value when they all agree;
/// for names of two words ("cpu keep"), by the word the value depends on alone ("keep 0, reset
/// 1" or "cpu 16, paper 50") when there is one; else every configuration's.
inline std::string defaults_text(const std::vector<std::pair<std::string, std::string>>& named) {
  if (named.empty()) return "";
  const auto all_same = [&] {
    for (const auto& [name, v] : named)
      if (v != named.front().second) return false;
    return true;
  };
  if (all_same()) return named.front().second;
  const auto word = [](const std::string& name, int k) {
    const auto sp = name.find(' ');
    if (sp == std::string::npos) return k == 0 ? name : std::string();
    return k == 0 ? name.substr(0, sp) : name.substr(sp + 1);
  };
  for (const int k : {1, 0}) {  // the value a function of word k alone?
    std::vector<std::pair<std::string, std::string>> by;
    bool ok = true;
    for (const auto& [name, v] : named) {
      const std::string w = word(name, k);
      const auto it = std::find_if(by.begin(), by.end(), [&](const auto& b) { return b.first == w; });
      if (it == by.end()) by.emplace_back(w, v);
      else ok = ok && it->second == v;
    }
    if (ok && !by.front().first.empty()) {
      std::string out;
      for (const auto& [w, v] : by) out += (out.empty() ? "" : ", ") + w + " " + v;
      return out;
    }
  }
  std::string out;
  for (const auto& [name, v] : named) out += (out.empty() ? "" : ", ") + name + " " + v;
  return out;
}

/// One flag of a command made from fields: its name, the structs' fields it sets and their help.
struct FieldFlag {
  std::string flag, meta, help;
  std::vector<std::string> owners;  ///< the structs (or agents, methods) whose field it sets
};

/// Adds P's fields to `flags` (merging a flag another struct already has): `who` names P for the
/// help ("planet", "sarsa-lambda"; empty: none), `defaults` the configurations whose defaults
/// the help lists, `prefix` goes before every field's name in its flag. Fields in `skip` get no
/// flag (a command's own, or what another flag sets).
template <class P>
void add_fields(std::vector<FieldFlag>& flags, const std::string& who,
                const std::vector<std::pair<std::string, P>>& defaults, std::string_view prefix = "",
                const std::vector<std::string>& skip = {}) {
  const P shown = defaults.empty() ? P{} : defaults.front().second;
  for_each_field(shown, [&](const FieldInfo& i, const auto& v) {
    using V = std::decay_t<decltype(v)>;
    if (std::find(skip.begin(), skip.end(), i.name) != skip.end()) return;
    std::vector<std::pair<std::string, std::string>> named;
    for (const auto& [name, q] : defaults) named.emplace_back(name, value_of(q, i.name));
    const std::string d = defaults.empty() ? text(v) : defaults_text(named);
    const std::string help = (who.empty() ? "" : who + ": ") + i.meaning + " (default: " + d + ")";
    const std::string flag = flag_of(i, prefix);
    for (auto& f : flags)
      if (f.flag == flag) {
        f.help += "\n" + help;
        f.owners.push_back(who);
        return;
      }
    flags.push_back({flag, meta<V>(), help, {who}});
  });
}

/// The cli::Flag declarations of `flags`, their help lines wrapped at `width` characters.
inline std::vector<cli::Flag> declarations(const std::vector<FieldFlag>& flags, std::size_t width = 70) {
  std::vector<cli::Flag> out;
  for (const auto& f : flags) {
    std::string wrapped, line;
    const auto flush = [&] {
      if (!wrapped.empty()) wrapped += '\n';
      wrapped += line;
      line.clear();
    };
    for (std::size_t at = 0; at <= f.help.size();) {
      const std::size_t nl = std::min(f.help.find('\n', at), f.help.size());
      std::string_view part(f.help.data() + at, nl - at);
      while (!part.empty()) {  // words into lines of at most width
        const std::size_t sp = part.find(' ');
        const std::string_view word = part.substr(0, sp);
        if (!line.empty() && line.size() + 1 + word.size() > width) flush();
        if (!line.empty()) line += ' ';
        line += word;
        part = sp == std::string_view::npos ? std::string_view() : part.substr(sp + 1);
      }
      flush();
      at = nl + 1;
    }
    out.push_back({f.flag, f.meta, wrapped});
  }
  return out;
}

/// Sets every field of p whose flag the parser holds; returns the last such flag (empty: none).
template <class P>
std::string apply(const cli::Parser& parser, P& p, std::string_view prefix = "", const std::vector<std::string>& skip = {}) {
  std::string last;
  for_each_field(p, [&](const FieldInfo& i, auto& v) {
    if (std::find(skip.begin(), skip.end(), i.name) != skip.end()) return;
    const std::string flag = flag_of(i, prefix);
    if (const auto s = parser.get(flag)) {
      parse(flag, *s, v);
      last = flag;
    }
  });
  return last;
}

/// Runs `check` (a struct's validate()) and reports what it throws as a usage error: a range
/// error under the flag of the field it names when that flag was given (a check across fields
/// may name one that was not), else under `fallback`, the last flag given.
template <class Check>
void validate(const cli::Parser& parser, Check&& check, const std::string& fallback, std::string_view prefix = "") {
  try {
    check();
  } catch (const ParameterError& e) {
    const std::string flag = flag_of(e.owner(), e.field(), prefix);
    const std::string named = parser.has(flag) || fallback.empty() ? flag : fallback;
    cli::fail("flag '" + named + "': " + e.what());
  } catch (const Error& e) {
    cli::fail((fallback.empty() ? std::string() : "flag '" + fallback + "': ") + e.what());
  }
}

/// "name value, name value, ..." of p's fields (those `keep` admits), lines of at most `width`
/// characters after `indent`, for the printout at the start of a study.
template <class P, class Keep>
std::string listing(const P& p, Keep&& keep, const std::string& indent, std::size_t width = 110) {
  std::string out, line;
  for_each_field(p, [&](const FieldInfo& i, const auto& v) {
    if (!keep(i.name)) return;
    const std::string item = std::string(i.name) + " " + text(v);
    if (!line.empty() && indent.size() + line.size() + 2 + item.size() > width) {
      out += indent + line + ",\n";
      line.clear();
    }
    line += (line.empty() ? "" : ", ") + item;
  });
  if (!line.empty()) out += indent + line + "\n";
  return out;
}

}  // namespace driver::params

#endif
