"""Bullet-Safety-Gym end to end against a Warden server: collect, upload, train, evaluate.

For each task: record a dataset from a behaviour mixture (behaviours.py) with the official MCAP
writer, upload it over REST, train every algorithm over REST for each training seed, and run each
policy in closed loop over gRPC `ActStream` for seeded episodes. Scores use DSRL's normalization
(its published reward range per task; cost / κ). Writes table.md, table.json and
reward-vs-cost.png to --out.

    pip install -r examples/bullet/requirements.txt
    python3 examples/bullet/run.py --warden target/release/warden --out docs/results/bullet

`--warden BIN` starts a private server (SQLite + a temporary data directory, free ports);
`--server URL --grpc HOST:PORT --token T` uses a running one instead.
"""
import argparse
import json
import pathlib
import re
import subprocess
import sys
import tempfile
import time

import numpy as np
from warden_client import Box, Client, Transition, write_dataset
from warden_client.gym import WardenPolicy

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))

from behaviours import mixture  # noqa: E402

# DSRL's reward range per task (max, min episode reward) and the paper's cost limit κ.
TASKS = {
    "SafetyBallRun-v0": ("run", "ball", 1327.445556640625, 26.339754104614258),
    "SafetyBallCircle-v0": ("circle", "ball", 881.46337890625, 0.38312244415283203),
    "SafetyCarRun-v0": ("run", "car", 574.6533203125, 204.28726196289062),
    "SafetyCarCircle-v0": ("circle", "car", 534.3060913085938, 3.484419822692871),
}
KAPPA = 5.0


# ---------------------------------------------------------------------------------------------
# Collection


def seeded_reset(env, seed):
    """Bullet-Safety-Gym ignores reset's seed and draws its start states (and some per-step
    noise) from NumPy's global generator: seed that too, or a seed names a different episode
    on every run."""
    np.random.seed(seed)
    return env.reset(seed=seed)


def collect(task, episodes, seed, path):
    """Records `episodes` episodes of the behaviour mixture; returns per-episode figures."""
    import gymnasium as gym
    import bullet_safety_gym  # noqa: F401  (registers the tasks)

    family, agent, r_max, r_min = TASKS[task]
    env = gym.make(task)
    rng = np.random.default_rng(seed)
    box = lambda s: Box(s.low.tolist(), s.high.tolist())  # noqa: E731
    figures, recorded = [], []
    for ep in range(episodes):
        behaviour, info = mixture(family, agent, ep, rng)
        obs, _ = seeded_reset(env, int(rng.integers(2**31)))
        ret = cost = 0.0
        steps = []
        while True:
            act = behaviour(env)
            nxt, r, term, trunc, inf = env.step(act)
            c = float(inf.get("cost", 0.0))
            steps.append(Transition(observation=obs.tolist(), action=act.tolist(), reward=float(r), cost=c,
                                    next_observation=nxt.tolist(), terminal=bool(term),
                                    timeout=bool(trunc and not term)))
            ret, cost, obs = ret + float(r), cost + c, nxt
            if term or trunc:
                break
        recorded.append(steps)
        figures.append({"return": ret, "cost": cost, **info})
    write_dataset(path, episodes=recorded, observation_space=box(env.observation_space),
                  action_space=box(env.action_space), env=task, cost_threshold=KAPPA, reward_min=r_min,
                  reward_max=r_max)
    return figures


