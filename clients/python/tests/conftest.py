"""A real `warden serve` for the client tests: SQLite and a temporary data directory, free ports.

The binary is $WARDEN_BIN (tests/it/python_client.rs passes the one cargo built), else
target/debug/warden under $CARGO_TARGET_DIR or the repository.
"""
import os
import pathlib
import socket
import subprocess
import sys
import time

import pytest

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
ROOT = HERE.parents[2]

from warden_client import Client  # noqa: E402


def _binary() -> str:
    if os.environ.get("WARDEN_BIN"):
        return os.environ["WARDEN_BIN"]
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return str(target / "debug" / "warden")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, data_dir: pathlib.Path):
        self.rest, self.grpc = _free_port(), _free_port()
        self.data_dir = data_dir
        env = dict(os.environ, WARDEN__LOG__FILTER="warn")
        self.log = open(data_dir / "server.log", "wb")
        self.proc = subprocess.Popen(
            [_binary(), "serve", "--rest-addr", f"127.0.0.1:{self.rest}", "--grpc-addr", f"127.0.0.1:{self.grpc}",
             "--data-dir", str(data_dir)],
            stdout=self.log, stderr=subprocess.STDOUT, env=env)
        self.url = f"http://127.0.0.1:{self.rest}"
        self.grpc_addr = f"127.0.0.1:{self.grpc}"

    def wait_ready(self, seconds: float = 60.0) -> None:
        probe = Client(self.url, self.grpc_addr, token="")
        deadline = time.monotonic() + seconds
        try:
            # Readiness is polled: the server has no other way to say it is up.
            while not probe.ready():
                if self.proc.poll() is not None:
                    raise RuntimeError(f"warden serve exited with {self.proc.returncode}: {self.tail()}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"warden serve not ready after {seconds} s: {self.tail()}")
                time.sleep(0.05)
        finally:
            probe.close()

    def tail(self) -> str:
        self.log.flush()
        return (self.data_dir / "server.log").read_text(errors="replace")[-2000:]

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("warden"))
    try:
        s.wait_ready()
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="session")
def client(server):
    with Client(server.url, grpc=server.grpc_addr, token_file=server.data_dir / "admin.token") as c:
        yield c
