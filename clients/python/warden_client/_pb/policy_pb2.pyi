from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Branch(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    BRANCH_UNSPECIFIED: _ClassVar[Branch]
    BRANCH_NONE: _ClassVar[Branch]
    BRANCH_REWARD: _ClassVar[Branch]
    BRANCH_TRADEOFF: _ClassVar[Branch]
    BRANCH_COST: _ClassVar[Branch]
BRANCH_UNSPECIFIED: Branch
BRANCH_NONE: Branch
BRANCH_REWARD: Branch
BRANCH_TRADEOFF: Branch
BRANCH_COST: Branch

class ActOptions(_message.Message):
    __slots__ = ("seed", "candidates", "gate", "return_candidates")
    SEED_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    GATE_FIELD_NUMBER: _ClassVar[int]
    RETURN_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    seed: int
    candidates: int
    gate: str
    return_candidates: bool
    def __init__(self, seed: _Optional[int] = ..., candidates: _Optional[int] = ..., gate: _Optional[str] = ..., return_candidates: _Optional[bool] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("policy", "observation", "options")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    policy: str
    observation: _containers.RepeatedScalarFieldContainer[float]
    options: ActOptions
    def __init__(self, policy: _Optional[str] = ..., observation: _Optional[_Iterable[float]] = ..., options: _Optional[_Union[ActOptions, _Mapping]] = ...) -> None: ...

class Candidate(_message.Message):
    __slots__ = ("action", "q_h")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    Q_H_FIELD_NUMBER: _ClassVar[int]
    action: _containers.RepeatedScalarFieldContainer[float]
    q_h: float
    def __init__(self, action: _Optional[_Iterable[float]] = ..., q_h: _Optional[float] = ...) -> None: ...

class ActReply(_message.Message):
    __slots__ = ("action", "branch", "v_h_low", "v_h_up", "q_h", "policy", "latency_us", "seed", "candidates", "gate_branch")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    V_H_LOW_FIELD_NUMBER: _ClassVar[int]
    V_H_UP_FIELD_NUMBER: _ClassVar[int]
    Q_H_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    LATENCY_US_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    GATE_BRANCH_FIELD_NUMBER: _ClassVar[int]
    action: _containers.RepeatedScalarFieldContainer[float]
    branch: str
    v_h_low: float
    v_h_up: float
    q_h: float
    policy: str
    latency_us: int
    seed: int
    candidates: _containers.RepeatedCompositeFieldContainer[Candidate]
    gate_branch: Branch
    def __init__(self, action: _Optional[_Iterable[float]] = ..., branch: _Optional[str] = ..., v_h_low: _Optional[float] = ..., v_h_up: _Optional[float] = ..., q_h: _Optional[float] = ..., policy: _Optional[str] = ..., latency_us: _Optional[int] = ..., seed: _Optional[int] = ..., candidates: _Optional[_Iterable[_Union[Candidate, _Mapping]]] = ..., gate_branch: _Optional[_Union[Branch, str]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class ActBatchRequest(_message.Message):
    __slots__ = ("policy", "observations", "options")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    policy: str
    observations: _containers.RepeatedCompositeFieldContainer[Observation]
    options: ActOptions
    def __init__(self, policy: _Optional[str] = ..., observations: _Optional[_Iterable[_Union[Observation, _Mapping]]] = ..., options: _Optional[_Union[ActOptions, _Mapping]] = ...) -> None: ...

class ActBatchReply(_message.Message):
    __slots__ = ("replies",)
    REPLIES_FIELD_NUMBER: _ClassVar[int]
    replies: _containers.RepeatedCompositeFieldContainer[ActReply]
    def __init__(self, replies: _Optional[_Iterable[_Union[ActReply, _Mapping]]] = ...) -> None: ...
