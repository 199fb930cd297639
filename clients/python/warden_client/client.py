"""The Warden client: datasets and jobs over REST, actions and job progress over gRPC."""
from __future__ import annotations

import json
import os
import pathlib
import queue
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import grpc
import numpy as np

from . import errors
from ._pb import job_pb2, job_pb2_grpc, policy_pb2, policy_pb2_grpc
from .dataset import Written, write_dataset
from .records import Action, Alias, Dataset, Job, JobEvent, Policy

Observation = Union[Sequence[float], np.ndarray]
_END = object()


def _grpc_target(addr: str) -> str:
    parsed = urllib.parse.urlparse(addr if "//" in addr else f"//{addr}")
    return parsed.netloc or addr


def _floats(observation: Observation) -> List[float]:
    return np.asarray(observation, dtype=np.float32).reshape(-1).tolist()


class Client:
    """A connection to one Warden server.

    ``url`` is the REST address, ``grpc`` the gRPC one (``host:port``). The token is ``token``,
    else the contents of ``token_file``, else the ``WARDEN_TOKEN`` environment variable; calls
    without one are refused by the server (:class:`~warden_client.errors.Unauthenticated`).
    """

    def __init__(self, url: str = "http://127.0.0.1:8080", grpc: str = "127.0.0.1:50051", *,
                 token: Optional[str] = None, token_file: Union[str, os.PathLike, None] = None,
                 timeout: float = 60.0):
        if token is None and token_file is not None:
            token = pathlib.Path(token_file).read_text().strip()
        if token is None:
            token = os.environ.get("WARDEN_TOKEN")
        self.url = url.rstrip("/")
        self.timeout = timeout
        self._token = token
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = _grpc_channel(_grpc_target(grpc))
        self._policies = policy_pb2_grpc.PolicyServiceStub(self._channel)
        self._jobs = job_pb2_grpc.JobServiceStub(self._channel)

    # -- lifecycle ------------------------------------------------------------------------

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def ready(self) -> bool:
        """Whether the server answers ``/readyz`` with 200."""
        try:
            with urllib.request.urlopen(f"{self.url}/readyz", timeout=self.timeout) as r:
                return r.status == 200
        except (urllib.error.URLError, OSError):
            return False

    # -- REST -----------------------------------------------------------------------------

    def _request(self, method: str, path: str, *, body: Any = None, data: Any = None,
                 headers: Optional[Dict[str, str]] = None) -> Any:
        headers = dict(headers or {})
        if self._token:
            headers["Authorization"] = f"Bearer {self._token}"
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        req = urllib.request.Request(f"{self.url}{path}", data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                raw = r.read()
        except urllib.error.HTTPError as e:
            raise _rest_error(e) from None
        except (urllib.error.URLError, OSError) as e:
            raise errors.Unavailable(f"{method} {self.url}{path}: {e}") from None
        return json.loads(raw) if raw else None

    def _pages(self, path: str, key: str, **query: Any) -> Iterator[Dict[str, Any]]:
        cursor = None
        while True:
            q = {k: v for k, v in query.items() if v is not None}
            if cursor:
                q["cursor"] = cursor
            page = self._request("GET", f"{path}?{urllib.parse.urlencode(q)}" if q else path)
            yield from page[key]
            cursor = page.get("next_cursor")
            if not cursor:
                return

    # -- datasets -------------------------------------------------------------------------

    write_dataset = staticmethod(write_dataset)

    def upload(self, path: Union[str, os.PathLike, Written], name: Optional[str] = None) -> Dataset:
        """Uploads an MCAP file (streamed); answers the stored record (``created`` False when
        the same transitions were already stored)."""
        if isinstance(path, Written):
            path = path.path
        path = pathlib.Path(path)
        query = urllib.parse.urlencode({"name": name or path.stem})
        with open(path, "rb") as f:
            v = self._request("POST", f"/v1/datasets?{query}", data=f,
                              headers={"Content-Length": str(path.stat().st_size),
                                       "Content-Type": "application/octet-stream"})
        return Dataset.from_json(v)

    def datasets(self) -> List[Dataset]:
        return [Dataset.from_json(v) for v in self._pages("/v1/datasets", "datasets")]

    def dataset(self, id: str) -> Dataset:
        return Dataset.from_json(self._request("GET", f"/v1/datasets/{urllib.parse.quote(id)}"))

    # -- jobs -----------------------------------------------------------------------------

    def submit(self, algorithm: str, dataset: Union[str, Dataset, None] = None,
               config: Optional[Mapping[str, Any]] = None, seed: int = 0, *, priority: Optional[int] = None,
               max_attempts: Optional[int] = None, idempotency_key: Optional[str] = None) -> Job:
        """Queues a training (or ``eval``) job; the config is checked before anything is
        queued and echoed back with every default filled in."""
        body: Dict[str, Any] = {"algorithm": algorithm, "config": dict(config or {}), "seed": int(seed)}
        if dataset is not None:
            body["dataset"] = dataset.id if isinstance(dataset, Dataset) else dataset
        for key, value in (("priority", priority), ("max_attempts", max_attempts),
                           ("idempotency_key", idempotency_key)):
            if value is not None:
                body[key] = value
        return Job.from_json(self._request("POST", "/v1/jobs", body=body))

    def job(self, job: Union[str, Job]) -> Job:
        return Job.from_json(self._request("GET", f"/v1/jobs/{_id(job)}"))

    def jobs(self, state: Optional[str] = None, algorithm: Optional[str] = None) -> List[Job]:
        return [Job.from_json(v) for v in self._pages("/v1/jobs", "jobs", state=state, algorithm=algorithm)]

    def cancel(self, job: Union[str, Job]) -> Job:
        return Job.from_json(self._request("POST", f"/v1/jobs/{_id(job)}/cancel"))

    def watch(self, job: Union[str, Job], *, progress: Optional[bool] = None,
              after_event: int = 0) -> Iterator[JobEvent]:
        """The job's events from the start (or after ``after_event``) as they happen, ending
        with ``end`` (whose ``job`` is the final record). ``progress``: a tqdm bar on stderr
        (default: when tqdm is installed)."""
        bar = _progress_bar(progress)
        call = self._jobs.WatchJob(job_pb2.WatchJobRequest(id=_id(job), after_event=after_event),
                                   metadata=self._metadata)
        try:
            for e in call:
                data = json.loads(e.data_json) if e.data_json else None
                event = JobEvent(id=e.id, kind=e.kind, data=data, at=e.at)
                if e.kind == "end" and isinstance(data, dict):
                    event.job = Job.from_json(data)
                if bar is not None:
                    bar.update_from(event)
                yield event
                if e.kind == "end":
                    return
        except grpc.RpcError as err:
            raise errors.from_grpc(err) from None
        finally:
            call.cancel()
            if bar is not None:
                bar.close()

    def wait(self, job: Union[str, Job], *, progress: Optional[bool] = None) -> Job:
        """Follows the job to its end; answers the final record (whatever its state)."""
        for event in self.watch(job, progress=progress):
            if event.job is not None:
                return event.job
        return self.job(job)

    # -- policies -------------------------------------------------------------------------

    def policies(self) -> List[Policy]:
        return [Policy.from_json(v) for v in self._pages("/v1/policies", "policies")]

    def policy(self, policy: str) -> Policy:
        """A policy by id or alias."""
        return Policy.from_json(self._request("GET", f"/v1/policies/{urllib.parse.quote(policy)}"))

    def set_alias(self, name: str, policy: Union[str, Policy]) -> Alias:
        """Points ``name`` at ``policy`` once the policy has loaded (the alias stays where it
        was when it cannot)."""
        target = policy.id if isinstance(policy, Policy) else policy
        v = self._request("PUT", f"/v1/aliases/{urllib.parse.quote(name)}", body={"policy": target})
        return Alias.from_json(v)

    def rollback_alias(self, name: str) -> Alias:
        return Alias.from_json(self._request("POST", f"/v1/aliases/{urllib.parse.quote(name)}/rollback"))

    # -- acting ---------------------------------------------------------------------------

    def act(self, policy: str, observation: Observation, seed: Optional[int] = None, **options: Any) -> Action:
        """One action (``Act``). Options: ``candidates``, ``gate``, ``return_candidates``."""
        req = policy_pb2.ActRequest(policy=policy, observation=_floats(observation),
                                    options=_options(seed, **options))
        try:
            return Action.from_pb(self._policies.Act(req, metadata=self._metadata, timeout=self.timeout))
        except grpc.RpcError as err:
            raise errors.from_grpc(err) from None

    def act_batch(self, policy: str, observations: Sequence[Observation], seed: Optional[int] = None,
                  **options: Any) -> List[Action]:
        """Actions for many observations in one call; a given seed ``s`` is used as s, s+1, …"""
        req = policy_pb2.ActBatchRequest(
            policy=policy, observations=[policy_pb2.Observation(values=_floats(o)) for o in observations],
            options=_options(seed, **options))
        try:
            reply = self._policies.ActBatch(req, metadata=self._metadata, timeout=self.timeout)
        except grpc.RpcError as err:
            raise errors.from_grpc(err) from None
        return [Action.from_pb(r) for r in reply.replies]

    def episode(self, policy: str, **options: Any) -> "Episode":
        """One episode over ``ActStream``: a context manager whose ``act(observation, seed=None)``
        answers each step; the policy named first serves the whole episode."""
        return Episode(self._policies, self._metadata, policy, options)


class Episode:
    """One ``ActStream``: one request per step, one reply per step, in order."""

    def __init__(self, stub: Any, metadata: Any, policy: str, options: Dict[str, Any]):
        self._requests: "queue.Queue[Any]" = queue.Queue()
        self._policy = policy
        self._options = options
        self._replies = stub.ActStream(iter(self._requests.get, _END), metadata=metadata)
        self.steps = 0
        self.branches: Dict[str, int] = {}

    def act(self, observation: Observation, seed: Optional[int] = None) -> Action:
        self._requests.put(policy_pb2.ActRequest(policy=self._policy, observation=_floats(observation),
                                                 options=_options(seed, **self._options)))
        try:
            action = Action.from_pb(next(self._replies))
        except grpc.RpcError as err:
            raise errors.from_grpc(err) from None
        except StopIteration:
            raise errors.Unavailable("the server ended the stream") from None
        self.steps += 1
        self.branches[action.branch] = self.branches.get(action.branch, 0) + 1
        return action

    def close(self) -> None:
        self._requests.put(_END)
        try:
            for _ in self._replies:
                pass
        except grpc.RpcError:
            pass

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _id(job: Union[str, Job]) -> str:
    return urllib.parse.quote(job.id if isinstance(job, Job) else job)


def _options(seed: Optional[int], candidates: Optional[int] = None, gate: Optional[str] = None,
             return_candidates: bool = False) -> policy_pb2.ActOptions:
    o = policy_pb2.ActOptions(return_candidates=return_candidates)
    if seed is not None:
        o.seed = int(seed)
    if candidates is not None:
        o.candidates = int(candidates)
    if gate is not None:
        o.gate = gate
    return o


def _grpc_channel(target: str) -> grpc.Channel:
    # gRPC's C core sets TCP_NODELAY itself: a control loop's small messages are not delayed.
    return grpc.insecure_channel(target)


def _rest_error(e: urllib.error.HTTPError) -> errors.WardenError:
    raw = e.read()
    code, message = None, raw.decode(errors="replace") or e.reason
    try:
        body = json.loads(raw)
        code, message = body["error"]["code"], body["error"]["message"]
    except (ValueError, KeyError, TypeError):
        pass
    return errors.from_rest(e.code, code, message, e.headers.get("x-request-id"))


class _Bar:
    def __init__(self, tqdm: Any):
        self._tqdm = tqdm
        self._bar: Any = None
        self._phase: Optional[str] = None

    def update_from(self, event: JobEvent) -> None:
        if event.kind != "progress" or not isinstance(event.data, dict):
            return
        phase, step, total = event.data.get("phase"), event.data.get("step", 0), event.data.get("total")
        if self._bar is None or phase != self._phase:
            self.close()
            self._bar = self._tqdm(total=total, desc=str(phase), unit="step")
            self._phase = phase
        self._bar.n = step
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _progress_bar(wanted: Optional[bool]) -> Optional[_Bar]:
    if wanted is False:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        if wanted:
            raise errors.InvalidArgument("progress=True needs the tqdm package") from None
        return None
    return _Bar(tqdm)
