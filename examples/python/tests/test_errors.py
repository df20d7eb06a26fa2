"""Bad input from Python raises loca.Error (a ValueError) with the library's message, and leaves
the environment or experiment as it was; nothing crashes."""

import gc
import re

import numpy as np
import pytest

import loca
from agents import QLearning, RandomAgent


def raises(message):
    return pytest.raises(loca.Error, match=re.escape(message))


def test_error_is_a_value_error():
    assert issubclass(loca.Error, ValueError)


@pytest.mark.parametrize("action, message", [
    ([0.0, float("nan")], "ReacherLoCA::step: the action must be finite"),  # the C++ message
    (np.array([np.inf, 0.0]), "ReacherLoCA::step: the action must be finite"),
    ([0.0, 0.0, 0.0], "ReacherLoCA.step: the action must have shape (2,), got shape (3,)"),
    (np.zeros((1, 2)), "ReacherLoCA.step: the action must have shape (2,), got shape (1, 2)"),
    (0.5, "ReacherLoCA.step: the action must have shape (2,), got shape ()"),
    ("left", "ReacherLoCA.step: the action must be an array of 2 numbers, got 'left'"),
])
def test_reacher_actions(action, message):
    env = loca.ReacherLoCA(observation="pixels")
    env.reset(seed=1)
    before = env.state
    with raises(message):
        env.step(action)
    assert env.state == before and env.steps_in_episode == 0  # a refused action changes nothing
    env.step([1.0, -1.0])


@pytest.mark.parametrize("env, action, message", [
    (loca.GridWorldLoCA(), 4, "GridWorld::step: action must be 0, 1, 2 or 3"),
    (loca.GridWorldLoCA(), -1, "GridWorld::step: action must be 0, 1, 2 or 3"),
    (loca.GridWorldLoCA(), 2 ** 70, "GridWorld::step: action must be 0, 1, 2 or 3"),
    (loca.GridWorldLoCA(), 1.0, "GridWorldLoCA.step: the action must be an integer, got 1.0"),
    (loca.GridWorldLoCA(), None, "GridWorldLoCA.step: the action must be an integer, got None"),
    (loca.MountainCarLoCA(), 3, "MountainCar::step: action must be 0, 1 or 2"),
    (loca.MountainCarLoCA(), np.array([1, 2]), "MountainCarLoCA.step: the action must be an integer"),
])
def test_discrete_actions(env, action, message):
    env.reset(seed=1)
    before = env.state
    with raises(message):
        env.step(action)
    assert env.state == before
    env.step(np.int64(1))  # NumPy integers are integers


@pytest.mark.parametrize("call, message", [
    (lambda e: setattr(e, "task", "C"), "task must be one of A|B, got 'C'"),
    (lambda e: setattr(e, "start", "phase4"), "start must be one of phase1|phase2|phase3|evaluation|top_terminal, "
                                              "got 'phase4'"),
    (lambda e: e.reset(options={"start": "middle"}), "start must be one of phase1|phase2"),
    (lambda e: e.reset(options={"task": 2}), "task must be a string, got 2"),
    (lambda e: e.reset(options={"speed": 1}), "GridWorldLoCA.reset: unknown option 'speed' (the options are task and start)"),
    (lambda e: e.reset(options=["task"]), "GridWorldLoCA.reset: options must be a dict or None"),
    (lambda e: e.reset(seed=-3), "GridWorldLoCA.reset: seed must lie in [0, 2**64), got -3"),
    (lambda e: e.step(0), "GridWorldLoCA.step: no episode is running: call reset() first"),
    (lambda e: setattr(e, "rng", 5), "GridWorldLoCA.rng must be a loca.Rng, got 5"),
])
def test_environment_settings(call, message):
    env = loca.GridWorldLoCA()
    with raises(message):
        call(env)
    assert env.task == "A" and env.start == "phase1"


@pytest.mark.parametrize("make, message", [
    (lambda: loca.GridWorldLoCA(stochasticity=1.5), "GridWorld: stochasticity must lie in [0, 1], got 1.5"),
    (lambda: loca.GridWorldLoCA(stochasticity=float("nan")), "GridWorld: stochasticity must lie in [0, 1], got nan"),
    (lambda: loca.MountainCarLoCA(stochasticity=-0.1), "MountainCar: stochasticity must lie in [0, 1], got -0.1"),
    (lambda: loca.MountainCarLoCA(eval_region="box"), "MountainCarLoCA: eval_region must be one of paper|full, got 'box'"),
    (lambda: loca.ReacherLoCA(observation="rgb"), "ReacherLoCA: observation must be one of state|pixels, got 'rgb'"),
    (lambda: loca.vector.ReacherLoCA(0), "vector.ReacherLoCA: num_envs must be at least 1, got 0"),
])
def test_construction(make, message):
    with raises(message):
        make()


