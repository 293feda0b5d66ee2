"""A real Ray cluster on this machine's loopback addresses, for tests/test_engine_ray.py and
benchmarks/bench_ray.py: ``ray start --block`` processes (head 127.0.0.2, other nodes 127.0.0.3,
...; Ray turns 127.0.0.1 into the machine's outbound address), one CPU each unless told, each with
its own temp dir, and token authentication (Ray's default) with a token of its own. ``stop_all``
ends every process of the cluster by pid: each ``ray start`` gets SIGTERM, then what is left of the
process trees seen, and every process with this cluster's token path in its environment, SIGKILL.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RAY = Path(sys.executable).with_name("ray")
HEAD_IP, NODE2_IP, NODE3_IP = "127.0.0.2", "127.0.0.3", "127.0.0.4"



def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat[stat.rfind(")") + 2:].split()[1])
            kids.setdefault(ppid, []).append(int(d.name))
    return kids


def _tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    kids, out, todo = _children(), [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, [])
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


class LocalCluster:
    """``ray start --block`` processes on loopback addresses, with token authentication (Ray's
    default): the token file is this cluster's own, named by RAY_AUTH_TOKEN_PATH for every node
    and driver."""

    def __init__(self):
        self.base = Path(tempfile.mkdtemp(prefix="poiray-", dir="/tmp"))  # short: Ray's socket paths
        self.token = self.base / "token"
        self.token.write_text(secrets.token_hex(32))
        self.token.chmod(0o600)
        self.port = _free_port()
        self.address = f"{HEAD_IP}:{self.port}"
        self.env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(self.token), "RAY_USAGE_STATS_ENABLED": "0",
                    "PYTHONUNBUFFERED": "1"}
        self.nodes: dict[str, tuple[subprocess.Popen, str]] = {}
        self.seen: set[int] = set()

    def start(self, name: str, ip: str, head: bool = False, hide: Path | None = None, cpus: int = 1) -> None:
        cmd = [str(RAY), "start", "--block", "--node-ip-address", ip, "--num-cpus", str(cpus), "--temp-dir",
               str(self.base / name), "--object-store-memory", str(80 << 20), "--disable-usage-stats",
               "--resources", json.dumps({f"poi_{name}": 1})]
        cmd += (["--head", "--port", str(self.port), "--include-dashboard=false", "--dashboard-port", str(_free_port())]
                if head else ["--address", self.address])
        if hide is not None:  # this node's own mount namespace: an empty folder over ``hide``
            cmd = ["unshare", "--mount", "--propagation", "private", "sh", "-c",
                   'mount -t tmpfs poi-hidden "$0" && exec "$@"', str(hide), *cmd]
        log = self.base / f"{name}.log"
        with open(log, "wb") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=self.env, start_new_session=True,
                                    cwd=self.base)
        self.nodes[name] = (proc, ip)
        deadline = time.time() + 180
        while time.time() < deadline:
            if "Ray runtime started" in log.read_text(errors="replace"):
                self.seen.update(_tree(proc.pid))
                return
            if proc.poll() is not None:
                break
            time.sleep(0.5)
        raise AssertionError(f"ray node {name} did not start: {log.read_text(errors='replace')[-3000:]}")

    def processes(self, name: str) -> list[int]:
        pids = _tree(self.nodes[name][0].pid)
        self.seen.update(pids)
        return pids

    def raylet(self, name: str) -> int:
        pids = [p for p in self.processes(name) if "raylet/raylet" in _cmdline(p)]
        assert len(pids) == 1, pids
        return pids[0]

    def stop(self, name: str) -> None:
        proc, _ = self.nodes.pop(name)
        pids = _tree(proc.pid)
        self.seen.update(pids)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # ray start --block stops its node's processes
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        proc.wait(timeout=10)

    def stop_all(self, also_mentioning: str = "") -> None:
        for name in [n for n in self.nodes if n != "head"] + [n for n in self.nodes if n == "head"]:
            self.stop(name)
        # anything of ours still alive: started by these nodes, or running in the tests' workspaces
        time.sleep(1)
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != os.getpid():
                line = _cmdline(int(d.name))
                try:  # every process of this cluster has its token path in its environment
                    ours = f"RAY_AUTH_TOKEN_PATH={self.token}".encode() in (d / "environ").read_bytes().split(b"\0")
                except OSError:
                    ours = False
                if ours or str(self.base) in line or (also_mentioning and also_mentioning in line) \
                        or int(d.name) in self.seen and ("ray" in line or "job_worker" in line):
                    try:
                        os.kill(int(d.name), signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass
        shutil.rmtree(self.base, ignore_errors=True)
