// The header as a document: its table of contents matches its banners, and it cites nothing
// that does not ship with it.
#include <doctest/doctest.h>

#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace {

std::vector<std::string> lines_of(const char* path) {
  std::ifstream f(path);
  REQUIRE(f);
  std::vector<std::string> out;
  for (std::string line; std::getline(f, line);) out.push_back(line);
  return out;
}

}  // namespace

TEST_CASE("the prelude's table of contents lists every banner, in order") {
  const auto lines = lines_of(LOCA_HEADER_PATH);
  std::vector<std::string> banners, toc;
  bool in_toc = false;
  for (const auto& l : lines) {
    if (l.rfind("// == ", 0) == 0) {
      const auto end = l.find(" =", 6);
      REQUIRE(end != std::string::npos);
      banners.push_back(l.substr(6, end - 6));
    }
    if (l.rfind("// TABLE OF CONTENTS", 0) == 0) {
      in_toc = true;
      continue;
    }
    if (in_toc && l.rfind("// EXAMPLE", 0) == 0) in_toc = false;
    // An entry: "//   <banner>  <description>", the banner followed by two spaces or the line's end.
    if (in_toc && l.rfind("//   ", 0) == 0 && l.size() > 5 && l[5] != ' ') {
      const auto gap = l.find("  ", 5);
      toc.push_back(l.substr(5, gap == std::string::npos ? std::string::npos : gap - 5));
    }
  }
  CHECK(banners.size() > 20);
  CHECK(toc == banners);
}

TEST_CASE("the header cites the paper, not working documents that do not ship") {
  const auto lines = lines_of(LOCA_HEADER_PATH);
  for (std::size_t i = 0; i < lines.size(); ++i)
    for (const char* word : {"SPEC", "NOTES.md"}) {
      CAPTURE(i + 1);
      CAPTURE(word);
      CHECK(lines[i].find(word) == std::string::npos);
    }
}
