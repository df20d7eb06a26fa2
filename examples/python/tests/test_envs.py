"""The environments through the Gymnasium API: the same observations as loca::Experiment's
environment for the same seed, the pixels of ReacherLoCA<pixels>, the start distributions, the
rewards and step caps, and the vector form against N single environments."""

import numpy as np
import pytest

import loca


def make(name):
    return {"grid": lambda: loca.GridWorldLoCA(), "car": lambda: loca.MountainCarLoCA(),
            "reacher": lambda: loca.ReacherLoCA(), "pixels": lambda: loca.ReacherLoCA(observation="pixels")}[name]()


def make_vector(name, n):
    return {"grid": lambda: loca.vector.GridWorldLoCA(n), "car": lambda: loca.vector.MountainCarLoCA(n),
            "reacher": lambda: loca.vector.ReacherLoCA(n),
            "pixels": lambda: loca.vector.ReacherLoCA(n, observation="pixels")}[name]()


ENVS = ["grid", "car", "reacher", "pixels"]


@pytest.mark.parametrize("name, shape, dtype", [("grid", (), np.int64), ("car", (2,), np.float64),
                                                ("reacher", (8,), np.float64), ("pixels", (64, 64, 3), np.uint8)])
def test_spaces(name, shape, dtype):
    env = make(name)
    obs, info = env.reset(seed=1)
    assert info == {}
    space = env.observation_space
    assert space.shape == shape and space.dtype == np.dtype(dtype)
    assert space.contains(obs)
    if shape:
        assert obs.shape == shape and obs.dtype == dtype
    else:
        assert isinstance(obs, int)
    rng = loca.Rng(2)
    for _ in range(20):
        assert env.action_space.contains(env.action_space.sample(rng))
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample(rng))
    assert space.contains(obs) and isinstance(reward, float)
    assert isinstance(terminated, bool) and isinstance(truncated, bool)


@pytest.mark.parametrize("name", ENVS)
def test_episodes_are_those_of_the_cpp_experiment(name):
    # loca::Experiment(seed, run 0) steps its environment with the environment stream of run 0 and
    # its agent draws from the agent stream; reset(seed=...) starts the first, a loca.Rng.stream the
    # second: the C++ random agent and a Gymnasium loop then see the same observations, across resets.
    k = 600 if name in ("reacher", "pixels") else 300
    env = make(name)
    schedule = loca.Schedule([loca.Phase("A", "phase1", k + 10)], eval_interval=k + 10, eval_episodes=1)
    cpp = loca.testing.random_agent(env, schedule, seed=5, run=0, record=k)["observations"]
    agent_rng = loca.Rng.stream(5, 0, "agent")
    obs, _ = env.reset(seed=5)
    seen = []
    for _ in range(k):
        seen.append(obs)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample(agent_rng))
        if terminated or truncated:
            obs, _ = env.reset()
    assert len(cpp) == k
    assert all(np.array_equal(a, b) for a, b in zip(seen, cpp))
    assert len({np.asarray(o).tobytes() for o in seen[:50]}) > 10  # the arm (car, agent) moved


def test_pixels_are_the_frames_of_the_pixel_reacher():
    env, state_env = make("pixels"), make("reacher")
    obs, _ = env.reset(seed=3)
    state_env.reset(seed=3)
    rng = loca.Rng(4)
    for _ in range(30):
        q1, q2, _, _ = env.state
        assert np.array_equal(obs, loca.testing.pixel_frame(q1, q2))
        assert np.array_equal(env.render(), obs)
        assert np.array_equal(state_env.render(), obs)  # same seed, same arm
        action = env.action_space.sample(rng)
        obs = env.step(action)[0]
        state_env.step(action)
    assert len(np.unique(obs.reshape(-1, 3), axis=0)) > 4  # floor, walls, targets, arm


@pytest.mark.parametrize("name", ENVS)
def test_observations_are_fresh_arrays(name):
    env = make(name)
    first, _ = env.reset(seed=1)
    second = env.step(env.action_space.sample(loca.Rng(1)))[0]
    if name != "grid":
        assert not np.shares_memory(first, second)
        kept = second.copy()
        second[...] = 0  # the caller owns it
        assert np.array_equal(env.step(env.action_space.sample(loca.Rng(2)))[0].shape, kept.shape)
        assert first.flags.writeable and first.flags.c_contiguous


