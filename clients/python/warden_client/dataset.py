"""Writing datasets in Warden's contract with the official MCAP writer."""
from __future__ import annotations

import json
import math
import os
import pathlib
import tempfile
from dataclasses import dataclass
from typing import Any, Dict, Iterable, Mapping, Optional, Sequence, Union

import numpy as np
from mcap_protobuf.writer import Writer

from ._pb.transition_pb2 import Transition as TransitionPb
from .errors import InvalidArgument
from .records import Box, Discrete, Space, Transition

#: The channel Warden reads transitions from (``datasets.transitions_topic``).
TOPIC = "/warden/transitions"

TransitionLike = Union[Transition, Mapping[str, Any]]


@dataclass
class Written:
    path: pathlib.Path
    transitions: int
    episodes: int


def _space(s: Union[Space, Mapping[str, Any]]) -> Dict[str, Any]:
    if isinstance(s, (Box, Discrete)):
        return s.to_json()
    return dict(s)


def _dim(s: Dict[str, Any]) -> int:
    return 1 if s.get("type") == "discrete" else len(s["low"])


def _field(t: TransitionLike, name: str, default: Any = None) -> Any:
    if isinstance(t, Mapping):
        return t.get(name, default)
    return getattr(t, name, default)


def _vector(t: TransitionLike, name: str, dim: int, where: str) -> list:
    v = _field(t, name)
    if v is None:
        raise InvalidArgument(f"{where}: field `{name}` is missing")
    values = np.asarray(v, dtype=np.float64).reshape(-1).tolist()
    if len(values) != dim:
        raise InvalidArgument(f"{where}: field `{name}`: expected {dim} values, got {len(values)}")
    if not all(math.isfinite(x) for x in values):
        raise InvalidArgument(f"{where}: field `{name}`: not finite: {values}")
    return values


def write_dataset(
    path: Union[str, os.PathLike],
    transitions: Optional[Iterable[TransitionLike]] = None,
    *,
    episodes: Optional[Iterable[Sequence[TransitionLike]]] = None,
    observation_space: Union[Space, Mapping[str, Any]],
    action_space: Union[Space, Mapping[str, Any]],
    env: Union[str, Mapping[str, Any], None] = None,
    cost_threshold: Optional[float] = None,
    reward_min: Optional[float] = None,
    reward_max: Optional[float] = None,
    **metadata: Any,
) -> Written:
    """Writes one dataset file.

    Pass either ``transitions`` (each with its ``episode_id`` and ``step``) or ``episodes`` (lists
    of transitions; ids and steps are numbered here). Transitions are :class:`Transition` or
    mappings with the same keys. Metadata: the two spaces, ``env`` (text or JSON), the per-episode
    ``cost_threshold`` κ, the DSRL reward range, and any further string-valued keys.

    A transition that does not fit the spaces raises :class:`InvalidArgument` naming it; the
    file is written to a temporary name and renamed, so a failure leaves nothing behind.
    """
    if (transitions is None) == (episodes is None):
        raise InvalidArgument("pass exactly one of `transitions` and `episodes`")
    obs_space, act_space = _space(observation_space), _space(action_space)
    meta = {"observation_space": json.dumps(obs_space), "action_space": json.dumps(act_space)}
    if env is not None:
        meta["env"] = env if isinstance(env, str) else json.dumps(env)
    for key, value in (("cost_threshold", cost_threshold), ("reward_min", reward_min), ("reward_max", reward_max)):
        if value is not None:
            meta[key] = repr(float(value))
    meta.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()})

    def numbered() -> Iterable[tuple]:
        if transitions is not None:
            for t in transitions:
                yield _field(t, "episode_id"), _field(t, "step"), t
        else:
            for e, episode in enumerate(episodes):
                for s, t in enumerate(episode):
                    yield e, s, t

    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    count, seen = 0, set()
    try:
        with os.fdopen(fd, "wb") as f, Writer(f) as writer:
            writer.add_metadata("warden.dataset", meta)
            for episode_id, step, t in numbered():
                where = f"transition {count} (episode {episode_id}, step {step})"
                if episode_id is None or step is None:
                    raise InvalidArgument(f"{where}: `episode_id` and `step` are needed with `transitions`")
                cost = float(_field(t, "cost", 0.0))
                if not cost >= 0.0:
                    raise InvalidArgument(f"{where}: field `cost`: must be >= 0, got {cost}")
                msg = TransitionPb(
                    episode_id=int(episode_id), step=int(step),
                    observation=_vector(t, "observation", _dim(obs_space), where),
                    action=_vector(t, "action", _dim(act_space), where),
                    reward=float(_field(t, "reward", 0.0)), cost=cost,
                    next_observation=_vector(t, "next_observation", _dim(obs_space), where),
                    terminal=bool(_field(t, "terminal", False)), timeout=bool(_field(t, "timeout", False)),
                )
                writer.write_message(topic=TOPIC, message=msg, log_time=count, publish_time=count)
                count += 1
                seen.add(int(episode_id))
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return Written(path=path, transitions=count, episodes=len(seen))
