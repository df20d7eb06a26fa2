"""loca: the LoCA adaptivity benchmark of loca.hpp for agents written in Python.

The three environments of Wan et al., "Towards Evaluating Adaptivity of Model-Based
Reinforcement Learning Methods" (ICML 2022), with the Gymnasium API (without depending on
Gymnasium), and the protocol (Section 2.3 of the paper) driving a Python agent:

    import loca
    env = loca.GridWorldLoCA()
    obs, info = env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step(1)

    exp = loca.Experiment(env, agent, loca.gridworld_schedule(), seed=1, run=0)
    exp.run()
    exp.curve()      # the evaluations: phase, step, mean_return, top_terminal_fraction
    exp.summary()    # phase ends as fractions of optimal, the verdict, the LoCA regret

Every random draw comes from a loca.Rng: the environment's (env.rng), and in an experiment the
run's streams, which an agent is handed at every call. An agent that draws only from them gets,
for a seed, the same curve as its twin written in C++ (examples/python/tests/test_protocol.py).

Bad input raises loca.Error (a ValueError) with the library's message.
"""

from ._loca import (
    Error,
    Experiment,
    GridWorldLoCA,
    MountainCarLoCA,
    Phase,
    ReacherLoCA,
    Rng,
    Schedule,
    __version__,
    dreamerv2_cpu_schedule,
    dreamerv2_pixel_schedule,
    dreamerv2_schedule,
    evaluate_policy,
    gridworld_schedule,
    loca_phases,
    mountaincar_schedule,
    nonlinear_dyna_schedule,
    optimal_returns,
    planet_cpu_schedule,
    planet_pixel_schedule,
    planet_schedule,
    summarize,
    write_png,
)
from . import spaces, vector, testing

__all__ = [
    "Error", "Experiment", "GridWorldLoCA", "MountainCarLoCA", "Phase", "ReacherLoCA", "Rng", "Schedule",
    "dreamerv2_cpu_schedule", "dreamerv2_pixel_schedule", "dreamerv2_schedule", "evaluate_policy", "gridworld_schedule",
    "loca_phases", "mountaincar_schedule", "nonlinear_dyna_schedule", "optimal_returns", "planet_cpu_schedule",
    "planet_pixel_schedule", "planet_schedule",
    "summarize", "write_png", "spaces", "vector", "testing",
]
