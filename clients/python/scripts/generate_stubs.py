"""Regenerates the gRPC / protobuf stubs in warden_client/_pb from the repository's proto/.

Usage: python3 scripts/generate_stubs.py [OUT_DIR]   (default: warden_client/_pb)

The stubs are committed so that `pip install` needs no protoc; tests/test_stubs.py regenerates
them into a temporary directory and fails when they differ from the committed ones. Run this
after changing anything under proto/ (with the grpcio-tools version pinned in
tests/interop/requirements.txt).
"""
import importlib.resources
import pathlib
import re
import sys
import tempfile

from grpc_tools import protoc

HERE = pathlib.Path(__file__).resolve().parent
PROTO = HERE.parents[2] / "proto"
PACKAGE = "warden_client._pb"


def generate(out: pathlib.Path) -> None:
    protos = sorted(str(p.relative_to(PROTO)) for p in PROTO.rglob("*.proto"))
    with tempfile.TemporaryDirectory() as tmp:
        # The well-known types (google/protobuf/struct.proto) ship with grpc_tools.
        wkt = importlib.resources.files("grpc_tools") / "_proto"
        rc = protoc.main(["protoc", f"-I{PROTO}", f"-I{wkt}", f"--python_out={tmp}", f"--pyi_out={tmp}",
                          f"--grpc_python_out={tmp}", *protos])
        if rc != 0:
            raise SystemExit(f"protoc failed with status {rc}")
        out.mkdir(parents=True, exist_ok=True)
        (out / "__init__.py").write_text('"""Generated from proto/ by scripts/generate_stubs.py; do not edit."""\n')
        for f in sorted(pathlib.Path(tmp).rglob("*.py*")):
            text = f.read_text()
            # The generated modules import each other as `warden.v1.x_pb2`; inside this
            # package they are flat modules of warden_client._pb.
            text = re.sub(r"^from warden\.v1 import (\w+) as", rf"from {PACKAGE} import \1 as", text, flags=re.M)
            text = re.sub(r"^import warden\.v1\.(\w+)", rf"import {PACKAGE}.\1", text, flags=re.M)
            text = re.sub(r"\bwarden\.v1\.(\w+_pb2)\b", rf"{PACKAGE}.\1", text)
            (out / f.name).write_text(text)


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else HERE.parent / "warden_client" / "_pb")
