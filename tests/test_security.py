"""The router configs of deploy/configs: usrpwd authentication, the per-role ACL and TLS with client
certificates, each checked on loopback against real Zenoh sessions."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from conftest import ROLES_RUN_TOML, check_roles_run, make_tls_material, pid_alive

from deploy.launcher import endpoint_in_use, free_endpoint
from protocol.keys import Keys
from protocol.transport import session_config

CONFIGS = Path(__file__).resolve().parent.parent / "deploy" / "configs"
SECURE = CONFIGS / "secure"


@pytest.fixture(scope="session")
def tls_material(tmp_path_factory) -> Path:
    return make_tls_material("localhost", "127.0.0.1", tmp_path_factory.mktemp("tls"))


@pytest.fixture(scope="session")
def other_ca(tmp_path_factory) -> Path:
    return make_tls_material("localhost", "127.0.0.1", tmp_path_factory.mktemp("other-ca"))


@dataclasses.dataclass
class Router:
    endpoint: str
    clients: Path

    def client(self, role: str) -> str:
        return str(self.clients / f"client-{role}.json5")


def router_config(router_file: Path, listen: list[str]) -> zenoh.Config:
    """The router's config file as ``udwer router`` opens it, listening on ``listen``."""
    return session_config("router", listen=listen, config_file=str(router_file))


@pytest.fixture(params=["secure", "tls"])
def router(request, endpoint):
    """The usrpwd + ACL router, and the same ACL over TLS with client certificates."""
    if request.param == "secure":
        conf = router_config(SECURE / "router.json5", [endpoint])
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(SECURE / "credentials.txt")))
        served = Router(endpoint, SECURE)
    else:
        material = request.getfixturevalue("tls_material")
        served = Router(endpoint.replace("tcp/", "tls/"), material)
        conf = router_config(material / "router.json5", [served.endpoint])
    with zenoh.open(conf):
        yield served


def role_session(router: Router, role: str) -> zenoh.Session:
    return zenoh.open(session_config("client", connect=[router.endpoint], config_file=router.client(role)))


def open_once(endpoint: str, config_file: str | None, edits: dict) -> zenoh.Session:
    """A client session that tries its router once, so a refusal raises instead of being retried."""
    conf = session_config("client", connect=[endpoint], config_file=config_file)
    conf.insert_json5("connect/timeout_ms", "0")
    for key, value in edits.items():
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


def collect(session: zenoh.Session, key: str, into: list) -> zenoh.Subscriber:
    return session.declare_subscriber(key, lambda s: into.append((str(s.key_expr), s.payload.to_bytes())))


