"""The protocol for Python agents: a Python agent and its C++ twin give the same curve for a seed
(loca::Experiment runs both), the summaries are loca::summarize's, the schedules are the C++
studies', and the agent is called as loca::Experiment calls a C++ agent."""

import math

import numpy as np
import pytest

import loca
from agents import QLearning, RandomAgent


def same_curve(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def test_qlearning_equals_its_cpp_twin_over_the_paper_schedule():
    env, schedule = loca.GridWorldLoCA(), loca.gridworld_schedule()
    exp = loca.Experiment(env, QLearning(100, 4, env.discount), schedule, seed=1, run=0)
    assert exp.run() == 200000 and exp.done
    twin = loca.testing.qlearning(schedule, 1, 0)
    curve = exp.curve()
    assert same_curve(curve, twin["curve"])
    assert len(curve["step"]) == schedule.evaluation_count() == 401
    assert [tuple(p) for p in zip(curve["phase"], curve["step"])] == schedule.evaluation_points()
    summary = exp.summary()
    assert {k: summary[k] for k in twin["summary"]} == twin["summary"]  # loca::summarize's numbers
    assert summary["verdict"] == "non-adaptive" and summary["fraction"][0] >= 0.9 > summary["fraction"][1]


@pytest.mark.parametrize("seed, run, p", [(2, 0, 0.25), (1, 3, 0.25), (7, 1, 0.0)])
def test_qlearning_twins_for_other_seeds_runs_and_grids(seed, run, p):
    schedule = loca.Schedule(loca.loca_phases(4000, 2000, 2000), eval_interval=500, eval_episodes=50,
                             top_terminal_episodes=10)
    env = loca.GridWorldLoCA(stochasticity=p)
    exp = loca.Experiment(env, QLearning(100, 4, env.discount), schedule, seed=seed, run=run)
    exp.run()
    assert same_curve(exp.curve(), loca.testing.qlearning(schedule, seed, run, p)["curve"])


class FirstTie(QLearning):
    """QLearning that breaks ties by the first greedy action instead of at random."""

    def act(self, s, rng):
        if rng.uniform() < self.epsilon:
            return rng.integer(self.actions)
        q = self.q[s]
        return q.index(max(q))


def test_a_different_agent_gives_a_different_curve():
    schedule = loca.Schedule(loca.loca_phases(4000, 2000, 2000), eval_interval=500, eval_episodes=50)
    env = loca.GridWorldLoCA()
    exp = loca.Experiment(env, FirstTie(100, 4, env.discount), schedule)
    exp.run()
    assert not same_curve(exp.curve(), loca.testing.qlearning(schedule, 1, 0)["curve"])


@pytest.mark.parametrize("env", [loca.MountainCarLoCA(), loca.MountainCarLoCA(stochasticity=0.3, eval_region="full"),
                                 loca.ReacherLoCA(), loca.ReacherLoCA(observation="pixels")], ids=repr)
def test_random_agent_equals_its_cpp_twin(env):
    short = env.discount == 1.0  # the reacher: 500 decisions an episode
    phases = (1500, 1000, 1000) if short else (3000, 2000, 2000)
    schedule = loca.Schedule(loca.loca_phases(*phases), eval_interval=500 if short else 1000, eval_episodes=2)
    agent = RandomAgent(env.action_space, record=40)
    exp = loca.Experiment(env, agent, schedule, seed=3, run=1)
    exp.run()
    twin = loca.testing.random_agent(env, schedule, seed=3, run=1, record=40)
    assert same_curve(exp.curve(), twin["curve"])
    assert all(np.array_equal(a, b) for a, b in zip(agent.seen, twin["observations"]))
    assert len(agent.seen) == 40 and np.all(np.isnan(exp.curve()["top_terminal_fraction"]))


def test_default_schedules_are_the_studies():
    q = QLearning(100, 4, 0.97)
    r = RandomAgent(loca.ReacherLoCA().action_space)
    assert repr(loca.Experiment(loca.GridWorldLoCA(), q).schedule) == repr(loca.gridworld_schedule())
    assert repr(loca.Experiment(loca.MountainCarLoCA(), q).schedule) == repr(loca.mountaincar_schedule())
    assert repr(loca.Experiment(loca.ReacherLoCA(), r).schedule) == repr(loca.planet_cpu_schedule())
    assert [p.steps for p in loca.mountaincar_schedule(7).phases] == [7, 7]
    # DreamerV2 from pixels: the CPU schedule with a longer phase 1, the same evaluations.
    cpu, pixels = loca.dreamerv2_cpu_schedule(), loca.dreamerv2_pixel_schedule()
    assert [p.steps for p in pixels.phases] == [250000, 125000, 250000]
    assert (pixels.eval_interval, pixels.eval_episodes) == (cpu.eval_interval, cpu.eval_episodes)
    cpu, pixels = loca.planet_cpu_schedule(), loca.planet_pixel_schedule()
    assert [p.steps for p in pixels.phases] == [350000, 295000, 295000]
    assert (pixels.eval_interval, pixels.eval_episodes) == (cpu.eval_interval, cpu.eval_episodes)
    assert [(p.task, p.start) for p in loca.loca_phases(1, 2, 3)] == [("A", "phase1"), ("B", "phase2"), ("B", "phase3")]


class Recorder:
    """An agent that logs every call the protocol makes."""

    def __init__(self):
        self.log = []
        self.rewards = {}

    def begin_episode(self, obs, rng):
        self.log.append("begin_episode")

    def begin_phase(self, phase, rng):
        self.log.append(f"begin_phase {phase}")

    def act(self, obs, rng):
        self.log.append("act")
        self.last_rng = rng
        return 1  # right: T1 from the T1-zone

    def observe(self, obs, action, reward, next_obs, terminated, truncated, rng):
        self.log.append("observe")
        assert rng is self.last_rng and rng.lent
        self.rewards[reward] = self.rewards.get(reward, 0) + 1

    def evaluation_policy(self):
        self.log.append("evaluation")
        return lambda obs, rng: 1


def test_calls_in_order_and_phases_untold():
    env = loca.GridWorldLoCA(stochasticity=0.0)
    schedule = loca.Schedule([loca.Phase("A", "phase2", 3), loca.Phase("B", "phase2", 2)], eval_interval=10,
                             eval_episodes=1)
    agent = Recorder()
    exp = loca.Experiment(env, agent, schedule)
    exp.step()
    assert agent.log == ["evaluation", "begin_episode", "act", "observe"]
    exp.run()
    assert agent.log[4:] == ["begin_episode", "act", "observe"] * 2 + ["evaluation", "begin_phase 2"] + [
        "begin_episode", "act", "observe"] * 2 + ["evaluation"]
    assert agent.rewards == {4.0: 3, 1.0: 2}  # T1 pays 4 in task A, 1 in task B
    assert exp.phase == 2 and exp.steps == exp.total_steps == 5
    # Evaluations run the policy on a copy of the environment in the phase's task, drawing from the
    # run's evaluation stream alone.
    rng, copy = loca.Rng.stream(1, 0, "evaluation"), loca.GridWorldLoCA(stochasticity=0.0)
    expect = []
    for task in "AAB":
        copy.task = task
        expect.append(loca.evaluate_policy(copy, lambda obs, r: 1, rng, episodes=1))
    assert exp.curve()["mean_return"].tolist() == expect and expect[0] != expect[1]


def test_summary_verdict_and_regret():
    env = loca.GridWorldLoCA()
    schedule = loca.Schedule(loca.loca_phases(3000, 2000, 2000), eval_interval=500, eval_episodes=20,
                             top_terminal_episodes=10)
    runs = [loca.Experiment(env, QLearning(100, 4, env.discount), schedule, seed=4, run=r) for r in range(3)]
    for e in runs:
        e.run()
    s = loca.summarize(runs, optimal=(2.0, 1.0), window=3)
    ends = []
    for e in runs:
        c = e.curve()
        ends.append([c["mean_return"][c["phase"] == p][-3:].mean() for p in (1, 2, 3)])
    ends = np.array(ends)
    assert np.allclose(s["phase_end"], ends.mean(axis=0), rtol=0, atol=1e-14)
    assert np.allclose(s["phase_stderr"], ends.std(axis=0, ddof=1) / np.sqrt(3), rtol=0, atol=1e-14)
    assert np.allclose(s["fraction"], s["phase_end"] / np.array([2.0, 1.0, 1.0]), rtol=0, atol=1e-14)
    regret = [((1 - c["top_terminal_fraction"][c["phase"] == 3]) * 500).sum() for c in (e.curve() for e in runs)]
    assert s["loca_regret"] == pytest.approx(np.mean(regret), abs=1e-9)
    f = s["fraction"]
    assert s["verdict"] == ("no assessment" if f[0] < 0.9 else "adaptive" if f[1] >= 0.9 else "non-adaptive")
    ends = s["phase_end"]
    for optimal, verdict in [((ends[0] / 0.95, ends[1] / 0.5), "non-adaptive"), ((ends[0] / 0.95, ends[1] / 0.92), "adaptive"),
                             ((ends[0] / 0.5, ends[1] / 0.95), "no assessment")]:
        assert loca.summarize(runs, optimal=optimal, window=3)["verdict"] == verdict
    assert s["runs"] == 3 and s["method"] == "python"


def test_optimal_returns_are_the_studies():
    a, b = loca.optimal_returns(loca.GridWorldLoCA())
    assert round(a, 4) == 2.5961 and round(b, 4) == 1.2951  # the README's value iteration
    car_a, car_b = loca.optimal_returns(loca.MountainCarLoCA(), grid=101)
    assert 0 < car_b < car_a < 4
    arm_a, arm_b = loca.optimal_returns(loca.ReacherLoCA(), oracle_episodes=3)
    assert 0 < arm_b < arm_a <= 4000


def test_evaluate_policy_and_streams():
    env = loca.GridWorldLoCA(stochasticity=0.0)
    env.start = "phase2"
    seen = []

    def right(obs, rng):
        seen.append(rng)
        return 1

    rng = loca.Rng(1)
    assert loca.evaluate_policy(env, right, rng, start="phase2", episodes=5) == 4.0
    assert all(r is rng for r in seen)  # the generator passed in
    exp = loca.Experiment(loca.GridWorldLoCA(), QLearning(100, 4, 0.97), seed=8, run=2)
    streams = exp.streams()
    assert streams["agent"] == loca.Rng.stream(8, 2, "agent") and streams["evaluation"] == loca.Rng.stream(8, 2, "evaluation")
