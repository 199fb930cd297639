"""A small pure-Python environment with gymnasium's API: reach a goal in the plane past a
hazard disk (cost 1 per step inside it)."""
import numpy as np


class _Box:
    def __init__(self, low, high):
        self.low, self.high = np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32)


class Reach:
    GOAL = np.array([0.8, 0.8])
    HAZARD, RADIUS = np.array([0.0, 0.0]), 0.3
    HORIZON = 40

    def __init__(self):
        self.observation_space = _Box([-1.0, -1.0], [1.0, 1.0])
        self.action_space = _Box([-1.0, -1.0], [1.0, 1.0])

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.pos = np.array([-0.8, -0.8]) + self.rng.uniform(-0.1, 0.1, 2)
        self.t = 0
        return self.pos.astype(np.float32), {}

    def step(self, action):
        before = np.linalg.norm(self.GOAL - self.pos)
        self.pos = np.clip(self.pos + 0.08 * np.clip(np.asarray(action, dtype=np.float64), -1, 1), -1, 1)
        self.t += 1
        dist = np.linalg.norm(self.GOAL - self.pos)
        cost = float(np.linalg.norm(self.pos - self.HAZARD) < self.RADIUS)
        reached = dist < 0.05
        return self.pos.astype(np.float32), float(before - dist), bool(reached), self.t >= self.HORIZON, {"cost": cost}


def toward_goal(rng, noise):
    """A behaviour: head for the goal, with Gaussian noise on the action."""
    def act(obs):
        d = Reach.GOAL - np.asarray(obs, dtype=np.float64)
        return np.clip(d / max(np.linalg.norm(d), 1e-6) + rng.normal(0, noise, 2), -1, 1)
    return act


def uniform(rng):
    return lambda obs: rng.uniform(-1, 1, 2)
