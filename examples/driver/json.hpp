// json.hpp - the `loca` driver's JSON reader, for the files the driver writes (sweep records,
// summaries). Part of the driver, not of the library.
#ifndef LOCA_DRIVER_JSON_HPP
#define LOCA_DRIVER_JSON_HPP

#include <string>
#include <string_view>
#include <vector>

#include "driver.hpp"

namespace driver {

// == driver::json =============================================================================
//
// A small JSON reader for the files loca.hpp writes (run records, summaries): objects, arrays,
// strings with the usual escapes, numbers, true, false, null. Errors throw loca::Error naming
// the offset.

namespace json {

struct Value {
  enum Kind { null, boolean, number, string, array, object } kind = null;
  bool b = false;
  double n = 0.0;
  std::string s;
  std::vector<Value> items;       ///< array elements, or object member values
  std::vector<std::string> keys;  ///< object member names, one per item

  const Value* find(std::string_view key) const {
    if (kind != object) return nullptr;
    for (std::size_t i = 0; i < keys.size(); ++i)
      if (keys[i] == key) return &items[i];
    return nullptr;
  }
  const Value& at(std::string_view key) const {
    const Value* v = find(key);
    detail::require(v != nullptr, "json: missing key '" + std::string(key) + "'");
    return *v;
  }
  double as_number() const {
    detail::require(kind == number, "json: a number was expected");
    return n;
  }
  const std::string& as_string() const {
    detail::require(kind == string, "json: a string was expected");
    return s;
  }
};

namespace detail_json {
struct Parser {
  std::string_view text;
  std::size_t pos = 0;
  [[noreturn]] void fail(const std::string& what) const {
    throw Error("json: " + what + " at offset " + std::to_string(pos));
  }
  void ws() {
    while (pos < text.size() && (text[pos] == ' ' || text[pos] == '\n' || text[pos] == '\r' || text[pos] == '\t')) ++pos;
  }
  bool eat(char c) {
    ws();
    if (pos < text.size() && text[pos] == c) {
      ++pos;
      return true;
    }
    return false;
  }
  void expect(char c) {
    if (!eat(c)) fail(std::string("'") + c + "' expected");
  }
  Value parse(int depth = 0) {
    if (depth > 64) fail("nesting too deep");
    ws();
    if (pos >= text.size()) fail("unexpected end");
    Value v;
    const char c = text[pos];
    if (c == '{') {
      ++pos;
      v.kind = Value::object;
      if (eat('}')) return v;
      do {
        ws();
        Value key = parse(depth + 1);
        if (key.kind != Value::string) fail("object key must be a string");
        expect(':');
        v.keys.push_back(key.s);
        v.items.push_back(parse(depth + 1));
      } while (eat(','));
      expect('}');
    } else if (c == '[') {
      ++pos;
      v.kind = Value::array;
      if (eat(']')) return v;
      do v.items.push_back(parse(depth + 1));
      while (eat(','));
      expect(']');
    } else if (c == '"') {
      ++pos;
      v.kind = Value::string;
      for (;;) {
        if (pos >= text.size()) fail("unterminated string");
        const char d = text[pos++];
        if (d == '"') break;
        if (d != '\\') {
          v.s += d;
          continue;
        }
        if (pos >= text.size()) fail("unterminated escape");
        const char e = text[pos++];
        switch (e) {
          case 'n': v.s += '\n'; break;
          case 't': v.s += '\t'; break;
          case 'r': v.s += '\r'; break;
          case 'b': v.s += '\b'; break;
          case 'f': v.s += '\f'; break;
          case 'u': {
            if (pos + 4 > text.size()) fail("short \\u escape");
            unsigned code = 0;
            const auto r = std::from_chars(text.data() + pos, text.data() + pos + 4, code, 16);
            if (r.ptr != text.data() + pos + 4) fail("bad \\u escape");
            pos += 4;
            if (code < 0x80) {
              v.s += static_cast<char>(code);
            } else if (code < 0x800) {
              v.s += static_cast<char>(0xC0 | (code >> 6));
              v.s += static_cast<char>(0x80 | (code & 0x3F));
            } else {
              v.s += static_cast<char>(0xE0 | (code >> 12));
              v.s += static_cast<char>(0x80 | ((code >> 6) & 0x3F));
              v.s += static_cast<char>(0x80 | (code & 0x3F));
            }
            break;
          }
          default: v.s += e;
        }
      }
    } else if (text.substr(pos, 4) == "true") {
      pos += 4, v.kind = Value::boolean, v.b = true;
    } else if (text.substr(pos, 5) == "false") {
      pos += 5, v.kind = Value::boolean;
    } else if (text.substr(pos, 4) == "null") {
      pos += 4;
    } else {
      v.kind = Value::number;
      const auto r = std::from_chars(text.data() + pos, text.data() + text.size(), v.n);
      if (r.ec != std::errc() || r.ptr == text.data() + pos) fail("unexpected character");
      pos = static_cast<std::size_t>(r.ptr - text.data());
    }
    return v;
  }
};
}  // namespace detail_json

inline Value parse(std::string_view text) {
  detail_json::Parser p{text};
  Value v = p.parse();
  p.ws();
  if (p.pos != text.size()) p.fail("trailing characters");
  return v;
}

}  // namespace json

}  // namespace driver

#endif
