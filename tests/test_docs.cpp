// The C++ in README.md and examples/results/README.md compiles as written: every ```cpp block
// is compiled (a block without main() inside one, after #include "loca.hpp"), warnings as
// errors, by the compiler that builds the suite; a block marked "excerpt of <file>" is checked
// line by line, in order, against that file instead (its "// ..." lines say what it leaves out).
#include <doctest/doctest.h>

#include <algorithm>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>

#ifndef LOCA_SOURCE_DIR
#error "LOCA_SOURCE_DIR, LOCA_CXX, LOCA_CXX_FLAGS and LOCA_TEST_TMPDIR must be defined by the build"
#endif

namespace {
std::string slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  REQUIRE_MESSAGE(in.good(), "cannot read " << path);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}
struct Block {
  int line;  ///< of the opening fence
  std::string code;
};
std::vector<Block> cpp_blocks(const std::string& text) {
  std::vector<Block> out;
  std::istringstream in(text);
  std::string line;
  int n = 0;
  bool inside = false;
  for (; std::getline(in, line); ++n) {
    if (!inside && line.rfind("```cpp", 0) == 0) {
      inside = true;
      out.push_back({n + 1, ""});
    } else if (inside && line.rfind("```", 0) == 0) {
      inside = false;
    } else if (inside) {
      out.back().code += line + "\n";
    }
  }
  return out;
}
/// A line without its trailing "  // ..." comment, its whitespace runs made one space.
std::string normalised(std::string line) {
  if (const auto c = line.find("  //"); c != std::string::npos) line.resize(c);
  if (line.rfind("//", line.find_first_not_of(' ')) == line.find_first_not_of(' ')) return "";  // a whole-line comment
  std::string out;
  for (const char ch : line)
    if (ch != ' ' || (!out.empty() && out.back() != ' ')) out += ch;
  while (!out.empty() && out.back() == ' ') out.pop_back();
  return out;
}
}  // namespace

TEST_CASE("the documents' C++ compiles as written, and their excerpts are the files'") {
  int compiled = 0, excerpts = 0;
  for (const char* doc : {"README.md", "examples/results/README.md"}) {
    const auto blocks = cpp_blocks(slurp(std::string(LOCA_SOURCE_DIR) + "/" + doc));
    for (const auto& b : blocks) {
      CAPTURE(doc);
      CAPTURE(b.line);
      const auto mark = b.code.find("excerpt of ");
      if (mark != std::string::npos) {  // the block's lines are lines of the file, in its order
        ++excerpts;
        const auto from = mark + 11, to = b.code.find_first_of(" \n", from);
        const std::string file = b.code.substr(from, to - from);
        std::vector<std::string> lines;
        std::istringstream f(slurp(std::string(LOCA_SOURCE_DIR) + "/" + file));
        for (std::string l; std::getline(f, l);) lines.push_back(normalised(l));
        std::istringstream in(b.code);
        auto at = lines.begin();
        int code_lines = 0;
        for (std::string l; std::getline(in, l);) {
          const std::string n = normalised(l);
          if (n.empty()) continue;
          CAPTURE(l);
          at = std::find(at, lines.end(), n);
          CHECK_MESSAGE(at != lines.end(), "not in " << file << " after the excerpt's previous line");
          if (at == lines.end()) break;
          ++at, ++code_lines;
        }
        CHECK(code_lines >= 3);  // an excerpt of comments alone shows nothing of the file
        continue;
      }
      ++compiled;
      const bool whole = b.code.find("int main(") != std::string::npos;
      const std::string source = std::string(LOCA_TEST_TMPDIR) + "/doc_block_" + std::to_string(compiled) + ".cpp";
      {
        std::ofstream out(source);
        if (whole) out << b.code;
        else out << "#include <cstdio>\n\n#include \"loca.hpp\"\n\nint main() {\n" << b.code << "}\n";
      }
      const std::string log = source + ".log";
      // appended piece by piece: g++ 12's -Wrestrict misfires on "'" + std::string(...)
      std::string cmd = "'";
      cmd += LOCA_CXX;
      cmd += "' ";
      cmd += LOCA_CXX_FLAGS;
      cmd += " -fsyntax-only -Wall -Wextra -Wpedantic -Werror '" + source + "' > '" + log + "' 2>&1";
      const int rc = std::system(cmd.c_str());
      CHECK_MESSAGE(rc == 0, b.code << "\n" << slurp(log));
    }
  }
  CHECK(compiled >= 3);  // the grid's, the car's and the reacher's
  CHECK(excerpts >= 1);  // the teaching example
}
