"""Zenoh alone: a subscriber's memory as publishing sessions come and go (the soak's step per learner restart).

A router (a child of this script, in a session opened like ``udwer router``'s) and a subscriber session in
this process; then, ``--rounds`` times, a new publishing session on the subscriber's key that puts
``--size``-byte messages every 0.18 s (the weights' rhythm) for ``--seconds`` and is then ended. After each
round the script prints, for the subscriber and the router: resident memory, locked memory (``VmLck``),
threads, and the resident memory by kind of mapping from ``/proc/PID/smaps`` (``heap``: the brk heap and
anonymous mappings; ``shm``: shared-memory segments, ``/dev/shm`` and memfd; ``file``: mapped files).

    .venv/bin/python benchmarks/zenoh_publisher_memory.py [--rounds 4] [--seconds 10] [--size 276753]
        [--silent] [--end kill|term] [--publisher process|session] [--trim]
        [--congestion block|drop] [--priority NAME] [--express] [--reliability reliable|best_effort]
        [--zenoh KEY=JSON5]...

``--publisher process`` starts a new process per round, ended with ``--end`` (SIGKILL or SIGTERM);
``session`` opens a new session per round in one long-lived publishing process and closes it.
``--zenoh`` inserts a key into every session's config (router, subscriber, publishers) after udwer's own
options: udwer's sessions have Zenoh's shared memory off, and ``--zenoh transport/shared_memory/enabled=true``
brings back the step of ~19 MB per publishing process (docs/RELIABILITY.md). ``--trim`` calls glibc's
``malloc_trim(0)`` in the subscriber after each round and prints its resident memory after that too.
Environment variables (``MALLOC_ARENA_MAX``, ``LD_PRELOAD``...) reach every process.

Not in CI; no udwer role code is involved beyond the session options. It needs only ``zenoh``, ``numpy``
and ``msgpack`` beside this checkout, so it also runs in a throwaway venv with another eclipse-zenoh.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from importlib.metadata import version
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol.transport import session_config  # noqa: E402

KEY = "zenoh-memory/w"
RHYTHM_S = 0.18


def free_endpoint() -> str:
    """A loopback TCP endpoint free now (deploy.launcher's, which this script cannot import in a bare venv)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def memory(pid: int) -> dict[str, int]:
    """Resident MB in all and by kind of mapping, locked MB and threads of process ``pid``."""
    status = {line.split(":")[0]: line.split()[1] for line in Path(f"/proc/{pid}/status").read_text().splitlines()
              if line.startswith(("VmRSS:", "VmLck:"))}
    kinds = {"heap": 0, "shm": 0, "file": 0}
    kind = "heap"
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        fields = line.split()
        if "-" in fields[0] and len(fields) >= 5:
            path = fields[5] if len(fields) > 5 else ""
            kind = "shm" if path.startswith(("/dev/shm/", "/memfd:")) else "file" if path.startswith("/") else "heap"
        elif fields[0] == "Rss:":
            kinds[kind] += int(fields[1])
    return {"rss": int(status["VmRSS"]) // 1024, "locked": int(status["VmLck"]) // 1024,
            "threads": len(os.listdir(f"/proc/{pid}/task")), **{k: v // 1024 for k, v in kinds.items()}}


def describe(name: str, m: dict[str, int]) -> str:
    return (f"{name} {m['rss']:4d} MB (heap {m['heap']}, shm {m['shm']}, file {m['file']}, locked {m['locked']}, "
            f"{m['threads']} threads)")


def configured(conf: zenoh.Config, settings: list[str]) -> zenoh.Config:
    for setting in settings:
        key, value = setting.split("=", 1)
        conf.insert_json5(key, value)
    return conf


def serve_router(endpoint: str, settings: list[str]) -> None:
    """The router: runs until SIGTERM."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(configured(session_config("router", listen=[endpoint]), settings)):
        stop.wait()


def publish(endpoint: str, args: argparse.Namespace) -> None:
    """The publishing process: one session until killed, or with ``--publisher session`` a new session per round
    (each closed after ``--seconds``, announced on stdout)."""
    options = {"congestion_control": getattr(zenoh.CongestionControl, args.congestion.upper())}
    if args.express:
        options["express"] = True
    if args.reliability != "reliable":
        options["reliability"] = zenoh.Reliability.BEST_EFFORT
    if args.priority is not None:
        options["priority"] = getattr(zenoh.Priority, args.priority.upper())
    payload = os.urandom(args.size)
    for _ in range(args.rounds if args.publisher == "session" else 1):
        with zenoh.open(configured(session_config("client", connect=[endpoint]), args.zenoh)) as session:
            publisher = session.declare_publisher(KEY, **options)
            deadline = time.monotonic() + (args.seconds if args.publisher == "session" else float("inf"))
            while time.monotonic() < deadline:
                if not args.silent:
                    publisher.put(payload)
                time.sleep(RHYTHM_S)
        print("closed", flush=True)
        time.sleep(1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=10.0, help="life of each publishing session")
    parser.add_argument("--size", type=int, default=276_753)
    parser.add_argument("--silent", action="store_true", help="declare the publisher, put nothing")
    parser.add_argument("--end", choices=("kill", "term"), default="kill", help="signal ending a publisher process")
    parser.add_argument("--publisher", choices=("process", "session"), default="process")
    parser.add_argument("--trim", action="store_true", help="malloc_trim(0) in the subscriber after each round")
    parser.add_argument("--congestion", choices=("block", "drop"), default="block")
    parser.add_argument("--priority", help="a zenoh.Priority name, e.g. real_time, data, background")
    parser.add_argument("--express", action="store_true")
    parser.add_argument("--reliability", choices=("reliable", "best_effort"), default="reliable")
    parser.add_argument("--zenoh", action="append", default=[], metavar="KEY=JSON5")
    parser.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--router", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args, passed = parser.parse_args(), sys.argv[1:]
    if args.router:
        serve_router(args.router, args.zenoh)
        return
    if args.publish:
        publish(args.publish, args)
        return
    endpoint = free_endpoint()
    router = subprocess.Popen([sys.executable, __file__, "--router", endpoint, *passed])
    publisher_argv = [sys.executable, __file__, "--publish", endpoint, *passed]
    received = [0]
    trim = ctypes.CDLL("libc.so.6").malloc_trim if args.trim else None
    env = " ".join(f"{k}={v}" for k, v in sorted(os.environ.items()) if k.startswith("MALLOC_") or k == "LD_PRELOAD")
    print(f"eclipse-zenoh {version('eclipse-zenoh')}, {' '.join(passed) or 'defaults'} {env}", flush=True)
    try:
        time.sleep(2.0)
        conf = configured(session_config("client", connect=[endpoint]), args.zenoh)
        with zenoh.open(conf) as session:
            session.declare_subscriber(KEY, lambda sample: received.__setitem__(0, received[0] + 1))
            print(f"start:   {describe('subscriber', memory(os.getpid()))}; {describe('router', memory(router.pid))}",
                  flush=True)
            long_lived = subprocess.Popen(publisher_argv, stdout=subprocess.PIPE, text=True) \
                if args.publisher == "session" else None
            try:
                for k in range(args.rounds):
                    if long_lived is not None:
                        long_lived.stdout.readline()
                    else:
                        publisher = subprocess.Popen(publisher_argv)
                        try:
                            time.sleep(args.seconds)
                        finally:
                            publisher.send_signal(signal.SIGKILL if args.end == "kill" else signal.SIGTERM)
                            publisher.wait()
                    time.sleep(3.0)
                    line = (f"round {k + 1:2d}: {describe('subscriber', memory(os.getpid()))}; "
                            f"{describe('router', memory(router.pid))}; {received[0]} messages")
                    if trim is not None:
                        trim(0)
                        line += f"; subscriber after malloc_trim {memory(os.getpid())['rss']} MB"
                    print(line, flush=True)
            finally:
                if long_lived is not None:
                    long_lived.kill()
                    long_lived.wait()
    finally:
        router.terminate()
        router.wait()


if __name__ == "__main__":
    main()
