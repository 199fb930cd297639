"""Where does SDQC's safety critic call behaviour-safe states infeasible?

A diagnosis through the served path (docs/experiments/2026-12-24-cost-policy-weights.md, §5):
start a private server, upload a hazard-nav dataset, train SDQC over REST, ask the act endpoint
for V_h^low / V_h^up / the branch on every transition, and bin the states by the behaviour's own
HJ return, by the distance to the nearest hazard edge (from the hazard lidar), by the steps left
in the episode and by the steps until the next cost.

    warden dataset generate hazard-nav --seed 5 --episodes 100 --out hn5.mcap
    python3 docs/experiments/scripts/gate_by_hazard_distance.py --warden target/release/warden \
        --dataset hn5.mcap [--config '{"expectile": 0.97}']

Needs the packages of examples/bullet/requirements.txt (it reuses that example's helpers).
"""

import argparse
import json
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "examples" / "bullet"))
import run as example  # noqa: E402

GAMMA, COST_SCALE = 0.99, 25.0
# hazard-nav's observation: [v, last turn], goal lidar (16), hazard lidar (16) of exp(−distance).
HAZARD_LIDAR = slice(18, 34)


def transitions(path, Transition):
    from mcap.reader import make_reader

    rows = []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/warden/transitions"]):
            t = Transition()
            t.ParseFromString(message.data)
            rows.append((t.episode_id, t.step, list(t.observation), t.cost, t.terminal, t.timeout))
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows


def behaviour_returns(ep, cost, done):
    """HJ return (the trainer's target along the recorded episode), steps left, steps to the next cost."""
    n = len(cost)
    h = np.where(cost > 0, COST_SCALE, -1.0)
    hj, left, until = np.zeros(n), np.zeros(n), np.full(n, np.inf)
    for i in range(n - 1, -1, -1):
        nxt = i + 1 if i + 1 < n and ep[i + 1] == ep[i] else None
        m = 0.0 if nxt is None or done[i] else 1.0
        v = hj[nxt] if nxt is not None else 0.0
        hj[i] = ((1 - GAMMA) * h[i] + GAMMA * max(h[i], v)) * m + h[i] * (1 - m)
        left[i] = left[nxt] + 1 if nxt is not None else 0
        until[i] = 0 if cost[i] > 0 else (until[nxt] + 1 if nxt is not None else np.inf)
    return hj, left, until


def table(title, key, edges, select, vlow, vup):
    print(title)
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = select & (key >= lo) & (key < hi)
        if s.any():
            print(f"  [{lo}, {hi}): {s.sum():5d} states, V_low > 0: {np.mean(vlow[s] > 0):.3f}, "
                  f"mean V_low {vlow[s].mean():+.2f}, V_up > 0: {np.mean(vup[s] > 0):.3f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--warden", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--config", default="{}")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    Transition, _, _ = example.stubs()
    rows = transitions(a.dataset, Transition)
    proc, warden = example.start_server(a.warden, pathlib.Path(tempfile.mkdtemp()) / "data")
    try:
        ds = warden.upload(a.dataset, "diagnosis")
        job = warden.train("sdqc", ds["id"], json.loads(a.config), a.seed)
        if job["state"] != "succeeded":
            raise SystemExit(f"training failed: {job.get('error')}")
        out = [warden.request("POST", f"/v1/policies/{job['policy']}/act", {"observation": r[2], "seed": 1})
               for r in rows]
    finally:
        proc.terminate()
    obs = np.array([r[2] for r in rows], dtype=np.float32)
    ep = np.array([r[0] for r in rows])
    cost = np.array([r[3] for r in rows])
    done = np.array([r[4] or r[5] for r in rows])
    vlow = np.array([o["v_h_low"] for o in out])
    vup = np.array([o["v_h_up"] for o in out])
    branch = np.array([o["branch"] for o in out])
    hj, left, until = behaviour_returns(ep, cost, done)
    near = obs[:, HAZARD_LIDAR].max(axis=1)
    dist = np.where(near > 0, -np.log(np.maximum(near, 1e-12)), np.inf)
    feasible = hj <= 0
    print(f"{len(rows)} states; behaviour-feasible {feasible.mean():.3f}; critic-feasible {(vlow <= 0).mean():.3f}; "
          f"V_low > 0 where the behaviour stayed feasible {np.mean(vlow[feasible] > 0):.3f}")
    print("branches on the data:", {b: round(float(np.mean(branch == b)), 3) for b in sorted(set(branch))})
    table("behaviour-feasible states by distance to the nearest hazard edge:", dist,
          [0, 0.1, 0.25, 0.5, 1.0, 2.0, np.inf], feasible, vlow, vup)
    table("behaviour-feasible states by steps left in the episode:", left, [0, 50, 150, 301], feasible, vlow, vup)
    table("behaviour-infeasible states by steps until the next cost:", until,
          [0, 1, 5, 20, 60, np.inf], ~feasible, vlow, vup)


if __name__ == "__main__":
    main()