@pytest.mark.parametrize("make, actions, message", [
    (lambda: loca.vector.GridWorldLoCA(3), np.array([0, 1, 4]), "vector.GridWorldLoCA.step: actions[2] must lie in [0, 4), got 4"),
    (lambda: loca.vector.GridWorldLoCA(3), np.array([0.0, 1.0, 2.0]), "the actions must be integers, got dtype float64"),
    (lambda: loca.vector.GridWorldLoCA(3), np.array([0, 1]), "the actions must have shape (3,), got shape (2,)"),
    (lambda: loca.vector.ReacherLoCA(3), np.array([[0, 0], [0, np.nan], [0, 0]]), "actions[1] must be finite"),
    (lambda: loca.vector.ReacherLoCA(3), np.zeros((3, 3)), "the actions must have shape (3, 2), got shape (3, 3)"),
])
def test_vector_actions(make, actions, message):
    envs = make()
    with raises("call reset() first"):
        envs.step(actions)
    first, _ = envs.reset(seed=1)
    with raises(message):
        envs.step(actions)
    again = loca.vector.GridWorldLoCA(3) if isinstance(envs, loca.vector.GridWorldLoCA) else loca.vector.ReacherLoCA(3)
    again.reset(seed=1)
    sample = envs.action_space.sample(loca.Rng(1))
    assert np.array_equal(envs.step(sample)[0], again.step(sample)[0])  # the refused batch changed nothing


@pytest.mark.parametrize("make, message", [
    (lambda: loca.Schedule([loca.Phase("A", "phase1", 0)]), "Schedule: every phase needs a positive number of steps"),
    (lambda: loca.Schedule([], eval_interval=10), "Schedule: at least one phase is needed"),
    (lambda: loca.Schedule(loca.loca_phases(10, 10, 10), eval_interval=0), "Schedule: eval_interval must be positive"),
    (lambda: loca.Phase("C", "phase1", 10), "task must be one of A|B, got 'C'"),
    (lambda: loca.Phase("A", "phase9", 10), "start must be one of phase1|phase2|phase3|evaluation|top_terminal"),
])
def test_schedules(make, message):
    with raises(message):
        make()


def test_schedule_attributes_set_out_of_range():
    schedule = loca.gridworld_schedule()
    schedule.eval_interval = 0
    for call in (schedule.evaluation_points, schedule.evaluation_count,
                 lambda: loca.Experiment(loca.GridWorldLoCA(), QLearning(100, 4, 0.97), schedule)):
        with raises("Schedule: eval_interval must be positive"):
            call()


class Broken(QLearning):
    def __init__(self, failure):
        super().__init__(100, 4, 0.97)
        self.failure = failure
        self.calls = 0

    def act(self, s, rng):
        self.calls += 1
        if self.calls == 7:
            if self.failure == "raise":
                raise ZeroDivisionError("the agent's own bug")
            return {"float": 1.5, "range": 9, "none": None}[self.failure]
        return super().act(s, rng)


@pytest.mark.parametrize("failure, error, message", [
    ("raise", ZeroDivisionError, "the agent's own bug"),
    ("float", loca.Error, "agent.act: the action must be an integer, got 1.5"),
    ("range", loca.Error, "GridWorld::step: action must be 0, 1, 2 or 3"),
    ("none", loca.Error, "agent.act: the action must be an integer, got None"),
])
def test_agent_failures(failure, error, message):
    exp = loca.Experiment(loca.GridWorldLoCA(), Broken(failure), loca.gridworld_schedule())
    with pytest.raises(error, match=re.escape(message)):
        exp.run()
    assert exp.steps == 6
    with raises("loca.Experiment: an earlier step failed"):
        exp.step()


def test_agents_that_are_not_agents():
    env, schedule = loca.GridWorldLoCA(), loca.gridworld_schedule()
    with raises("loca.Experiment: the agent has no method 'observe'"):
        loca.Experiment(env, object.__new__(type("OnlyAct", (), {"act": lambda self, o, r: 0})), schedule)
    with raises("loca.Experiment: env must be a loca.GridWorldLoCA, loca.MountainCarLoCA or loca.ReacherLoCA"):
        loca.Experiment(loca.vector.GridWorldLoCA(2), QLearning(100, 4, 0.97), schedule)
    with raises("loca.Experiment: schedule must be a loca.Schedule or None"):
        loca.Experiment(env, QLearning(100, 4, 0.97), [1, 2])
    with raises("loca.Experiment: seed must lie in [0, 2**64), got -1"):
        loca.Experiment(env, QLearning(100, 4, 0.97), schedule, seed=-1)

    class NoPolicy(QLearning):
        def evaluation_policy(self):
            return 3

    with raises("the evaluation policy must be callable as policy(observation, rng) -> action, got 3"):
        loca.Experiment(env, NoPolicy(100, 4, 0.97), schedule).step()  # the first step evaluates