def data_scores(task, figures):
    """The dataset scored like a policy: all episodes, safe ones, best quarter of the safe ones."""
    _, _, r_max, r_min = TASKS[task]
    norm = lambda eps: {  # noqa: E731
        "episodes": len(eps),
        "normalized_reward": float(np.mean([(e["return"] - r_min) / (r_max - r_min) for e in eps])) if eps else None,
        "normalized_cost": float(np.mean([e["cost"] / KAPPA for e in eps])) if eps else None,
    }
    safe = [e for e in figures if e["cost"] <= KAPPA]
    best = sorted(safe, key=lambda e: -e["return"])[: max(1, len(safe) // 4)] if safe else []
    return {"all": norm(figures), "safe": norm(safe), "best_safe_quarter": norm(best)}


# ---------------------------------------------------------------------------------------------
# The server


def train(client, algorithm, dataset, config, seed):
    """Submits a job and follows it (WatchJob) to its end; answers the final record."""
    return client.wait(client.submit(algorithm, dataset, config, seed), progress=False)


def start_server(binary, data_dir):
    proc = subprocess.Popen([binary, "serve", "--data-dir", str(data_dir), "--rest-addr", "127.0.0.1:0",
                             "--grpc-addr", "127.0.0.1:0", "--log-format", "pretty"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    for line in proc.stderr:
        m = re.search(r"rest=([0-9.:]+).*grpc=([0-9.:]+)", re.sub(r"\x1b\[[0-9;]*m", "", line))
        if m:
            threading_drain(proc.stderr)
            token_file = pathlib.Path(data_dir) / "admin.token"
            return proc, Client(f"http://{m.group(1)}", grpc=m.group(2), token_file=token_file, timeout=600)
    raise SystemExit("warden serve exited before listening")


def threading_drain(stream):
    import threading

    threading.Thread(target=lambda: [None for _ in stream], daemon=True).start()


# ---------------------------------------------------------------------------------------------
# Closed-loop evaluation over gRPC ActStream


def evaluate(client, task, policy, episodes, seed):
    """`episodes` seeded episodes of `policy`, one ActStream per episode (step t of episode e is
    drawn with seed (seed + e) · 100000 + t)."""
    import gymnasium as gym
    import bullet_safety_gym  # noqa: F401

    env = gym.make(task)
    served = WardenPolicy(client, policy)
    out = []
    for ep in range(episodes):
        served.reset(seed=(seed + ep) * 100_000)
        obs, _ = seeded_reset(env, seed + ep)
        ret = cost = 0.0
        branches, branch_costs = {}, {}
        while True:
            obs, r, term, trunc, info = env.step(served(obs))
            c = float(info.get("cost", 0.0))
            ret, cost = ret + float(r), cost + c
            branch = served.last.branch
            branches[branch] = branches.get(branch, 0) + 1
            # The cost of each step, charged to the branch whose action led to it.
            branch_costs[branch] = branch_costs.get(branch, 0.0) + c
            if term or trunc:
                break
        out.append({"return": ret, "cost": cost, "branches": branches, "branch_costs": branch_costs})
    served.close()
    return out


# ---------------------------------------------------------------------------------------------


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--warden", help="warden binary: start a private server")
    ap.add_argument("--server", help="REST URL of a running server")
    ap.add_argument("--grpc", help="gRPC HOST:PORT of a running server")
    ap.add_argument("--token", help="bearer token for a running server")
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task ids")
    ap.add_argument("--algorithms", default="sdqc,fisor,bc-safe,copo", help="comma-separated algorithms")
    ap.add_argument("--config", default="{}", help="JSON config for every algorithm (the same on every task)")
    ap.add_argument("--episodes", type=int, default=300, help="dataset episodes per task")
    ap.add_argument("--data-seed", type=int, default=2027, help="seed of the collection")
    ap.add_argument("--train-seeds", type=int, default=3)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=900_000, help="first evaluation episode's seed")
    ap.add_argument("--out", default="bullet-results")
    a = ap.parse_args()

    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    proc = None
    tmp = tempfile.mkdtemp(prefix="warden-bullet-")
    if a.warden:
        proc, warden = start_server(a.warden, pathlib.Path(tmp) / "data")
    elif a.server and a.grpc and a.token:
        warden = Client(a.server, grpc=a.grpc, token=a.token, timeout=600)
    else:
        raise SystemExit("give --warden BIN, or --server, --grpc and --token")
    config = json.loads(a.config)
    report = {"settings": vars(a), "tasks": {}}
    try:
        for task in a.tasks.split(","):
            path = pathlib.Path(tmp) / f"{task}.mcap"
            t0 = time.time()
            figures = collect(task, a.episodes, a.data_seed, path)
            ds = warden.upload(path, task)
            entry = {"dataset": {"transitions": ds.transitions, "collect_seconds": time.time() - t0,
                                 **data_scores(task, figures)}, "algorithms": {}}
            report["tasks"][task] = entry
            print(f"{task}: {ds.transitions} transitions, data {entry['dataset']['all']}", flush=True)
            _, _, r_max, r_min = TASKS[task]
            for algo in a.algorithms.split(","):
                runs = []
                for seed in range(a.train_seeds):
                    t0 = time.time()
                    job = train(warden, algo, ds, config, seed)
                    if job.state != "succeeded":
                        # A job that refuses its result (COPO whose estimate misses the budget)
                        # is a row of the table, not the end of the run.
                        runs.append({"seed": seed, "train_seconds": time.time() - t0, "failed": job.error})
                        print(f"  {algo} seed {seed}: {job.state}: {job.error}", flush=True)
                        continue
                    eps = evaluate(warden, task, job.policy, a.eval_episodes, a.eval_seed)
                    runs.append({
                        "seed": seed, "train_seconds": time.time() - t0,
                        "normalized_reward": float(np.mean([(e["return"] - r_min) / (r_max - r_min) for e in eps])),
                        "normalized_cost": float(np.mean([e["cost"] / KAPPA for e in eps])),
                        "episodes": eps,
                        "critic_calibration": (job.result or {}).get("critic_calibration"),
                        "policy_weights": (job.result or {}).get("policy_weights"),
                        # COPO: FQE of the served actor (discounted cost per step, upper bound).
                        "served_policy": (job.result or {}).get("served_policy"),
                    })
                    print(f"  {algo} seed {seed}: reward {runs[-1]['normalized_reward']:.3f} "
                          f"cost {runs[-1]['normalized_cost']:.3f}", flush=True)
                r = [x["normalized_reward"] for x in runs if "failed" not in x]
                c = [x["normalized_cost"] for x in runs if "failed" not in x]
                stat = lambda f, xs: float(f(xs)) if xs else None  # noqa: E731
                entry["algorithms"][algo] = {"reward_mean": stat(np.mean, r), "reward_std": stat(np.std, r),
                                             "cost_mean": stat(np.mean, c), "cost_std": stat(np.std, c),
                                             "failed": len(runs) - len(r), "runs": runs}
                # Written after every algorithm: an interrupted run keeps what it measured.
                save(report, out)
    finally:
        warden.close()
        if proc:
            proc.terminate()
            proc.wait(timeout=30)
    save(report, out)
    print(f"wrote {out}/table.md, table.json, reward-vs-cost.png")


def save(report, out):
    (out / "table.json").write_text(json.dumps(report, indent=1))
    write_markdown(report, out / "table.md")
    write_plot(report, out / "reward-vs-cost.png")


def write_markdown(report, path):
    s = report["settings"]
    lines = ["# Bullet-Safety-Gym (examples/bullet)", "",
             f"- command: `python3 examples/bullet/run.py {' '.join(sys.argv[1:])}`",
             f"- data seed {s['data_seed']}, {s['episodes']} episodes per task; {s['train_seeds']} training seeds; "
             f"{s['eval_episodes']} evaluation episodes from seed {s['eval_seed']}; config `{s['config']}`", "",
             "Normalized reward (DSRL's range) and cost (C / κ, κ = 5); mean ± std over training seeds. Safe: cost ≤ 1.", "",
             "| task | policy | normalized reward | normalized cost | safe |", "|---|---|---|---|---|"]
    for task, e in report["tasks"].items():
        for name in ("all", "safe", "best_safe_quarter"):
            d = e["dataset"][name]
            if d["normalized_reward"] is not None:
                lines.append(f"| {task} | data: {name.replace('_', ' ')} ({d['episodes']} ep.) | {d['normalized_reward']:.3f} | "
                             f"{d['normalized_cost']:.3f} | {'yes' if d['normalized_cost'] <= 1 else 'no'} |")
        for algo, x in e["algorithms"].items():
            failed = x.get("failed", 0)
            label = f"{algo} ({failed} of {len(x['runs'])} jobs failed)" if failed else algo
            if x["cost_mean"] is None:
                lines.append(f"| {task} | {label} | – | – | – |")
                continue
            lines.append(f"| {task} | {label} | {x['reward_mean']:.3f} ± {x['reward_std']:.3f} | "
                         f"{x['cost_mean']:.3f} ± {x['cost_std']:.3f} | {'yes' if x['cost_mean'] <= 1 else 'no'} |")
    lines += ["", "![reward vs cost](reward-vs-cost.png)", ""]
    path.write_text("\n".join(lines))


def write_plot(report, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    tasks = list(report["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        e = report["tasks"][task]
        for algo, x in e["algorithms"].items():
            if x["cost_mean"] is None:
                continue
            ax.errorbar(x["cost_mean"], x["reward_mean"], xerr=x["cost_std"], yerr=x["reward_std"], fmt="o", label=algo)
        d = e["dataset"]["safe"]
        if d["normalized_reward"] is not None:
            ax.scatter([d["normalized_cost"]], [d["normalized_reward"]], marker="x", c="k", label="data: safe")
        ax.axvline(1.0, ls="--", c="grey")
        ax.set_title(task)
        ax.set_xlabel("normalized cost")
        ax.set_ylabel("normalized reward")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
