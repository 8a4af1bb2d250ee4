"""Zenoh sessions as every role opens them (``protocol.transport.session_config``), over loopback."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import zenoh

from protocol.transport import session_config

ROOT = Path(__file__).resolve().parent.parent

PUBLISHER = """
import sys, time, zenoh
from protocol.transport import session_config
with zenoh.open(session_config("client", connect=[sys.argv[1]])) as session:
    publisher = session.declare_publisher(sys.argv[2])
    while True:
        publisher.put(bytes(8000))
        time.sleep(0.02)
"""


def shared_memory_mapped_kb() -> int:
    """Size of the shared-memory segments (``/dev/shm``, memfd) mapped into this process."""
    total, shared = 0, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        fields = line.split()
        if "-" in fields[0] and len(fields) >= 5:
            shared = len(fields) > 5 and fields[5].startswith(("/dev/shm/", "/memfd:"))
        elif fields[0] == "Size:" and shared:
            total += int(fields[1])
    return total


def test_a_publisher_in_another_process_maps_no_shared_memory_here_for_good(endpoint, run_id):
    """With Zenoh's shared-memory transport each new local process that puts messages above 3 kB maps its
    16 MB pool into every subscriber and the router, locked, until they exit: each learner restart cost every
    actor ~20-40 MB (docs/RELIABILITY.md). udwer's sessions have it off; the router here is in this process too."""
    key, received, enough = f"udwer/{run_id}/memory", [0], threading.Event()

    def count(_sample: zenoh.Sample) -> None:
        received[0] += 1
        if received[0] >= 20:
            enough.set()

    with zenoh.open(session_config("router", listen=[endpoint])), \
            zenoh.open(session_config("client", connect=[endpoint])) as session:
        before = shared_memory_mapped_kb()
        session.declare_subscriber(key, count)
        publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, key], cwd=ROOT)
        try:
            assert enough.wait(60), f"{received[0]} messages"
        finally:
            publisher.kill()
            publisher.wait()
        assert shared_memory_mapped_kb() == before
