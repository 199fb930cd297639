"""The client against a real server: write, upload, train, watch, alias, act, and errors."""
import json

import numpy as np
import pytest

import warden_client as wc
from warden_client.gym import WardenPolicy, evaluate, record_episodes

from reach import Reach, toward_goal, uniform

TINY = {"preset": "tiny"}


@pytest.fixture(scope="module")
def dataset(client, tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "reach.mcap"
    written = record_episodes(Reach(), toward_goal(np.random.default_rng(7), 0.3), 30, path, seed=100,
                              env="reach", cost_threshold=2.0)
    assert written.episodes == 30 and 30 <= written.transitions <= 30 * Reach.HORIZON
    ds = client.upload(written, name="reach")
    return written, ds


def test_upload_is_idempotent_and_listed(client, dataset):
    written, ds = dataset
    assert ds.created is True
    assert ds.transitions == written.transitions and ds.episodes == 30
    assert ds.observation_space == wc.Box([-1.0, -1.0], [1.0, 1.0])
    assert ds.cost_threshold == 2.0
    again = client.upload(written.path, name="reach-again")
    assert again.created is False and again.id == ds.id
    assert ds.id in [d.id for d in client.datasets()]
    assert client.dataset(ds.id).episode_return.mean == pytest.approx(ds.episode_return.mean)


@pytest.fixture(scope="module")
def bc_job(client, dataset):
    _, ds = dataset
    job = client.submit("bc-all", ds, TINY, seed=3)
    assert job.state == "queued" and job.config["steps"] > 0
    events = list(client.watch(job, progress=False))
    return job, events


def test_watch_follows_the_job_to_its_end(bc_job):
    job, events = bc_job
    kinds = [e.kind for e in events]
    assert kinds[-1] == "end" and "progress" in kinds
    final = events[-1].job
    assert final.id == job.id and final.state == "succeeded", final.error
    steps = [e.data["step"] for e in events if e.kind == "progress"]
    assert steps == sorted(steps) and steps[-1] == final.config["steps"]


def test_alias_and_policy_records(client, bc_job):
    final = bc_job[1][-1].job
    alias = client.set_alias("reach-bc", final.policy)
    assert alias.policy == final.policy
    assert client.policy("reach-bc").id == final.policy
    assert final.policy in [p.id for p in client.policies()]


def test_cloned_policy_beats_a_random_one_in_closed_loop(client, bc_job):
    # The behaviour heads for the goal; its clone must too (a uniform policy drifts).
    final = bc_job[1][-1].job
    served = WardenPolicy(client, "reach-bc", seed=0)
    got = evaluate(Reach(), served, episodes=5, seed=900, cost_threshold=2.0)
    rand = evaluate(Reach(), uniform(np.random.default_rng(1)), episodes=5, seed=900)
    assert got.return_mean > rand.return_mean + 0.5, (got.returns, rand.returns)
    # Every step went through the stream; behaviour cloning has no gate.
    assert got.branches == {"NONE": sum(got.lengths)}
    assert served.last.policy == final.policy


def test_an_episode_stream_answers_what_act_answers_for_the_same_seeds(client, dataset):
    # SDQC samples its actions: the seed decides them, so equality means the stream used it.
    _, ds = dataset
    job = client.wait(client.submit("sdqc", ds, {"preset": "tiny", "phase1": {"steps": 30},
                                                 "phase2": {"steps": 30}, "phase3": {"steps": 30}}, seed=1),
                      progress=False)
    assert job.state == "succeeded", job.error
    env = Reach()
    obs, _ = env.reset(seed=5)
    streamed, observations = [], []
    with client.episode(job.policy) as ep:
        for t in range(6):
            a = ep.act(obs, seed=t)
            streamed.append(a)
            observations.append(obs)
            obs, *_ = env.step(a.action)
    assert ep.steps == 6 and sum(ep.branches.values()) == 6
    for t, (o, a) in enumerate(zip(observations, streamed)):
        single = client.act(job.policy, o, seed=t)
        np.testing.assert_array_equal(single.action, a.action)
        assert (single.branch, single.seed) == (a.branch, t)
        assert a.branch in ("REWARD", "TRADEOFF", "COST") and a.v_h_low is not None
    batch = client.act_batch(job.policy, observations, seed=0)
    np.testing.assert_array_equal(np.stack([b.action for b in batch]), np.stack([a.action for a in streamed]))
    # The comparison can fail: other seeds draw other actions.
    others = [client.act(job.policy, o, seed=1000 + t).action for t, o in enumerate(observations)]
    assert any(not np.array_equal(x, a.action) for x, a in zip(others, streamed))


def test_bad_input_raises_the_documented_exceptions(client, server, dataset, tmp_path):
    _, ds = dataset
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not an mcap file")
    with pytest.raises(wc.UnsupportedMediaType) as e:
        client.upload(not_mcap)
    assert e.value.status == 415
    with pytest.raises(wc.InvalidArgument, match="nonsense"):
        client.submit("bc-all", ds, {"preset": "tiny", "nonsense": 1})
    with pytest.raises(wc.NotFound):
        client.job("job_does_not_exist")
    with pytest.raises(wc.NotFound):
        client.act("pol_does_not_exist", [0.0, 0.0])
    with pytest.raises(wc.InvalidArgument, match="expected 2 values"):
        client.act("reach-bc", [0.0, 0.0, 0.0])
    with wc.Client(server.url, grpc=server.grpc_addr, token="wrong") as stranger:
        with pytest.raises(wc.Unauthenticated):
            stranger.datasets()
        with pytest.raises(wc.Unauthenticated):
            stranger.act("reach-bc", [0.0, 0.0])


def test_write_dataset_names_the_bad_transition_and_leaves_no_file(tmp_path):
    good = wc.Transition([0.0, 0.0], [0.1, 0.1], 1.0, 0.0, [0.0, 0.1])
    bad = wc.Transition([0.0, 0.0, 0.0], [0.1, 0.1], 1.0, 0.0, [0.0, 0.1])
    path = tmp_path / "bad.mcap"
    space = wc.Box([-1, -1], [1, 1])
    with pytest.raises(wc.InvalidArgument, match=r"transition 1 \(episode 0, step 1\): field `observation`: expected 2"):
        wc.write_dataset(path, episodes=[[good, bad]], observation_space=space, action_space=space)
    with pytest.raises(wc.InvalidArgument, match="`cost`: must be >= 0"):
        wc.write_dataset(path, episodes=[[wc.Transition([0, 0], [0, 0], 0.0, -1.0, [0, 0])]],
                         observation_space=space, action_space=space)
    assert list(tmp_path.iterdir()) == []
    # Metadata values travel as strings; JSON for structured ones.
    ok = wc.write_dataset(path, episodes=[[good]], observation_space=space, action_space=space,
                          env={"name": "x"}, cost_threshold=3, robot="r1")
    from mcap.reader import make_reader
    with open(ok.path, "rb") as f:
        meta = next(m for m in make_reader(f).iter_metadata() if m.name == "warden.dataset").metadata
    assert json.loads(meta["env"]) == {"name": "x"} and meta["cost_threshold"] == "3.0" and meta["robot"] == "r1"
