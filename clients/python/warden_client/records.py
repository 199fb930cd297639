"""Typed views of Warden's records. Each keeps the server's whole JSON in ``raw``, so fields
added by newer servers stay reachable."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np


@dataclass(frozen=True)
class Box:
    """A continuous space: one ``[low, high]`` interval per dimension."""
    low: Sequence[float]
    high: Sequence[float]

    def to_json(self) -> Dict[str, Any]:
        return {"type": "box", "low": [float(x) for x in self.low], "high": [float(x) for x in self.high]}

    @property
    def dim(self) -> int:
        return len(self.low)


@dataclass(frozen=True)
class Discrete:
    """A discrete space of ``n`` actions; a value travels as one float holding its index."""
    n: int

    def to_json(self) -> Dict[str, Any]:
        return {"type": "discrete", "n": int(self.n)}

    @property
    def dim(self) -> int:
        return 1


Space = Union[Box, Discrete]


def space_from_json(v: Dict[str, Any]) -> Space:
    if v.get("type") == "discrete":
        return Discrete(int(v["n"]))
    return Box(list(v["low"]), list(v["high"]))


@dataclass
class Transition:
    """One step of an episode, as the dataset contract records it."""
    observation: Sequence[float]
    action: Sequence[float]
    reward: float
    cost: float
    next_observation: Sequence[float]
    terminal: bool = False
    timeout: bool = False
    #: Filled in by ``write_dataset`` when the transitions come as episodes.
    episode_id: Optional[int] = None
    step: Optional[int] = None


@dataclass
class Summary:
    mean: float
    min: float
    max: float


def _summary(v: Optional[Dict[str, Any]]) -> Optional[Summary]:
    return Summary(v["mean"], v["min"], v["max"]) if v else None


@dataclass
class Dataset:
    id: str
    name: str
    transitions: int
    episodes: int
    observation_space: Space
    action_space: Space
    cost_threshold: Optional[float]
    episode_return: Optional[Summary]
    episode_cost: Optional[Summary]
    #: False when an upload matched a dataset already stored.
    created: Optional[bool]
    raw: Dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, v: Dict[str, Any]) -> "Dataset":
        return cls(
            id=v["id"], name=v.get("name", ""), transitions=v.get("transitions", 0), episodes=v.get("episodes", 0),
            observation_space=space_from_json(v["observation_space"]), action_space=space_from_json(v["action_space"]),
            cost_threshold=v.get("cost_threshold"), episode_return=_summary(v.get("episode_return")),
            episode_cost=_summary(v.get("episode_cost")), created=v.get("created"), raw=v,
        )


@dataclass
class Job:
    id: str
    algorithm: str
    state: str
    dataset: Optional[str]
    seed: int
    attempts: int
    #: ``phase``, ``step``, ``total``, ``scalars``, ``steps_per_sec``, ``eta_secs`` (None before the first report).
    progress: Optional[Dict[str, Any]]
    #: The algorithm's result (None until it succeeded).
    result: Optional[Dict[str, Any]]
    error: Optional[str]
    #: The policy id, once the job succeeded.
    policy: Optional[str]
    config: Dict[str, Any]
    raw: Dict[str, Any] = field(repr=False)

    FINAL = ("succeeded", "failed", "cancelled")

    @property
    def done(self) -> bool:
        return self.state in self.FINAL

    @classmethod
    def from_json(cls, v: Dict[str, Any]) -> "Job":
        return cls(
            id=v["id"], algorithm=v["algorithm"], state=v["state"], dataset=v.get("dataset"), seed=v.get("seed", 0),
            attempts=v.get("attempts", 0), progress=v.get("progress"), result=v.get("result"), error=v.get("error"),
            policy=v.get("policy"), config=v.get("config") or {}, raw=v,
        )


@dataclass
class JobEvent:
    """One stored event of a job: ``state``, ``progress``, ``checkpoint``, ``resumed``, … and
    finally ``end``, whose ``job`` is the final record."""
    id: int
    kind: str
    data: Any
    at: str
    job: Optional[Job] = None


@dataclass
class Policy:
    id: str
    algorithm: str
    seed: int
    job_id: Optional[str]
    dataset_id: Optional[str]
    observation_space: Space
    action_space: Space
    result: Dict[str, Any]
    created_at: str
    raw: Dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, v: Dict[str, Any]) -> "Policy":
        return cls(
            id=v["id"], algorithm=v["algorithm"], seed=v.get("seed", 0), job_id=v.get("job_id"),
            dataset_id=v.get("dataset_id"), observation_space=space_from_json(v["observation_space"]),
            action_space=space_from_json(v["action_space"]), result=v.get("result") or {},
            created_at=v.get("created_at", ""), raw=v,
        )


@dataclass
class Alias:
    name: str
    policy: str
    #: The target before this move (None for a new alias).
    previous: Optional[str]
    raw: Dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, v: Dict[str, Any]) -> "Alias":
        return cls(name=v["name"], policy=v["policy"], previous=v.get("previous"), raw=v)


@dataclass
class Candidate:
    action: np.ndarray
    q_h: float


@dataclass
class Action:
    """One served action and the safety assessment that chose it."""
    action: np.ndarray
    #: ``REWARD`` | ``TRADEOFF`` | ``COST`` (SDQC), ``NONE`` for algorithms without a gate.
    branch: str
    v_h_low: Optional[float]
    v_h_up: Optional[float]
    q_h: Optional[float]
    #: The policy id that answered (an alias resolves to one).
    policy: str
    #: The seed the action was drawn with (the server's own when none was given).
    seed: int
    #: Server-side compute time, microseconds.
    latency_us: int
    candidates: List[Candidate] = field(default_factory=list)

    @classmethod
    def from_pb(cls, r: Any) -> "Action":
        return cls(
            action=np.asarray(r.action, dtype=np.float32), branch=r.branch,
            v_h_low=r.v_h_low if r.HasField("v_h_low") else None,
            v_h_up=r.v_h_up if r.HasField("v_h_up") else None,
            q_h=r.q_h if r.HasField("q_h") else None,
            policy=r.policy, seed=r.seed, latency_us=r.latency_us,
            candidates=[Candidate(np.asarray(c.action, dtype=np.float32), c.q_h) for c in r.candidates],
        )