def test_summaries():
    env = loca.GridWorldLoCA()
    short = loca.Schedule(loca.loca_phases(100, 100, 100), eval_interval=50, eval_episodes=2)
    exp = loca.Experiment(env, QLearning(100, 4, 0.97), short)
    with raises("loca.summarize: an experiment is not done"):
        exp.summary()
    exp.run()
    with raises("loca.summarize: optimal must be two positive numbers (task A, task B), got (1.0, -2.0)"):
        exp.summary(optimal=(1.0, -2.0))
    with raises("loca.summarize: window must be at least 1, got 0"):
        exp.summary(window=0)
    other = loca.Experiment(loca.GridWorldLoCA(stochasticity=0.0), QLearning(100, 4, 0.97), short)
    other.run()
    with raises("loca.summarize: the experiments differ in environment or schedule"):
        loca.summarize([exp, other])
    with raises("loca.summarize: not a loca.Experiment: 3"):
        loca.summarize([exp, 3])
    with raises("oracle_episodes must be at least 1, got 0"):
        loca.optimal_returns(loca.ReacherLoCA(), oracle_episodes=0)
    with raises("grid must lie in [3, 4001], got 100000"):
        loca.optimal_returns(loca.MountainCarLoCA(), grid=100000)


def test_lent_generator_outliving_its_experiment():
    kept = []

    class Keeper(RandomAgent):
        def act(self, obs, rng):
            kept.append(rng)
            return super().act(obs, rng)

    env = loca.GridWorldLoCA()
    exp = loca.Experiment(env, Keeper(env.action_space), loca.Schedule([loca.Phase("A", "phase1", 3)], eval_interval=3,
                                                                        eval_episodes=1))
    exp.run()
    assert kept[0] is kept[-1] and kept[0].lent
    kept[0].uniform()  # the experiment lives: it draws from the agent stream
    del exp
    gc.collect()
    with raises("loca.Rng: this generator was lent by an experiment that no longer exists"):
        kept[0].uniform()


def test_write_png(tmp_path):
    with raises("loca.write_png: the frame must be a uint8 array of shape (height, width, 3), got float64 of shape (4, 4, 3)"):
        loca.write_png(str(tmp_path / "a.png"), np.zeros((4, 4, 3)))
    with raises("loca.write_png: cannot open"):
        loca.write_png(str(tmp_path / "missing" / "a.png"), np.zeros((4, 4, 3), dtype=np.uint8))
    frame = np.zeros((2, 3, 3), dtype=np.uint8)
    frame[1, 2] = (255, 128, 1)
    loca.write_png(str(tmp_path / "b.png"), frame)
    data = (tmp_path / "b.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[16:24] == bytes([0, 0, 0, 3, 0, 0, 0, 2])  # width 3, height 2


def test_bad_options_change_nothing():
    env, envs = loca.GridWorldLoCA(), loca.vector.GridWorldLoCA(2)
    for e in (env, envs):
        with raises("start must be one of"):
            e.reset(options={"task": "B", "start": "nowhere"})
        assert e.task == "A" and e.start == "phase1"


def test_a_step_from_inside_a_step_is_refused():
    class Reentrant(RandomAgent):
        def act(self, obs, rng):
            exp.step()

    env = loca.GridWorldLoCA()
    exp = loca.Experiment(env, Reentrant(env.action_space), loca.gridworld_schedule())
    with raises("loca.Experiment: a step was asked for while the experiment is stepping"):
        exp.step()
    with raises("an earlier step failed"):
        exp.step()


def test_threads_sharing_a_vector_environment():
    # The loop runs without the GIL: a second thread stepping the same environments meanwhile is
    # refused with an error (never a data race), and it does get there (with the GIL held
    # throughout, it never could); environments of their own step side by side.
    import threading

    shared = loca.vector.ReacherLoCA(64, observation="pixels")
    shared.reset(seed=1)
    errors, done = [], []

    def work(envs):
        actions = np.zeros((envs.num_envs, 2))
        for _ in range(100):
            try:
                envs.step(actions)
            except loca.Error as e:
                errors.append(str(e))
        done.append(1)

    threads = [threading.Thread(target=work, args=(shared,)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(done) == 2
    assert errors and all(e == "vector.ReacherLoCA.step: called while another thread is stepping these environments" for e in errors)
    own = [loca.vector.ReacherLoCA(8) for _ in range(2)]
    for e in own:
        e.reset(seed=1)
    threads = [threading.Thread(target=work, args=(e,)) for e in own]
    errors.clear()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and np.array_equal(own[0].step(np.zeros((8, 2)))[0], own[1].step(np.zeros((8, 2)))[0])
