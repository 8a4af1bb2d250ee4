"""Zenoh alone: a subscriber's memory as publishing sessions come and go (the soak's step per learner restart).

A router (``udwer router``) and a subscriber session in this process; then, ``--rounds`` times, a new client
process that declares a publisher on the subscriber's key and puts ``--size``-byte messages every 0.18 s
(the weights' rhythm) until it is killed. The resident memory of the subscriber and of the router is printed
after each round. ``--silent`` makes the new sessions declare the publisher but put nothing.

    .venv/bin/python benchmarks/zenoh_publisher_memory.py [--rounds 4] [--size 276753] [--silent]

Not in CI; no udwer role code is involved beyond the session options and the router command.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.launcher import free_endpoint  # noqa: E402
from protocol.transport import session_config  # noqa: E402

KEY = "zenoh-memory/w"


def rss_mb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) // 1024
    return 0


def publish(endpoint: str, size: int, silent: bool) -> None:
    """The publishing client: runs until killed."""
    with zenoh.open(session_config("client", connect=[endpoint])) as session:
        publisher = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        payload = os.urandom(size)
        while True:
            if not silent:
                publisher.put(payload)
            time.sleep(0.18)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--size", type=int, default=276_753)
    parser.add_argument("--silent", action="store_true")
    parser.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        publish(args.publish, args.size, args.silent)
        return
    endpoint = free_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "deploy.cli", "router", "--listen", endpoint], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    received = [0]
    try:
        time.sleep(2.0)
        with zenoh.open(session_config("client", connect=[endpoint])) as session:
            session.declare_subscriber(KEY, lambda sample: received.__setitem__(0, received[0] + 1))
            print(f"start: subscriber {rss_mb(os.getpid())} MB, router {rss_mb(router.pid)} MB", flush=True)
            for k in range(args.rounds):
                argv = [sys.executable, __file__, "--publish", endpoint, "--size", str(args.size),
                        *(["--silent"] if args.silent else [])]
                publisher = subprocess.Popen(argv)
                try:
                    time.sleep(10.0)
                finally:
                    publisher.send_signal(signal.SIGKILL)
                    publisher.wait()
                time.sleep(3.0)
                print(f"after publisher {k + 1}: subscriber {rss_mb(os.getpid())} MB, router {rss_mb(router.pid)} MB, "
                      f"{received[0]} messages received", flush=True)
    finally:
        router.terminate()
        router.wait()


if __name__ == "__main__":
    main()
