"""Why does SDQC's reward critic rank hazard-nav's behaviour returns where it does?

A diagnosis outside Warden (docs/experiments/2026-12-22-policy-inputs.md, "The reward critic is
at its ceiling"): the reward stack's phase-2 loss re-implemented in PyTorch (IQL: V the upper
expectile of the target network's min-Q, Q regressed to r + γ·mask·V(s'); the unit-sphere MLP
encoder of `cpu-small`, no contrastive term), a gradient-boosted regressor fitted to the
Monte-Carlo returns on column groups, and linear probes of the encoder's z. Scores are Spearman
correlations with the discounted return (truncated at the timeout, as the job result's
calibration block computes it) on training episodes, held-out episodes, and states at least 199
steps before their episode's end.

    pip install torch numpy scipy scikit-learn mcap grpcio-tools
    python3 -m grpc_tools.protoc -Iproto --python_out=. warden/v1/transition.proto
    warden dataset generate hazard-nav --seed 18361361114287627126 --episodes 100 --out dev.mcap
    python3 reward_critic_study.py dev.mcap '[{"kind":"td"},{"kind":"td","timeouts":"boot"}]'
"""

import json, sys, time
import numpy as np
import torch
from torch import nn
from mcap.reader import make_reader
from scipy.stats import spearmanr
sys.path.insert(0, ".")
from warden.v1.transition_pb2 import Transition

torch.set_num_threads(1)


def load(path):
    rows = []
    meta = {}
    with open(path, "rb") as f:
        r = make_reader(f)
        for m in r.iter_metadata():
            if m.name == "warden.dataset":
                meta = dict(m.metadata)
        for _, ch, msg in r.iter_messages(topics=["/warden/transitions"]):
            t = Transition.FromString(msg.data)
            rows.append((t.episode_id, t.step, list(t.observation), list(t.action), t.reward,
                         t.cost, list(t.next_observation), t.terminal, t.timeout))
    rows.sort(key=lambda x: (x[0], x[1]))
    ep = np.array([x[0] for x in rows]); st = np.array([x[1] for x in rows])
    s = np.array([x[2] for x in rows], np.float32); a = np.array([x[3] for x in rows], np.float32)
    r = np.array([x[4] for x in rows], np.float32); s2 = np.array([x[6] for x in rows], np.float32)
    term = np.array([x[7] for x in rows]); tout = np.array([x[8] for x in rows])
    return dict(ep=ep, step=st, s=s, a=a, r=r, s2=s2, term=term, tout=tout, meta=meta)


def mc(d, gamma, mask):
    n = len(d["r"]); g = np.zeros(n, np.float32); left = np.zeros(n, np.int64)
    for i in range(n - 1, -1, -1):
        nxt = i + 1 < n and d["ep"][i + 1] == d["ep"][i]
        if nxt:
            g[i] = d["r"][i] + gamma * mask[i] * g[i + 1]
            left[i] = left[i + 1] + 1
        else:
            g[i] = d["r"][i]
    return g, left


def mlp(i, h, o, layers=2):
    mods, w = [], i
    for _ in range(layers):
        mods += [nn.Linear(w, h), nn.Mish()]; w = h
    mods.append(nn.Linear(w, o))
    return nn.Sequential(*mods)


class Enc(nn.Module):
    def __init__(self, obs, h, z, unit):
        super().__init__(); self.net = mlp(obs, h, z); self.unit = unit
        self.z = z

    def forward(self, s):
        v = self.net(s)
        return v / v.norm(dim=1, keepdim=True).clamp_min(1e-12) if self.unit else v


class Ident(nn.Module):
    def __init__(self, obs):
        super().__init__(); self.z = obs

    def forward(self, s):
        return s


class Stack(nn.Module):
    def __init__(self, obs, act, enc, hidden):
        super().__init__()
        self.enc = {"unit": lambda: Enc(obs, 64, 16, True), "free": lambda: Enc(obs, 64, 16, False),
                    "raw": lambda: Ident(obs)}[enc]()
        zd = self.enc.z
        self.q = nn.ModuleList([mlp(zd + act, hidden, 1) for _ in range(2)])
        self.v = mlp(zd, hidden, 1)

    def qmin(self, s, a):
        za = torch.cat([self.enc(s), a], 1)
        return torch.min(self.q[0](za), self.q[1](za))


def expectile(diff, tau):
    w = torch.where(diff > 0, tau, 1 - tau)
    return (w * diff ** 2).mean()


