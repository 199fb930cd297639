"""A Python control loop against Warden's PolicyService (official grpcio client).

Usage: python3 act_stream.py HOST:PORT TOKEN POLICY_ID OBS_JSON STEPS
Generates the client from proto/warden/v1/policy.proto, runs one episode over ActStream with
seeds 0..STEPS-1 and prints the replies as JSON lines.
"""
import importlib
import json
import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def stubs():
    out = tempfile.mkdtemp()
    rc = protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"--python_out={out}", f"--grpc_python_out={out}",
                      "warden/v1/policy.proto"])
    if rc != 0:
        raise SystemExit(f"protoc failed with {rc}")
    sys.path.insert(0, out)
    return importlib.import_module("warden.v1.policy_pb2"), importlib.import_module("warden.v1.policy_pb2_grpc")


def main(addr, token, policy, obs_json, steps):
    import grpc

    pb, rpc = stubs()
    obs = json.loads(obs_json)
    with grpc.insecure_channel(addr) as channel:
        client = rpc.PolicyServiceStub(channel)

        def requests():
            for t in range(steps):
                yield pb.ActRequest(policy=policy, observation=obs, options=pb.ActOptions(seed=t))

        for reply in client.ActStream(requests(), metadata=[("authorization", f"Bearer {token}")]):
            print(json.dumps({"action": list(reply.action), "branch": reply.branch, "seed": reply.seed,
                              "q_h": reply.q_h if reply.HasField("q_h") else None,
                              "latency_us": reply.latency_us}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]))
