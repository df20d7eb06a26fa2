"""Agents written in Python for the LoCA protocol (loca.Experiment), used by example.py and the tests.

What the protocol asks of an agent:
    act(observation, rng) -> action                  before every training step
    observe(observation, action, reward, next_observation, terminated, truncated, rng)
                                                     after it (learning happens here)
    evaluation_policy() -> policy(observation, rng) -> action
                                                     the frozen greedy policy evaluations run
and, when the agent has them, begin_episode(observation, rng) at every reset and
begin_phase(phase, rng) when phase 2, 3, ... begins. rng is a loca.Rng lent by the experiment:
drawing only from it makes a run depend on the seed alone.
"""

import numpy as np


class QLearning:
    """Tabular Q-learning, epsilon-greedy, ties broken at random, optimistic initial values: the
    agent of examples/teaching_example.cpp, operation for operation, so that a seed gives it the
    curve of its C++ twin (loca.testing.qlearning)."""

    def __init__(self, states, actions, discount, alpha=0.3, epsilon=0.1, initial=4.0):
        self.actions = actions
        self.gamma = discount
        self.alpha = alpha
        self.epsilon = epsilon
        self.q = [[initial] * actions for _ in range(states)]

    def act(self, s, rng):
        if rng.uniform() < self.epsilon:
            return rng.integer(self.actions)
        q = self.q[s]
        best = max(q)
        ties = [a for a in range(self.actions) if q[a] == best]
        return ties[0] if len(ties) == 1 else ties[rng.integer(len(ties))]

    # A terminal's value is 0; a cut episode (truncated) is not a terminal, so it bootstraps.
    def observe(self, s, a, reward, s2, terminated, truncated, rng):
        target = reward if terminated else reward + self.gamma * max(self.q[s2])
        q = self.q[s]
        q[a] += self.alpha * (target - q[a])

    def evaluation_policy(self):
        greedy = []  # frozen now: the greedy actions of every state
        for q in self.q:
            best = max(q)
            greedy.append([a for a in range(self.actions) if q[a] == best])

        def policy(s, rng):
            g = greedy[s]
            return g[0] if len(g) == 1 else g[rng.integer(len(g))]

        return policy


class Discretised:
    """A tabular agent on a continuous observation: each coordinate cut into `bins` equal cells
    between low and high; the cell's index is the state the inner agent sees."""

    def __init__(self, make_agent, low, high, bins):
        self.low = [float(x) for x in low]
        self.scale = [bins / (float(h) - float(l)) for l, h in zip(low, high)]
        self.bins = bins
        self.agent = make_agent(bins ** len(self.low))

    def cell(self, obs):
        index = 0
        for x, lo, scale in zip(obs.tolist(), self.low, self.scale):  # plain floats: faster than NumPy here
            index = index * self.bins + min(max(int((x - lo) * scale), 0), self.bins - 1)
        return index

    def act(self, obs, rng):
        return self.agent.act(self.cell(obs), rng)

    def observe(self, obs, action, reward, next_obs, terminated, truncated, rng):
        self.agent.observe(self.cell(obs), action, reward, self.cell(next_obs), terminated, truncated, rng)

    def evaluation_policy(self):
        policy = self.agent.evaluation_policy()
        return lambda obs, rng: policy(self.cell(obs), rng)


class RandomAgent:
    """Actions drawn uniformly from the action space, in training and in evaluation (the twin of
    loca.testing.random_agent); keeps the first `record` observations it is given."""

    def __init__(self, action_space, record=0):
        self.space = action_space
        self.record = record
        self.seen = []

    def act(self, obs, rng):
        if len(self.seen) < self.record:
            self.seen.append(obs)
        return self.space.sample(rng)

    def observe(self, obs, action, reward, next_obs, terminated, truncated, rng):
        pass

    def evaluation_policy(self):
        return lambda obs, rng: self.space.sample(rng)
