"""N environments stepped in one call (Gymnasium's VectorEnv API, "next step" autoreset).

    envs = loca.vector.ReacherLoCA(16, observation="pixels")
    obs, info = envs.reset(seed=1)                       # obs: uint8 (16, 64, 64, 3)
    obs, rewards, terminated, truncated, info = envs.step(actions)   # actions: (16, 2)

Environment i draws from loca.Rng.stream(seed, i, "environment"); the call after the one in
which its episode ended resets it (that call's action for it is ignored, its reward is 0). The
loop over the environments runs in C++ without the GIL.
"""

from ._loca import VectorGridWorldLoCA as GridWorldLoCA
from ._loca import VectorMountainCarLoCA as MountainCarLoCA
from ._loca import VectorReacherLoCA as ReacherLoCA

__all__ = ["GridWorldLoCA", "MountainCarLoCA", "ReacherLoCA"]
