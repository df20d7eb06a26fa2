#!/usr/bin/env bash
# What including loca.hpp costs a user: the CPU time (user + system) to compile a file that
# includes it and defines main, and the teaching example, each divided by the time for a file
# that includes only <Eigen/Dense>. Same compiler and flags, measured alternately, median of
# REPEATS (default 5). Usage: bench/compile_ratio.sh [CXX] (default: g++)
#   compile ratio, header alone: X
#   compile ratio, teaching example: Y
set -euo pipefail
top=$(cd "$(dirname "$0")/.." && pwd)
cxx=${1:-g++}
repeats=${REPEATS:-5}
eigen=$(pkg-config --cflags eigen3 2>/dev/null || echo -I/usr/include/eigen3)
flags="-std=c++20 -O2 $eigen -I$top"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
printf '#include <Eigen/Dense>\nint main() { return 0; }\n' >"$work/eigen.cpp"
printf '#include "loca.hpp"\nint main() { return 0; }\n' >"$work/header.cpp"
cp "$top/examples/teaching_example.cpp" "$work/teaching.cpp"

cpu_seconds() {  # user + system seconds of one compilation of $1
  local TIMEFORMAT='%3U %3S' t
  t=$( { time $cxx $flags -c "$1" -o "$work/out.o" >/dev/null 2>&1; } 2>&1 )
  awk -v t="$t" 'BEGIN { split(t, a, " "); printf "%.3f\n", a[1] + a[2] }'
}
median() { sort -g | awk '{ v[NR] = $1 } END { print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2 }'; }

: >"$work/eigen.t"; : >"$work/header.t"; : >"$work/teaching.t"
for _ in $(seq "$repeats"); do
  for f in eigen header teaching; do cpu_seconds "$work/$f.cpp" >>"$work/$f.t"; done
done
e=$(median <"$work/eigen.t"); h=$(median <"$work/header.t"); t=$(median <"$work/teaching.t")
echo "compiler: $($cxx --version | head -n 1), flags: -std=c++20 -O2, median of $repeats"
echo "compile time, <Eigen/Dense> alone: $e s"
echo "compile time, header alone: $h s"
echo "compile time, teaching example: $t s"
awk -v e="$e" -v h="$h" -v t="$t" 'BEGIN {
  printf "compile ratio, header alone: %.2f (target <= 2.5)\n", h / e
  printf "compile ratio, teaching example: %.2f (target <= 3)\n", t / e }'
