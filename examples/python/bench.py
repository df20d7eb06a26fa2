#!/usr/bin/env python3
"""The cost of the Python boundary: environment steps per second from Python, one environment
(env.step) and N at a time (vector env.step), state and pixel observations, beside the same work
in C++ in the same module (loca.testing.steps_per_second: the environment's step and writing its
observation, without Python); and training steps per second of loca.Experiment driving a Python
agent beside the same agent in C++.

    PYTHONPATH=build/examples/python /usr/bin/python3 examples/python/bench.py [--seconds S]

Prints the machine, then one "<figure>: <number> <unit>" line per figure, each the best of 3 runs
of about S seconds (random actions drawn beforehand).
"""

import argparse
import platform
import time

import numpy as np

try:
    import loca
except ImportError as e:  # the package lives in the build tree
    raise SystemExit(f"{e}: build the module (cmake --build build --target loca_python) and run with "
                     "PYTHONPATH=build/examples/python") from None


def best_rate(run, seconds):
    """The best of 3 rates of run(seconds) -> (work, elapsed)."""
    return max(work / elapsed for work, elapsed in (run(seconds) for _ in range(3)))


def python_single(env, actions):
    def run(seconds):
        env.reset(seed=1)
        n, t0 = 0, time.perf_counter()
        while True:
            for a in actions:
                obs, reward, terminated, truncated, info = env.step(a)
                if terminated or truncated:
                    env.reset()
            n += len(actions)
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds:
                return n, elapsed
    return run


def python_vector(envs, batches):
    def run(seconds):
        envs.reset(seed=1)
        n, t0 = 0, time.perf_counter()
        while True:
            for a in batches:
                envs.step(a)
            n += len(batches) * envs.num_envs
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds:
                return n, elapsed
    return run


def cpp_single(env):
    probe = loca.testing.steps_per_second(env, 2000)

    def run(seconds):
        steps = max(1000, int(probe * seconds))
        t0 = time.perf_counter()
        loca.testing.steps_per_second(env, steps)
        return steps, time.perf_counter() - t0
    return run


class Uniform:
    """The smallest agent: uniform actions (the C++ twin's draws), no learning."""

    def __init__(self, n):
        self.n = n

    def act(self, obs, rng):
        return rng.integer(self.n)

    def observe(self, obs, action, reward, next_obs, terminated, truncated, rng):
        pass

    def evaluation_policy(self):
        return lambda obs, rng: rng.integer(self.n)


def protocol(python, env, seconds):
    def run(_):
        steps = max(10000, int(seconds * (300000 if python else 20000000)))
        schedule = loca.Schedule([loca.Phase("A", "phase1", steps)], eval_interval=steps, eval_episodes=1)
        t0 = time.perf_counter()
        if python:
            loca.Experiment(env, Uniform(4), schedule).run()
        else:
            loca.testing.random_agent(env, schedule, record=0)
        return steps, time.perf_counter() - t0
    return run


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one timed run")
    parser.add_argument("--num-envs", type=int, default=64, help="environments of the vector form")
    args = parser.parse_args()
    s, n = args.seconds, args.num_envs
    model = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    print(f"machine: {model}, Python {platform.python_version()}, NumPy {np.__version__}, one thread")

    rng = loca.Rng(1)
    arm_actions = [rng.uniform(-1.2, 1.2, size=2) for _ in range(1000)]
    arm_batches = [rng.uniform(-1.2, 1.2, size=(n, 2)) for _ in range(20)]
    grid_actions = [rng.integer(4) for _ in range(1000)]
    grid_batches = [rng.integer(4, size=n) for _ in range(20)]
    for observation in ("state", "pixels"):
        env = loca.ReacherLoCA(observation=observation)
        print(f"reacher {observation}, Python env.step: {best_rate(python_single(env, arm_actions), s):.0f} steps/s")
        envs = loca.vector.ReacherLoCA(n, observation=observation)
        print(f"reacher {observation}, Python vector env.step ({n} envs): "
              f"{best_rate(python_vector(envs, arm_batches), s):.0f} steps/s")
        print(f"reacher {observation}, the same step in C++: {best_rate(cpp_single(env), s):.0f} steps/s")
    grid = loca.GridWorldLoCA()
    print(f"gridworld, Python env.step: {best_rate(python_single(grid, grid_actions), s):.0f} steps/s")
    print(f"gridworld, Python vector env.step ({n} envs): "
          f"{best_rate(python_vector(loca.vector.GridWorldLoCA(n), grid_batches), s):.0f} steps/s")
    print(f"gridworld, the same step in C++: {best_rate(cpp_single(grid), s):.0f} steps/s")
    print(f"gridworld, loca.Experiment with a Python agent: {best_rate(protocol(True, grid, s), s):.0f} training steps/s")
    print(f"gridworld, loca.Experiment with the agent in C++: {best_rate(protocol(False, grid, s), s):.0f} training steps/s")


if __name__ == "__main__":
    main()
