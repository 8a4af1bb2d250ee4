"""A run across hosts: each role in its own Linux network namespace, wired to the router's namespace by a
veth pair on a bridge (10.77.0.0/24), every link TLS with client certificates and role passwords.

Needs root and iproute2 (``ip netns``); skipped with the reason elsewhere.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from conftest import ROLES_RUN_TOML, check_roles_run, make_tls_material

pytestmark = pytest.mark.system

SUBNET = "10.77.0"
ROUTER_IP = f"{SUBNET}.1"
ROUTER_NAME = "udwer-router"
PORT = 7447


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def netns_unavailable() -> str | None:
    """Why this machine cannot make network namespaces, or None if it can."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    probe = f"uwprobe{uuid.uuid4().hex[:8]}"
    try:
        ip("netns", "add", probe)
    except subprocess.CalledProcessError as exc:
        return f"ip netns add failed: {exc.stderr.strip()}"
    ip("netns", "del", probe)
    return None


class Lan:
    """Namespaces on one bridge: the router's at ``ROUTER_IP`` and one per host, all removed by ``close``
    (with every process started in them), even when making them failed half way.

    ``/etc/netns/<ns>/hosts`` (bind-mounted by ``ip netns exec``) lets a host resolve the router's name.
    """

    def __init__(self) -> None:
        self.tag = f"uw{uuid.uuid4().hex[:6]}"
        self.namespaces: list[str] = []
        self.etc_dirs: list[Path] = []
        self.procs: list[subprocess.Popen] = []
        self.router = ""

    def add_router(self) -> None:
        self.router = self._namespace("router")
        ip("-n", self.router, "link", "add", "br0", "type", "bridge")
        ip("-n", self.router, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        ip("-n", self.router, "link", "set", "br0", "up")

    def _namespace(self, name: str) -> str:
        ns = f"{self.tag}-{name}"
        ip("netns", "add", ns)
        self.namespaces.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def add_host(self, name: str) -> str:
        """A namespace with address 10.77.0.<n> on the router's bridge, knowing the router as ROUTER_NAME."""
        n = len(self.namespaces) + 1
        ns = self._namespace(name)
        port = f"{self.tag}v{n}"
        ip("link", "add", port, "netns", self.router, "type", "veth", "peer", "name", "eth0", "netns", ns)
        ip("-n", self.router, "link", "set", port, "master", "br0", "up")
        ip("-n", ns, "addr", "add", f"{SUBNET}.{n}/24", "dev", "eth0")
        ip("-n", ns, "link", "set", "eth0", "up")
        etc = Path("/etc/netns") / ns
        etc.mkdir(parents=True)
        self.etc_dirs.append(etc)
        (etc / "hosts").write_text(f"127.0.0.1 localhost\n{ROUTER_IP} {ROUTER_NAME}\n")
        return ns

    def start(self, ns: str, argv: list[str], log: Path) -> subprocess.Popen:
        """``udwer ARGV`` inside namespace ``ns`` (``ip netns exec`` execs it: the pid is udwer's)."""
        with log.open("w") as out:
            proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "deploy.cli", *argv],
                                    stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in reversed(self.procs):
            for sig, wait in ((signal.SIGTERM, 20), (signal.SIGKILL, 5)):
                if proc.poll() is not None:
                    break
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, sig)
                try:
                    proc.wait(timeout=wait)
                except subprocess.TimeoutExpired:
                    pass
        for ns in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for etc in self.etc_dirs:
            shutil.rmtree(etc, ignore_errors=True)
        if Path("/etc/netns").is_dir() and not any(Path("/etc/netns").iterdir()):
            Path("/etc/netns").rmdir()


@pytest.fixture
def lan():
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    lan = Lan()
    try:
        lan.add_router()
        yield lan
    finally:
        lan.close()


def test_a_run_across_network_namespaces_over_tls(lan, tmp_path, run_id):
    tls = make_tls_material(ROUTER_NAME, ROUTER_IP, tmp_path / "tls")
    config = tmp_path / "run.toml"
    config.write_text(ROLES_RUN_TOML)
    run_dir, logs = tmp_path / "run", tmp_path / "logs"
    logs.mkdir()
    by_name, by_ip = f"tls/{ROUTER_NAME}:{PORT}", f"tls/{ROUTER_IP}:{PORT}"
    lan.start(lan.router, ["router", "--listen", f"tls/0.0.0.0:{PORT}", "--zenoh-config", str(tls / "router.json5")],
              logs / "router.log")

    def role(name: str, credentials: str, endpoint: str, *argv: str) -> subprocess.Popen:
        return lan.start(lan.add_host(name), [*argv, "--config", str(config), "--run-id", run_id, "--connect", endpoint,
                                              "--zenoh-config", str(tls / f"client-{credentials}.json5")],
                         logs / f"{name}.log")

    roles = {
        "learner": role("learner", "learner", by_name, "learner", "--run-dir", str(run_dir)),
        "expert": role("expert", "operator", by_ip, "expert", "--id", "0"),
        "evaluator": role("evaluator", "actor", by_ip, "actor", "--eval"),
        "actor": role("actor", "actor", by_ip, "actor", "--id", "0"),
    }
    for name, proc in roles.items():
        assert proc.wait(timeout=300) == 0, f"{name}: " + (logs / f"{name}.log").read_text()[-3000:]
    check_roles_run(run_dir)