def eventually(condition: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return condition()


def routed(session: zenoh.Session, key: str, payload: bytes, *into: list, timeout: float = 10.0) -> bool:
    """Put ``payload`` on ``key`` until each of ``into`` has it: the router has then taken in those subscribers'
    declarations, so a message it drops afterwards is dropped by its ACL, not for want of a route."""
    def arrived() -> bool:
        return all((key, payload) in received for received in into)

    deadline = time.monotonic() + timeout
    while not arrived() and time.monotonic() < deadline:
        session.put(key, payload)
        time.sleep(0.05)
    return arrived()


def answers(session: zenoh.Session, key: str, timeout: float = 10.0) -> list[bytes]:
    """The replies to a ``get`` on ``key``, asked again until there are some (a get before the router knows the
    queryable gets none); the queryable's session declared its subscribers before it, so they are known too."""
    deadline = time.monotonic() + timeout
    while True:
        replies = [r.ok.payload.to_bytes() for r in session.get(key, timeout=3.0) if r.ok is not None]
        if replies or time.monotonic() > deadline:
            return replies
        time.sleep(0.05)


def test_roles_reach_their_keys_and_actors_cannot_forge_weights(router, run_id):
    keys = Keys(run_id)
    learner, actor, expert = (role_session(router, r) for r in ("learner", "actor", "expert"))
    try:
        at_learner, at_actor = [], []
        subs = [collect(learner, f"{keys.root}/**", at_learner), collect(actor, keys.weights, at_actor),
                collect(actor, keys.eval_acks, at_actor)]
        queryable = expert.declare_queryable(keys.expert_act, lambda q: (q.reply(q.key_expr, b"action"), q.drop()))
        replies = answers(actor, keys.expert_act)
        assert routed(actor, keys.transitions(0), b"chunk", at_learner)
        assert routed(actor, keys.eval_results, b"result", at_learner)
        assert routed(learner, keys.weights, b"real weights", at_actor)
        assert routed(learner, keys.eval_acks, b"logged", at_actor)
        actor.put(keys.weights, b"forged weights")
        expert.put(keys.weights, b"expert forgery")
        time.sleep(0.5)
        assert (keys.weights, b"forged weights") not in at_learner
        assert (keys.weights, b"expert forgery") not in at_learner + at_actor
        assert replies == [b"action"]
        for entity in (*subs, queryable):
            entity.undeclare()
    finally:
        for session in (learner, actor, expert):
            session.close()


def test_the_operator_answers_and_watches_but_cannot_publish_weights_or_transitions(router, run_id):
    keys = Keys(run_id)
    view, state = f"{keys.root}/actor/0/view", f"{keys.root}/operator/state"
    learner, actor, operator = (role_session(router, r) for r in ("learner", "actor", "operator"))
    try:
        at_learner, at_actor, at_operator, asked = [], [], [], []
        entities = [
            collect(learner, f"{keys.root}/**", at_learner),
            collect(actor, keys.weights, at_actor), collect(actor, f"{keys.root}/operator/**", at_actor),
            *(collect(operator, key, at_operator) for key in (
                f"{keys.root}/actor/*/view", f"{keys.root}/actor/*/episodes", keys.metrics_all, keys.control,
                keys.weights, f"{keys.root}/actor/*/transitions", f"{keys.root}/actor/*/credits")),
            operator.declare_queryable(keys.expert_act, lambda q: (q.reply(q.key_expr, b"person's action"), q.drop())),
            learner.declare_subscriber(keys.eval_results, lambda s: asked.append(s.payload.to_bytes())),
            operator.liveliness().declare_token(keys.alive("expert", "person")),
            operator.liveliness().declare_token(keys.alive("learner", 0)),
        ]
        replies = answers(actor, keys.expert_act)
        assert routed(actor, view, b"frame", at_operator), at_operator
        assert routed(actor, keys.episodes(0), b"episode", at_operator), at_operator
        assert routed(learner, keys.metrics("learner", 0), b"from the learner", at_operator), at_operator
        assert routed(learner, keys.control, b"from the learner", at_operator), at_operator
        assert routed(learner, keys.weights, b"from the learner", at_actor), at_actor
        assert routed(operator, state, b"watching actor 0", at_learner, at_actor), (at_learner, at_actor)
        assert routed(operator, keys.metrics("expert", "person"), b"answers 1", at_learner), at_learner
        for key in (keys.weights, keys.transitions(0), keys.credits(0), keys.eval_results):
            operator.put(key, b"operator forgery")
        actor.put(keys.transitions(0), b"chunk")
        learner.put(keys.credits(0), b"from the learner")
        alive = {str(r.ok.key_expr) for r in learner.liveliness().get(f"{keys.root}/alive/**", timeout=2.0)
                 if r.ok is not None}
        time.sleep(0.5)
        assert replies == [b"person's action"]
        assert alive == {keys.alive("expert", "person")}
        assert not [m for m in at_learner + at_actor if m[1] == b"operator forgery"] and asked == []
        hidden = {(keys.weights, b"from the learner"), (keys.credits(0), b"from the learner"),
                  (keys.transitions(0), b"chunk")}
        assert not hidden & set(at_operator)
        for entity in entities:
            entity.undeclare()
    finally:
        for session in (learner, actor, operator):
            session.close()


@pytest.mark.parametrize("edits", [
    pytest.param({"transport/auth/usrpwd/password": "not-the-password"}, id="wrong-password"),
    pytest.param({"transport/auth/usrpwd/user": None, "transport/auth/usrpwd/password": None}, id="no-credentials"),
])
def test_a_client_without_its_password_is_refused(router, edits):
    with open_once(router.endpoint, router.client("actor"), {}):
        pass
    with pytest.raises(zenoh.ZError):
        open_once(router.endpoint, router.client("actor"), edits)


def test_a_client_without_any_config_is_refused(router):
    with pytest.raises(zenoh.ZError):
        open_once(router.endpoint, None, {})


TLS = "transport/link/tls/"


@pytest.mark.parametrize("wrong", [
    pytest.param(lambda other: {TLS + "connect_certificate": str(other / "client-actor.pem"),
                                TLS + "connect_private_key": str(other / "client-actor.key")},
                 id="client-certificate-of-another-ca"),
    pytest.param(lambda other: {TLS + "root_ca_certificate": str(other / "ca.pem")}, id="trusts-another-ca"),
    pytest.param(lambda other: {TLS + "enable_mtls": False, TLS + "connect_certificate": None,
                                TLS + "connect_private_key": None}, id="no-client-certificate"),
])
def test_a_wrong_certificate_is_refused(tls_material, other_ca, endpoint, wrong):
    tls = endpoint.replace("tcp/", "tls/")
    client = str(tls_material / "client-actor.json5")
    with zenoh.open(router_config(tls_material / "router.json5", [tls])):
        with open_once(tls, client, {}):
            pass
        with pytest.raises(zenoh.ZError):
            open_once(tls, client, wrong(other_ca))


def test_tls_verifies_the_router_name_against_its_certificate(tls_material, endpoint):
    port = endpoint.rpartition(":")[2]
    named, unnamed = (f"tls/{host}:{port}" for host in ("localhost", "127.0.0.2"))
    client = str(tls_material / "client-actor.json5")
    with zenoh.open(router_config(tls_material / "router.json5", [f"tls/127.0.0.1:{port}", f"tls/127.0.0.2:{port}"])):
        with open_once(named, client, {}):
            pass
        with pytest.raises(zenoh.ZError):
            open_once(unnamed, client, {})


def test_the_tls_router_does_not_listen_on_plain_tcp(tls_material, endpoint):
    with pytest.raises(zenoh.ZError, match="Unsupported protocol: tcp"):
        zenoh.open(router_config(tls_material / "router.json5", [endpoint.replace("tcp/", "tls/"), free_endpoint()]))


def test_udwer_router_listens_where_its_config_says_unless_told(tmp_path, endpoint):
    config = tmp_path / "router.json5"
    config.write_text(json.dumps({"listen": {"endpoints": [endpoint]}}))
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "router", "--zenoh-config", str(config)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert eventually(lambda: endpoint_in_use(endpoint), timeout=30.0)
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_the_tls_router_has_the_acl_of_the_secure_router(tls_material):
    secure = zenoh.Config.from_file(str(SECURE / "router.json5"))
    for tls in (CONFIGS / "tls" / "router.json5", tls_material / "router.json5"):
        assert zenoh.Config.from_file(str(tls)).get_json("access_control") == secure.get_json("access_control")


def test_every_shipped_config_loads_and_tls_material_has_no_placeholders(tls_material):
    shipped = sorted(CONFIGS.glob("*/*.json5"))
    assert {p.parent.name for p in shipped} == {"plain", "secure", "tls"}
    for path in [*shipped, *tls_material.glob("*.json5")]:
        zenoh.Config.from_file(str(path))
    written = "".join(p.read_text() for p in [*tls_material.glob("*.json5"), tls_material / "credentials.txt"])
    assert "change-me" not in written
    assert {line.split(":")[0] for line in (tls_material / "credentials.txt").read_text().splitlines()} == {
        "learner", "actor", "expert", "operator", "observer"}


@pytest.mark.system
def test_a_run_of_separately_started_roles_through_the_secure_router(tmp_path, endpoint, run_id):
    """The multi-host recipe on one machine: router, learner, expert, evaluator and actor each started
    with its own ``udwer <role>`` command and credentials."""
    config = tmp_path / "run.toml"
    config.write_text(ROLES_RUN_TOML)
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
        check_roles_run(run_dir)
    finally:
        for proc in reversed(procs):
            if pid_alive(proc.pid) and proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
