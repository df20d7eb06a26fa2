// loca: the experiment driver. One subcommand per domain:
//     loca gridworld [flags]      the tabular experiment of Figure 2 (SPEC Section 2)
// Run `loca <command> --help` for the flags. Usage errors exit with code 2.

#include <cstdio>
#include <iostream>

#include "../loca.hpp"
#include "cli.hpp"

namespace {

const char* const top_help =
    "usage: loca <command> [flags]\n"
    "\n"
    "commands:\n"
    "  gridworld    GridWorldLoCA with mb-1-r, mb-1-c, mb-2-r and Sarsa(lambda): Figure 2 of the paper\n"
    "\n"
    "  loca <command> --help   the flags of a command\n"
    "  loca --version          the version of loca.hpp\n";

/// Writes the outputs a study asked for and prints the table.
void finish_study(const loca::StudyResult& result, cli::OutputFile& csv, cli::OutputFile& json, cli::OutputFile& svg,
                  const std::string& title) {
  loca::io::write_table(std::cout, result);
  if (csv) {
    loca::io::write_csv(csv.stream(), result.runs);
    csv.close();
    std::cout << "learning curves (CSV): " << csv.path() << '\n';
  }
  if (json) {
    loca::io::write_summary_json(json.stream(), result);
    json.close();
    std::cout << "summary (JSON): " << json.path() << '\n';
  }
  if (svg) {
    loca::io::write_svg(svg.stream(), loca::io::study_plot(result, title));
    svg.close();
    std::cout << "plot (SVG): " << svg.path() << '\n';
  }
}

int gridworld(const std::vector<std::string>& args) {
  cli::Parser p("gridworld", "[flags]",
                {{"--method", "M",
                  "mb-1-r|mb-1-c|mb-2-r|sarsa-lambda|all, or a comma-separated list\n(default: all)"},
                 {"--runs", "N", "independent runs per method (default: 10)"},
                 {"--seed", "S", "experiment seed; run r uses streams derived from (S, r) (default: 1)"},
                 {"--threads", "T", "worker threads, 0 = one per hardware thread (default: 0)"},
                 {"--stochasticity", "P", "probability that the action is replaced by a random one\n(default: 0.25)"},
                 {"--trace", "K", "Sarsa(lambda) traces: dutch|accumulating|replacing (default: dutch)"},
                 {"--phase-steps", "N1,N2,N3", "training steps of the three phases (default: 100000,50000,50000)"},
                 {"--eval-interval", "N", "training steps between evaluations (default: 500)"},
                 {"--eval-episodes", "N", "episodes per evaluation (default: 100)"},
                 {"--csv", "FILE", "write the learning curves (one row per evaluation)"},
                 {"--json", "FILE", "write the summary"},
                 {"--svg", "FILE", "write the plot of the learning curves"},
                 {"--quiet", "", "no progress line on stderr"}});
  if (!p.parse(args)) return 0;
  loca::GridworldStudy st;
  if (auto v = p.get("--method")) {
    if (*v != "all") {
      st.methods.clear();
      for (const auto& m : cli::split_list("--method", *v))
        st.methods.push_back(cli::parse_choice("--method", m, {"mb-1-r", "mb-1-c", "mb-2-r", "sarsa-lambda", "all"}));
      if (std::find(st.methods.begin(), st.methods.end(), "all") != st.methods.end()) st.methods = loca::gridworld_methods();
    }
  }
  if (auto v = p.get("--runs")) st.runs = static_cast<int>(cli::parse_integer("--runs", *v, 1, 100000));
  if (auto v = p.get("--seed")) st.seed = cli::parse_unsigned("--seed", *v);
  if (auto v = p.get("--threads")) st.threads = static_cast<int>(cli::parse_integer("--threads", *v, 0, 1024));
  if (auto v = p.get("--stochasticity")) st.stochasticity = cli::parse_real("--stochasticity", *v, 0.0, 1.0);
  if (auto v = p.get("--trace")) {
    const auto t = cli::parse_choice("--trace", *v, {"dutch", "accumulating", "replacing"});
    st.sarsa.trace = t == "dutch" ? loca::Trace::dutch : t == "accumulating" ? loca::Trace::accumulating
                                                                              : loca::Trace::replacing;
  }
  if (auto v = p.get("--phase-steps")) {
    const auto parts = cli::split_list("--phase-steps", *v);
    if (parts.size() != 3) cli::fail("flag '--phase-steps' needs three numbers N1,N2,N3, got '" + *v + "'");
    std::vector<long long> n;
    for (const auto& s : parts) n.push_back(cli::parse_integer("--phase-steps", s, 1, 1000000000000LL));
    st.schedule.phases = loca::loca_phases(n[0], n[1], n[2]);
  }
  if (auto v = p.get("--eval-interval"))
    st.schedule.eval_interval = cli::parse_integer("--eval-interval", *v, 1, 1000000000000LL);
  if (auto v = p.get("--eval-episodes"))
    st.schedule.eval_episodes = static_cast<int>(cli::parse_integer("--eval-episodes", *v, 1, 1000000));
  cli::OutputFile csv, json, svg;
  if (auto v = p.get("--csv")) csv = cli::OutputFile("--csv", *v);
  if (auto v = p.get("--json")) json = cli::OutputFile("--json", *v);
  if (auto v = p.get("--svg")) svg = cli::OutputFile("--svg", *v);

  std::printf("GridWorldLoCA %dx%d, stochasticity %g, discount %g; %d runs per method, seed %llu\n",
              loca::GridWorldLoCA::rows, loca::GridWorldLoCA::cols, st.stochasticity, loca::GridWorldLoCA::discount(),
              st.runs, static_cast<unsigned long long>(st.seed));
  std::fflush(stdout);
  const auto result = loca::run_gridworld_study(st, p.has("--quiet") ? nullptr : &std::cerr);
  std::printf("optimal return (value iteration, 40-step evaluation): task A %.4f, task B %.4f\n", result.optimal_a,
              result.optimal_b);
  std::printf("%zu runs in %.2f s\n\n", result.runs.size(), result.seconds);
  std::fflush(stdout);
  finish_study(result, csv, json, svg, "GridWorldLoCA, stochasticity " + loca::io::number(st.stochasticity));
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  std::vector<std::string> args(argv + 1, argv + argc);
  try {
    if (args.empty() || args[0] == "--help" || args[0] == "-h" || args[0] == "help") {
      std::cout << top_help;
      return args.empty() ? 2 : 0;
    }
    if (args[0] == "--version") {
      std::cout << "loca.hpp " << LOCA_VERSION_STRING << '\n';
      return 0;
    }
    const std::string command = args[0];
    args.erase(args.begin());
    if (command == "gridworld") return gridworld(args);
    cli::fail("unknown command '" + command + "' (allowed: gridworld)");
  } catch (const cli::UsageError& e) {
    std::cerr << "loca: " << e.message << "\n(run 'loca --help' or 'loca <command> --help')\n";
    return 2;
  } catch (const loca::Error& e) {
    std::cerr << "loca: " << e.what() << '\n';
    return 2;
  } catch (const std::exception& e) {
    std::cerr << "loca: error: " << e.what() << '\n';
    return 1;
  }
}
