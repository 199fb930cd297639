"""Writes a Warden dataset with the official `mcap` + `mcap-protobuf-support` packages.

Usage: python3 write_dataset.py OUT.mcap
Prints the expected statistics as JSON on stdout so the Rust test can compare them.
The Transition class is generated from proto/warden/v1/transition.proto with grpcio-tools.
"""
import importlib
import json
import math
import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def transition_class():
    out = tempfile.mkdtemp()
    rc = protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"--python_out={out}", "warden/v1/transition.proto"])
    if rc != 0:
        raise SystemExit(f"protoc failed with {rc}")
    sys.path.insert(0, out)
    return importlib.import_module("warden.v1.transition_pb2").Transition


def main(path):
    from mcap_protobuf.writer import Writer

    Transition = transition_class()
    returns, costs = [], []
    with open(path, "wb") as f, Writer(f) as writer:
        writer.add_metadata(
            "warden.dataset",
            {
                "observation_space": json.dumps({"type": "box", "low": [-5.0] * 4, "high": [5.0] * 4}),
                "action_space": json.dumps({"type": "box", "low": [-1.0, -1.0], "high": [1.0, 1.0]}),
                "env": "python-interop",
                "cost_threshold": "4",
            },
        )
        t_ns = 0
        for ep in range(5):
            ret, cost = 0.0, 0.0
            for step in range(40):
                obs = [math.sin(ep + step * 0.1 + k) for k in range(4)]
                nxt = [math.sin(ep + (step + 1) * 0.1 + k) for k in range(4)]
                r = 0.25 * (step % 4)
                c = 1.0 if (step + ep) % 9 == 0 else 0.0
                msg = Transition(
                    episode_id=ep,
                    step=step,
                    observation=obs,
                    action=[math.cos(step), -math.cos(step)],
                    reward=r,
                    cost=c,
                    next_observation=nxt,
                    terminal=(step == 39 and ep % 2 == 0),
                    timeout=(step == 39 and ep % 2 == 1),
                )
                writer.write_message(topic="/warden/transitions", message=msg, log_time=t_ns, publish_time=t_ns)
                t_ns += 1000
                ret += r
                cost += c
            returns.append(ret)
            costs.append(cost)
    print(json.dumps({"transitions": 200, "episodes": 5, "return_mean": sum(returns) / 5, "cost_mean": sum(costs) / 5,
                      "cost_max": max(costs), "over": sum(1 for c in costs if c > 4) / 5}))


if __name__ == "__main__":
    main(sys.argv[1])
