"""Fixtures: live `shearflow up` servers (fresh data directory, loopback, port 0) and tiny
cases. The binary is `--shearflow-bin PATH`, else `$SHEARFLOW_BIN`, else `shearflow` on
PATH."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional

import pytest

import shearflow

REPO = Path(__file__).resolve().parents[3]
READY_WITHIN = 60.0


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--shearflow-bin", default=None, help="path to the shearflow binary")


@pytest.fixture(scope="session")
def binary(pytestconfig: pytest.Config) -> str:
    path = (
        pytestconfig.getoption("--shearflow-bin")
        or os.environ.get("SHEARFLOW_BIN")
        or shutil.which("shearflow")
    )
    if not path or not os.access(path, os.X_OK):
        raise pytest.UsageError(
            "the tests need a shearflow binary: --shearflow-bin PATH, $SHEARFLOW_BIN or "
            f"shearflow on PATH (got {path!r})"
        )
    return path


class Server:
    """A running `shearflow up`."""

    def __init__(self, binary: str, data: Path, workers: int, env: Optional[Dict[str, str]] = None,
                 args: Optional[List[str]] = None):
        self.data = data
        self.log = data.parent / f"{data.name}.log"
        environment = dict(os.environ, RUST_LOG="warn")
        environment.pop("SHEARFLOW_TOKEN", None)
        environment.update(env or {})
        with open(self.log, "wb") as log:
            self.process = subprocess.Popen(
                [binary, "up", "--workers", str(workers), "--data", str(data),
                 "--bind", "127.0.0.1:0", *(args or [])],
                stdout=log, stderr=subprocess.STDOUT, env=environment,
            )
        deadline = time.monotonic() + READY_WITHIN
        self.url = ""
        while time.monotonic() < deadline:
            text = self.log.read_text(errors="replace")
            found = re.search(r"^shearflow: serving (http://\S+)", text, re.M)
            if found and re.search(r"^shearflow: ready", text, re.M):
                self.url = found.group(1)
                return
            if self.process.poll() is not None:
                break
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"shearflow up did not get ready:\n{self.log.read_text(errors='replace')}")

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


@pytest.fixture(scope="session")
def server(binary: str, tmp_path_factory: pytest.TempPathFactory):
    """A server with one local worker."""
    s = Server(binary, tmp_path_factory.mktemp("up") / "data", workers=1)
    yield s
    s.stop()


@pytest.fixture(scope="session")
def idle_server(binary: str, tmp_path_factory: pytest.TempPathFactory):
    """A server without workers: every run stays queued until it is cancelled."""
    s = Server(binary, tmp_path_factory.mktemp("idle") / "data", workers=0)
    yield s
    s.stop()


@pytest.fixture
def client(server: Server):
    with shearflow.Client(server.url) as c:
        yield c


@pytest.fixture
def idle_client(idle_server: Server):
    with shearflow.Client(idle_server.url) as c:
        yield c


def tiny_case(name: str = "tiny", t_end: float = 1.0, sample_every: float = 0.1, **fluid) -> dict:
    """A Giesekus case on an 8-cell grid (about 45 steps per time unit; t_end = 10 takes
    about 0.3 s of one core)."""
    return {
        "name": name,
        "domain": {"lx": 0.5, "ly": 1.0, "lz": 0.5},
        "flow": {"re": 0.5},
        "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091, **fluid},
        "numerics": {"cells": 8},
        "run": {"t_end": t_end, "sample_every": sample_every},
    }


TINY_TOML = """\
name = "tiny"

[domain]
lx = 0.5
ly = 1.0
lz = 0.5

[flow]
re = 0.5

[fluid]
model = "giesekus"
de = 1.0
alpha = 0.2
eta_r = 0.091

[numerics]
cells = 8

[run]
t_end = 1.0
sample_every = 0.1
"""


class CuttingProxy:
    """A TCP proxy in front of a server that breaks every connection carrying an event
    stream (`GET .../events`) after a byte budget of its answer (the budgets are taken in
    turn), as a network failure would: mid-event as often as not. Other requests pass
    whole. It records the head of every request it forwards."""

    def __init__(self, url: str, budgets: List[int]):
        host, port = url.removeprefix("http://").split(":")
        self.upstream = (host, int(port.rstrip("/")))
        self.budgets = budgets
        self.heads: List[str] = []
        self.cuts = 0
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._listener.getsockname()[1]}"
        self._closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    def close(self) -> None:
        self._closed = True
        self._listener.close()

    def event_heads(self) -> List[str]:
        with self._lock:
            return [h for h in self.heads if "/events " in h.split("\r\n", 1)[0]]

    def _accept(self) -> None:
        while not self._closed:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        upstream = socket.create_connection(self.upstream)
        try:
            head = b""
            while b"\r\n\r\n" not in head:
                chunk = client.recv(65536)
                if not chunk:
                    return
                head += chunk
            text = head.decode("latin-1")
            cut = "/events " in text.split("\r\n", 1)[0]
            # As a reverse proxy does: the server accepts only its own Host.
            host = f"{self.upstream[0]}:{self.upstream[1]}"
            head = re.sub(rb"(?im)^host:[^\r\n]*", b"Host: " + host.encode(), head, count=1)
            with self._lock:
                self.heads.append(text)
                budget = self.budgets[len(self.heads) % len(self.budgets)]
            upstream.sendall(head)
            threading.Thread(target=self._pump, args=(client, upstream), daemon=True).start()
            sent = 0
            while True:
                data = upstream.recv(65536)
                if not data:
                    return
                if cut and sent + len(data) >= budget:
                    client.sendall(data[: budget - sent])
                    with self._lock:
                        self.cuts += 1
                    return
                client.sendall(data)
                sent += len(data)
        except OSError:
            return
        finally:
            for s in (client, upstream):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    return
                dst.sendall(data)
        except OSError:
            return
