#!/usr/bin/env python3
"""Agents written in Python through the LoCA protocol of loca.hpp's three environments.

    cmake -S . -B build && cmake --build build -j2 --target loca_python
    PYTHONPATH=build/examples/python /usr/bin/python3 examples/python/example.py

1. GridWorldLoCA: tabular Q-learning (agents.py) with the paper's schedule (Table A.1), 10 runs,
   beside the same agent written in C++: a seed gives both the same curves.
2. MountainCarLoCA: the same Q-learning on a 20 x 20 grid of cells, phases shortened.
3. ReacherLoCA from pixels: a few frames through the Gymnasium API, saved as PNG; then uniformly
   random actions through the protocol, phases shortened (a baseline: it cannot be near-optimal).

--quick: 2 grid runs, the other schedules shortened further (the test suite runs it so).
"""

import argparse
import os
import time

import numpy as np

try:
    import loca
except ImportError as e:  # the package lives in the build tree
    raise SystemExit(f"{e}: build the module (cmake --build build --target loca_python) and run with "
                     "PYTHONPATH=build/examples/python") from None
from agents import Discretised, QLearning, RandomAgent


def report(title, runs, **optimum):
    """Prints each phase's end as a fraction of the optimal return (± its standard error over
    runs), the verdict and the LoCA regret."""
    s = loca.summarize(runs, **optimum)
    phases = runs[0].schedule.phases

    def cell(i, phase):
        text = f"phase {i + 1} ({phase.task}): {s['fraction'][i]:.3f}"
        if len(runs) > 1:  # the standard error as a fraction of optimal too
            text += f" ± {s['phase_stderr'][i] / s['optimal'][phase.task == 'B']:.3f}"
        return text

    cells = "  ".join(cell(i, phase) for i, phase in enumerate(phases))
    regret = "" if np.isnan(s["loca_regret"]) else f", LoCA regret {s['loca_regret']:.0f}"
    print(f"{title}\n  optimal return: task A {s['optimal'][0]:.4g}, task B {s['optimal'][1]:.4g}")
    print(f"  {cells}  -> {s['verdict']}{regret}")


def gridworld(args):
    env = loca.GridWorldLoCA()  # 4 x 25, stochasticity 0.25, discount 0.97
    schedule, runs = loca.gridworld_schedule(), 2 if args.quick else 10
    t = time.time()
    exps = [loca.Experiment(env, QLearning(100, 4, env.discount), schedule, seed=args.seed, run=r) for r in range(runs)]
    for exp in exps:
        exp.run()
    report(f"GridWorldLoCA, tabular Q-learning in Python, Table A.1's schedule, {runs} runs of seed {args.seed} "
           f"({time.time() - t:.1f} s)", exps)
    same = all(all(np.array_equal(exp.curve()[k], twin[k], equal_nan=True) for k in twin)
               for exp, twin in ((e, loca.testing.qlearning(schedule, args.seed, e.run_index)["curve"]) for e in exps))
    print(f"  the same agent in C++ (loca.testing.qlearning): {'identical curves' if same else 'DIFFERENT curves'}")


def mountaincar(args):
    env = loca.MountainCarLoCA()
    steps = 50000 if args.quick else 500000
    agent = Discretised(lambda n: QLearning(n, 3, env.discount), [-1.2, -0.07], [0.5, 0.07], bins=20)
    t = time.time()
    exp = loca.Experiment(env, agent, loca.mountaincar_schedule(steps), seed=args.seed, run=0)
    exp.run()
    grid = 201 if args.quick else 1001  # the C++ studies' 1001 x 1001 lattice takes about 6 s
    report(f"MountainCarLoCA, Q-learning on 20 x 20 cells in Python, shortened to 2 phases of {steps:,} steps "
           f"(the study's: {loca.mountaincar_schedule().phases[0].steps:,}), seed {args.seed} ({time.time() - t:.1f} s)", [exp], grid=grid)


def reacher(args):
    # The Gymnasium API: a few frames of random actions, saved as PNG.
    env = loca.ReacherLoCA(observation="pixels")
    rng = loca.Rng(args.seed)
    os.makedirs(args.frames, exist_ok=True)
    obs, info = env.reset(seed=args.seed)
    for k in range(61):
        if k % 20 == 0:
            loca.write_png(os.path.join(args.frames, f"reacher_{k:03d}.png"), obs)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample(rng))
    print(f"ReacherLoCA from pixels: frames {obs.shape} {obs.dtype}, 4 of them in "
          f"{os.path.join(os.path.relpath(args.frames), 'reacher_*.png')}")

    # The protocol from pixels, with random actions.
    if args.quick:
        phases, interval, episodes, oracle = (2000, 1000, 1000), 1000, 2, 10
    else:
        phases, interval, episodes, oracle = (10000, 5000, 5000), 5000, 5, 1000
    schedule = loca.Schedule(loca.loca_phases(*phases), eval_interval=interval, eval_episodes=episodes)
    t = time.time()
    exp = loca.Experiment(env, RandomAgent(env.action_space), schedule, seed=args.seed, run=0)
    exp.run()
    study = " / ".join(f"{p.steps:,}" for p in loca.planet_cpu_schedule().phases)
    report(f"ReacherLoCA from pixels, uniformly random actions in Python, shortened to {phases[0]:,} / {phases[1]:,} / "
           f"{phases[2]:,} decisions (planet_cpu_schedule: {study}), {episodes} evaluation episodes, oracle over "
           f"{oracle} starts, seed {args.seed} ({time.time() - t:.1f} s)", [exp], oracle_episodes=oracle)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="shorter schedules (seconds in all)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--frames", default=os.path.join(os.path.dirname(os.path.dirname(loca.__file__)), "frames"),
                        help="folder for the PNG frames (default: frames/ beside the built package)")
    args = parser.parse_args()
    gridworld(args)
    mountaincar(args)
    reacher(args)


if __name__ == "__main__":
    main()
