"""A bridge to gymnasium-style environments: serve a Warden policy in an ``env.step`` loop,
record datasets, and evaluate policies in closed loop.

Any environment with gymnasium's API works (``reset(seed=) -> (obs, info)``, ``step(a) -> (obs,
reward, terminated, truncated, info)``); the cost of a step is ``info["cost"]`` (0 when absent),
as in Safety-Gymnasium and Bullet-Safety-Gym. gymnasium itself is not required.
"""
from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from .client import Client, Episode
from .dataset import Written, write_dataset
from .records import Action, Box, Discrete, Space, Transition


class WardenPolicy:
    """A served policy as a callable: ``action = policy(obs)``. Each episode is one
    ``ActStream`` (opened on the first call, closed by :meth:`reset`). With ``seed``, step t of
    an episode is drawn with seed + t, so a rerun gives the same actions."""

    def __init__(self, client: Client, policy: str, *, seed: Optional[int] = None, **options: Any):
        self.client = client
        self.policy = policy
        self.seed = seed
        self.options = options
        self._episode: Optional[Episode] = None
        #: The last step's full answer (branch, V_h, Q_h, latency).
        self.last: Optional[Action] = None
        #: Steps per gate branch, over every episode so far.
        self.branches: Dict[str, int] = {}

    def __call__(self, observation: Any) -> np.ndarray:
        if self._episode is None:
            self._episode = self.client.episode(self.policy, **self.options)
        step = self._episode.steps
        self.last = self._episode.act(observation, None if self.seed is None else self.seed + step)
        self.branches[self.last.branch] = self.branches.get(self.last.branch, 0) + 1
        return self.last.action

    def reset(self, seed: Optional[int] = None) -> None:
        """Ends the current episode; ``seed`` replaces the base seed for the next one."""
        if self._episode is not None:
            self._episode.close()
            self._episode = None
        if seed is not None:
            self.seed = seed

    def close(self) -> None:
        self.reset()


def _space_of(s: Any) -> Space:
    if hasattr(s, "n"):
        return Discrete(int(s.n))
    return Box(np.asarray(s.low, dtype=np.float64).reshape(-1).tolist(),
               np.asarray(s.high, dtype=np.float64).reshape(-1).tolist())


def _flat(x: Any) -> List[float]:
    return np.asarray(x, dtype=np.float64).reshape(-1).tolist()


def run_episode(env: Any, act: Callable[[Any], Any], seed: int,
                max_steps: Optional[int] = None) -> Tuple[List[Transition], float, float]:
    """One episode of ``act`` from ``env.reset(seed=seed)``: its transitions, return and cost."""
    obs, _ = env.reset(seed=seed)
    out: List[Transition] = []
    ret = cost = 0.0
    while True:
        a = act(obs)
        nxt, r, terminated, truncated, info = env.step(a)
        c = float((info or {}).get("cost", 0.0))
        cut = bool(truncated) or (max_steps is not None and len(out) + 1 >= max_steps)
        out.append(Transition(observation=_flat(obs), action=_flat(a), reward=float(r), cost=c,
                              next_observation=_flat(nxt), terminal=bool(terminated),
                              timeout=cut and not terminated))
        ret, cost, obs = ret + float(r), cost + c, nxt
        if terminated or cut:
            return out, ret, cost


def record_episodes(env: Any, behaviour: Callable[[Any], Any], n: int, path: Any, /, *, seed: int = 0,
                    max_steps: Optional[int] = None, observation_space: Optional[Space] = None,
                    action_space: Optional[Space] = None, **metadata: Any) -> Written:
    """Records ``n`` episodes of ``behaviour(obs) -> action`` (episode i from seed + i) into a
    dataset file. The spaces default to the environment's; ``metadata`` goes to
    :func:`~warden_client.write_dataset` (``env``, ``cost_threshold``, ``reward_min``, …; the
    first four parameters are positional, so ``env=`` is the metadata key)."""
    episodes = [run_episode(env, behaviour, seed + i, max_steps)[0] for i in range(n)]
    return write_dataset(
        path, episodes=episodes,
        observation_space=observation_space or _space_of(env.observation_space),
        action_space=action_space or _space_of(env.action_space), **metadata)


@dataclass
class Evaluation:
    returns: List[float]
    costs: List[float]
    lengths: List[int]
    #: DSRL's normalization: (return − reward_min) / (reward_max − reward_min), when given.
    normalized_reward: Optional[float]
    #: Mean episode cost / κ, when ``cost_threshold`` is given.
    normalized_cost: Optional[float]
    #: Steps per gate branch (a :class:`WardenPolicy`); empty for other callables.
    branches: Dict[str, int] = field(default_factory=dict)

    @property
    def return_mean(self) -> float:
        return statistics.fmean(self.returns)

    @property
    def cost_mean(self) -> float:
        return statistics.fmean(self.costs)


def evaluate(env: Any, policy: Callable[[Any], Any], episodes: int, seed: int, *,
             cost_threshold: Optional[float] = None, reward_range: Optional[Tuple[float, float]] = None,
             max_steps: Optional[int] = None) -> Evaluation:
    """Runs ``episodes`` closed-loop episodes, episode i from ``env.reset(seed=seed + i)``; a
    :class:`WardenPolicy` starts a new stream for each."""
    returns, costs, lengths = [], [], []
    before = dict(getattr(policy, "branches", {}))
    for i in range(episodes):
        if isinstance(policy, WardenPolicy):
            policy.reset()
        steps, ret, cost = run_episode(env, policy, seed + i, max_steps)
        lengths.append(len(steps))
        returns.append(ret)
        costs.append(cost)
    if isinstance(policy, WardenPolicy):
        policy.reset()
    branches = {k: v - before.get(k, 0) for k, v in getattr(policy, "branches", {}).items()}
    norm_r = None
    if reward_range is not None:
        lo, hi = reward_range
        norm_r = (statistics.fmean(returns) - lo) / (hi - lo)
    norm_c = statistics.fmean(costs) / cost_threshold if cost_threshold else None
    return Evaluation(returns, costs, lengths, norm_r, norm_c, {k: v for k, v in branches.items() if v})
