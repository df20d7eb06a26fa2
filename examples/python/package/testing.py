"""C++ references for the package's tests and benchmark (not needed to use the package).

qlearning(schedule, seed, run, stochasticity): the teaching example's tabular Q-learning run by
    loca::Experiment in C++ on GridWorldLoCA: {"curve": ..., "summary": ...}.
random_agent(env, schedule, seed, run, record): uniformly random actions (training and
    evaluation) run by loca::Experiment in C++: {"curve": ..., "observations": the first
    `record` observations the agent was given}.
pixel_frame(q1, q2): ReacherLoCA<pixels>'s observation of the arm at rest at (q1, q2).
steps_per_second(env, steps): what env.step does, without Python, in steps per second.
"""

from ._loca import _testing_pixel_frame as pixel_frame
from ._loca import _testing_qlearning as qlearning
from ._loca import _testing_random_agent as random_agent
from ._loca import _testing_steps_per_second as steps_per_second

__all__ = ["pixel_frame", "qlearning", "random_agent", "steps_per_second"]