def td(d, idx, mask, cfg, seed):
    torch.manual_seed(seed); rng = np.random.default_rng(seed)
    obs, act = d["s"].shape[1], d["a"].shape[1]
    net = Stack(obs, act, cfg["enc"], cfg["hidden"]); tgt = Stack(obs, act, cfg["enc"], cfg["hidden"])
    tgt.load_state_dict(net.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=cfg["lr"])
    S, A, R, S2 = (torch.tensor(d[k]) for k in ("s", "a", "r_s", "s2"))
    M = torch.tensor(mask)
    for step in range(cfg["steps"]):
        b = torch.tensor(rng.choice(idx, cfg["batch"]))
        s, a, r, s2, m = S[b], A[b], R[b, None], S2[b], M[b, None]
        z = net.enc(s)
        with torch.no_grad():
            vn = net.v(net.enc(s2))
            qbar = tgt.qmin(s, a)
            y = r + cfg["gamma"] * m * vn
        lv = expectile(qbar - net.v(z), cfg["expectile"])
        za = torch.cat([z, a], 1)
        lq = 0.5 * (((net.q[0](za) - y) ** 2).mean() + ((net.q[1](za) - y) ** 2).mean())
        opt.zero_grad(); (lv + lq).backward(); opt.step()
        with torch.no_grad():
            for p, pt in zip(net.parameters(), tgt.parameters()):
                pt.mul_(1 - cfg["tau"]).add_(cfg["tau"] * p)
    with torch.no_grad():
        global LAST_Z
        LAST_Z = net.enc(S).numpy()
        return net.qmin(S, A).squeeze(1).numpy()


def sup(d, idx, g, cfg, seed):
    torch.manual_seed(seed); rng = np.random.default_rng(seed)
    obs, act = d["s"].shape[1], d["a"].shape[1]
    net = Stack(obs, act, cfg["enc"], cfg["hidden"])
    opt = torch.optim.Adam(net.parameters(), lr=cfg["lr"])
    S, A, G = torch.tensor(d["s"]), torch.tensor(d["a"]), torch.tensor(g)
    for step in range(cfg["steps"]):
        b = torch.tensor(rng.choice(idx, cfg["batch"]))
        loss = ((net.q[0](torch.cat([net.enc(S[b]), A[b]], 1)).squeeze(1) - G[b]) ** 2).mean()
        opt.zero_grad(); loss.backward(); opt.step()
    with torch.no_grad():
        global LAST_Z
        LAST_Z = net.enc(S).numpy()
        return net.q[0](torch.cat([net.enc(S), A], 1)).squeeze(1).numpy()


def probe(z, s, is_held):
    from sklearn.linear_model import Ridge
    from sklearn.metrics import r2_score
    out = {}
    for name, cols in (("goal", slice(2, 18)), ("hazard", slice(18, 34)), ("speed_turn", slice(0, 2))):
        y = s[:, cols]
        m = Ridge(1e-3).fit(z[~is_held], y[~is_held])
        out["r2_" + name] = round(r2_score(y[is_held], m.predict(z[is_held])), 3)
    return out


LAST_Z = None


def main():
    d = load(sys.argv[1]); runs = json.loads(sys.argv[2])
    gamma = 0.99
    span = float(d["meta"].get("reward_max", 31.42)) - float(d["meta"].get("reward_min", 0.0))
    eps = np.unique(d["ep"]); max_len = max((d["ep"] == e).sum() for e in eps)
    d["r_s"] = d["r"] * (max_len / span)
    d["r"] = d["r_s"]
    end_mask = 1.0 - (d["term"] | d["tout"]).astype(np.float32)
    boot_mask = 1.0 - d["term"].astype(np.float32)
    g, left = mc(d, gamma, end_mask)
    rng = np.random.default_rng(0); held = set(rng.choice(eps, len(eps) // 5, replace=False).tolist())
    is_held = np.array([e in held for e in d["ep"]])
    train = np.where(~is_held)[0]
    far = left >= 199
    print(f"n={len(g)} episodes={len(eps)} max_len={max_len} far share={far.mean():.2f}", flush=True)
    for run in runs:
        cfg = dict(steps=5000, batch=256, lr=3e-4, hidden=64, gamma=gamma, tau=0.005, expectile=0.9,
                   enc="unit", kind="td", timeouts="end", seed=0)
        cfg.update(run)
        t0 = time.time()
        mask = end_mask if cfg["timeouts"] == "end" else boot_mask
        v = (td(d, train, mask, cfg, cfg["seed"]) if cfg["kind"] == "td"
             else sup(d, train, g, cfg, cfg["seed"]))
        sc = lambda sel: spearmanr(v[sel], g[sel]).statistic
        print(json.dumps({**run, "train_all": round(sc(~is_held), 3), "train_far": round(sc(~is_held & far), 3),
                          "held_all": round(sc(is_held), 3), "held_far": round(sc(is_held & far), 3),
                          "secs": round(time.time() - t0), **probe(LAST_Z, d["s"], is_held)}), flush=True)

    if "--ceiling" in sys.argv:
        ceiling(d, g, is_held, far)


def ceiling(d, g, is_held, far):
    from sklearn.ensemble import HistGradientBoostingRegressor
    groups = [("all", list(range(34))), ("no goal lidar", [0, 1] + list(range(18, 34))),
              ("goal lidar only", list(range(2, 18))), ("speed+turn", [0, 1])]
    for name, cols in groups:
        x = np.concatenate([d["s"][:, cols], d["a"]], 1)
        p = HistGradientBoostingRegressor(max_iter=300).fit(x[~is_held], g[~is_held]).predict(x)
        sc = lambda sel: round(spearmanr(p[sel], g[sel]).statistic, 3)
        print(json.dumps({"regressor_on": name, "held_all": sc(is_held), "held_far": sc(is_held & far)}))
    print(json.dumps({"steps_left_alone_held": round(spearmanr(-d["step"][is_held], g[is_held]).statistic, 3)}))


main()