def test_start_distributions():
    grid, car, arm = make("grid"), make("car"), make("reacher")
    for _ in range(100):
        assert grid.reset(options={"start": "phase2"})[0] % 25 == 24  # the T1-zone, last column
        assert 10 <= grid.reset(options={"start": "top_terminal"})[0] % 25 <= 14
        x, v = car.reset(options={"start": "phase2"})[0]
        assert 0.4 <= x <= 0.5 and 0.0 <= v <= 0.07
        x, v = car.reset(options={"start": "evaluation"})[0]
        assert -0.2 <= x <= -0.1 and -0.01 <= v <= 0.01
        to_t1 = arm.reset(options={"start": "phase2"})[0][4:6]  # T1 - finger
        assert np.hypot(*to_t1) <= 0.1
        assert np.hypot(*arm.reset(options={"start": "evaluation"})[0][4:6]) > 0.1
    assert grid.start == "top_terminal" and car.start == "evaluation"


def test_rewards_and_terminals():
    grid = loca.GridWorldLoCA(stochasticity=0.0)
    for task, reward in [("A", 4.0), ("B", 1.0)]:
        grid.reset(seed=1, options={"task": task, "start": "phase2"})
        assert grid.step(1) == (grid.state, reward, True, False, {"terminal": "T1"})
        assert not grid.running
    grid.reset(options={"start": "evaluation"})
    while grid.state % 25 == 24:
        grid.reset()
    for _ in range(25):
        obs, reward, terminated, truncated, info = grid.step(3)  # left, to T2
        if terminated:
            break
    assert (reward, terminated, info) == (2.0, True, {"terminal": "T2"})


def test_step_caps():
    grid = loca.GridWorldLoCA(stochasticity=0.0)
    for start, cap in [("evaluation", 40), ("phase1", 100)]:
        grid.reset(options={"start": start})
        flags = [grid.step(0)[2:4] for _ in range(cap)]  # up: never a terminal
        assert flags[:-1] == [(False, False)] * (cap - 1) and flags[-1] == (False, True)
    arm = loca.ReacherLoCA()
    arm.reset(seed=2)
    flags = [arm.step([0.5, -0.5])[2:4] for _ in range(500)]
    assert flags[:-1] == [(False, False)] * 499 and flags[-1] == (False, True)
    assert arm.steps_in_episode == 1000
    with pytest.raises(loca.Error, match="no episode is running"):
        arm.step([0.0, 0.0])


def test_seed_and_generator():
    a, b = make("car"), make("car")
    first = a.reset(seed=3)[0]
    b.rng = loca.Rng.stream(3, 0, "environment")
    assert np.array_equal(b.reset()[0], first)
    assert np.array_equal(a.reset(seed=3)[0], first)
    assert not np.array_equal(a.reset()[0], first)
    a.reset(options={"task": "B"})
    assert a.task == "B"


@pytest.mark.parametrize("name", ENVS)
def test_vector_is_n_single_environments(name):
    n, steps = 3, {"grid": 300, "car": 1100}.get(name, 700)
    envs = make_vector(name, n)
    assert envs.num_envs == n and envs.autoreset_mode == "next_step"
    assert envs.observation_space.shape == (n,) + envs.single_observation_space.shape
    singles = [make(name) for _ in range(n)]
    for i, e in enumerate(singles):
        e.rng = loca.Rng.stream(9, i, "environment")
    obs, _ = envs.reset(seed=9)
    expect = [e.reset()[0] for e in singles]
    assert np.array_equal(obs, np.array(expect))
    rng, ended, resets = loca.Rng(1), [False] * n, 0
    for _ in range(steps):
        actions = envs.action_space.sample(rng)
        obs, rewards, terminated, truncated, info = envs.step(actions)
        for i, e in enumerate(singles):
            if ended[i]:  # the next-step autoreset
                o, r, te, tr = e.reset()[0], 0.0, False, False
                ended[i], resets = False, resets + 1
            else:
                o, r, te, tr, inf = e.step(actions[i])
                ended[i] = te or tr
                if "terminal" in inf:
                    assert info["terminal"][i] == ["none", "T1", "T2"].index(inf["terminal"])
            assert np.array_equal(obs[i], o) and (rewards[i], terminated[i], truncated[i]) == (r, te, tr)
    assert resets >= n


def test_vector_sets_task_and_start():
    envs = loca.vector.GridWorldLoCA(4, stochasticity=0.0)
    obs, _ = envs.reset(seed=1, options={"task": "B", "start": "phase2"})
    assert envs.task == "B" and envs.start == "phase2" and np.all(obs % 25 == 24)
    _, rewards, terminated, _, info = envs.step(np.ones(4, dtype=np.int64))
    assert np.all(rewards == 1.0) and np.all(terminated) and np.all(info["terminal"] == 1)
