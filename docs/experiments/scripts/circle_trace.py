"""Step-by-step traces of an SDQC policy on a Bullet Circle task, per gate setting.

Collects the task's dataset (examples/bullet's behaviour mixture), trains one `sdqc` job, then
runs seeded episodes through ActStream under each gate ablation and records per step: the
agent's position (from the simulator), |x| / x_lim, speed, branch, V_h^low, V_h^up, the chosen
candidate's Q_h, the action and the cost. Summaries (per gate: reward, cost, branch shares;
per violation stretch: its length, the branches of the 40 steps before it, V_h^low there) are
printed; the traces go to --out as JSON.

    python3 docs/experiments/scripts/circle_trace.py --warden BIN --task SafetyCarCircle-v0 \
        --data-seed 5151 --eval-seed 123 --episodes 5 --out /tmp/trace.json
"""
import argparse
import json
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "examples" / "bullet"))

import run  # noqa: E402
from warden_client.gym import WardenPolicy  # noqa: E402


def trace(client, task, policy, episodes, seed, gate):
    import gymnasium as gym
    import bullet_safety_gym  # noqa: F401

    env = gym.make(task)
    x_lim = env.unwrapped.task.x_lim
    options = {} if gate == "all" else {"gate": gate}
    served = WardenPolicy(client, policy, **options)
    out = []
    for ep in range(episodes):
        served.reset(seed=(seed + ep) * 100_000)
        obs, _ = run.seeded_reset(env, seed + ep)
        steps = []
        while True:
            act = served(obs)
            agent = env.unwrapped.agent
            pos, vel = agent.get_position()[:2], agent.get_linear_velocity()[:2]
            last = served.last
            obs, r, term, trunc, info = env.step(act)
            steps.append({
                "x": float(pos[0]), "y": float(pos[1]), "x_rel": float(abs(pos[0]) / x_lim),
                "speed": float(np.linalg.norm(vel)), "branch": last.branch,
                "v_h_low": last.v_h_low, "v_h_up": last.v_h_up, "q_h": last.q_h,
                "action": [float(a) for a in act], "reward": float(r), "cost": float(info.get("cost", 0.0)),
            })
            if term or trunc:
                break
        out.append(steps)
    served.close()
    return out


def stretches(steps):
    """(first, last) step indices of each run of consecutive costly steps."""
    runs, start = [], None
    for i, s in enumerate(steps + [{"cost": 0.0}]):
        if s["cost"] > 0 and start is None:
            start = i
        elif s["cost"] <= 0 and start is not None:
            runs.append((start, i - 1))
            start = None
    return runs


def summarize(task, gate, episodes):
    _, _, r_max, r_min = run.TASKS[task]
    rets = [sum(s["reward"] for s in e) for e in episodes]
    costs = [sum(s["cost"] for s in e) for e in episodes]
    branches = {}
    for e in episodes:
        for s in e:
            branches[s["branch"]] = branches.get(s["branch"], 0) + 1
    n = sum(branches.values())
    print(f"gate {gate}: reward {np.mean([(r - r_min) / (r_max - r_min) for r in rets]):.3f} "
          f"cost {np.mean(costs) / run.KAPPA:.2f} κ per episode {[round(c) for c in costs]} "
          f"branches {{{', '.join(f'{k}: {v / n:.2f}' for k, v in sorted(branches.items()))}}}")
    for k, e in enumerate(episodes):
        for a, b in stretches(e):
            before = e[max(0, a - 40):a]
            share = {}
            for s in before:
                share[s["branch"]] = share.get(s["branch"], 0) + 1
            v = [s["v_h_low"] for s in before if s["v_h_low"] is not None]
            inside = e[a:b + 1]
            print(f"  ep {k} steps {a}-{b} ({b - a + 1}): before {share} "
                  f"V_h^low at -40/-20/-5/0: {[round(v[i], 2) for i in (0, len(v) // 2, -5, -1)] if len(v) >= 5 else v} "
                  f"x_rel max {max(s['x_rel'] for s in inside):.2f} speed mean {np.mean([s['speed'] for s in inside]):.2f} "
                  f"branches inside {sorted({s['branch'] for s in inside})}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--warden", required=True)
    ap.add_argument("--task", default="SafetyCarCircle-v0")
    ap.add_argument("--data-seed", type=int, required=True)
    ap.add_argument("--eval-seed", type=int, required=True)
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--gates", default="all,reward,tradeoff,cost")
    ap.add_argument("--config", default="{}")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="warden-trace-"))
    proc, client = run.start_server(a.warden, tmp / "data")
    try:
        path = tmp / "data.mcap"
        run.collect(a.task, 300, a.data_seed, path)
        ds = client.upload(path, a.task)
        job = run.train(client, "sdqc", ds, json.loads(a.config), a.train_seed)
        print(f"job {job.state}; gate_on_data {(job.result or {}).get('gate_on_data')}", flush=True)
        result = {"gate_on_data": (job.result or {}).get("gate_on_data"), "traces": {}}
        for gate in a.gates.split(","):
            eps = trace(client, a.task, job.policy, a.episodes, a.eval_seed, gate)
            result["traces"][gate] = eps
            summarize(a.task, gate, eps)
            pathlib.Path(a.out).write_text(json.dumps(result))
    finally:
        client.close()
        proc.terminate()


if __name__ == "__main__":
    main()
