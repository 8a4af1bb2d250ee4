"""The secure router config (deploy/configs/secure): usrpwd authentication and per-role ACL, on loopback."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from protocol.keys import Keys
from protocol.transport import session_config

SECURE = Path(__file__).resolve().parent.parent / "deploy" / "configs" / "secure"


@pytest.fixture
def secure_router(endpoint):
    conf = zenoh.Config.from_file(str(SECURE / "router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(SECURE / "credentials.txt")))
    with zenoh.open(conf) as router:
        yield router


def role_session(role: str, endpoint: str) -> zenoh.Session:
    return zenoh.open(session_config("client", connect=[endpoint], config_file=str(SECURE / f"client-{role}.json5")))


def collect(session: zenoh.Session, key: str, into: list) -> zenoh.Subscriber:
    return session.declare_subscriber(key, lambda s: into.append((str(s.key_expr), s.payload.to_bytes())))


def test_roles_reach_their_keys_and_actors_cannot_forge_weights(secure_router, endpoint, run_id):
    keys = Keys(run_id)
    learner, actor, expert = (role_session(r, endpoint) for r in ("learner", "actor", "expert"))
    try:
        at_learner, at_actor = [], []
        subs = [collect(learner, f"{keys.root}/**", at_learner), collect(actor, keys.weights, at_actor)]
        queryable = expert.declare_queryable(keys.expert_act, lambda q: (q.reply(q.key_expr, b"action"), q.drop()))
        time.sleep(1.0)
        actor.put(keys.transitions(0), b"chunk")
        actor.put(keys.weights, b"forged weights")
        learner.put(keys.weights, b"real weights")
        replies = [r.ok.payload.to_bytes() for r in actor.get(keys.expert_act, timeout=3.0) if r.ok is not None]
        time.sleep(1.0)
        assert (keys.transitions(0), b"chunk") in at_learner
        assert (keys.weights, b"forged weights") not in at_learner
        assert (keys.weights, b"real weights") in at_actor
        assert replies == [b"action"]
        expert.put(keys.weights, b"expert forgery")
        time.sleep(0.5)
        assert (keys.weights, b"expert forgery") not in at_learner + at_actor
        for entity in (*subs, queryable):
            entity.undeclare()
    finally:
        for session in (learner, actor, expert):
            session.close()


def test_a_wrong_password_is_refused(secure_router, endpoint):
    conf = zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "actor", "password": "not-the-password"}}}}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_run_of_separately_started_roles_through_the_secure_router(tmp_path, endpoint, run_id):
    """The multi-host recipe on one machine: router, learner, expert, evaluator and actor each started
    with its own ``udwer <role>`` command and credentials."""
    import subprocess
    import sys

    from conftest import pid_alive

    config = tmp_path / "run.toml"
    config.write_text("[run]\nsteps = 1200\n[learner]\nlearning_starts = 256\nbatch_size = 64\nweights_every = 20\n"
                      "[network]\nhidden = [32, 32]\n[eval]\nepisodes = 2\nscreen_episodes = 0\nevery_steps = 100000\n")
    run_dir = tmp_path / "run"
    common = ["--config", str(config), "--run-id", run_id, "--connect", endpoint]
    udwer = [sys.executable, "-m", "deploy.cli"]
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(name: str, argv: list[str], cwd: Path | None = None) -> subprocess.Popen:
        with (logs / f"{name}.log").open("w") as out:
            return subprocess.Popen([*udwer, *argv], stdout=out, stderr=subprocess.STDOUT, cwd=cwd)

    procs = [start("router", ["router", "--listen", endpoint, "--zenoh-config", "router.json5"], cwd=SECURE)]
    try:
        time.sleep(1.5)
        procs.append(start("learner", ["learner", *common, "--run-dir", str(run_dir),
                                       "--zenoh-config", str(SECURE / "client-learner.json5")]))
        procs.append(start("expert", ["expert", *common, "--zenoh-config", str(SECURE / "client-expert.json5")]))
        procs.append(start("evaluator", ["actor", "--eval", *common, "--zenoh-config", str(SECURE / "client-actor.json5")]))
        procs.append(start("actor", ["actor", "--id", "0", *common, "--zenoh-config", str(SECURE / "client-actor.json5")]))
        for proc in procs[1:]:
            assert proc.wait(timeout=240) == 0, (logs / "learner.log").read_text()[-2000:]
        stats = json.loads((run_dir / "learner_stats.json").read_text())
        assert stats["transitions"]["stored"] == stats["transitions"]["sent"] == 1200
        assert stats["expert_steps"] > 0 and stats["weight_version"] > 1
        assert stats["final_eval"]["episodes"] == 2
        assert stats["learner_protocol_errors"] == 0
    finally:
        for proc in reversed(procs):
            if pid_alive(proc.pid) and proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
