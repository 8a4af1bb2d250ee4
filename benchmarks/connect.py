"""What security costs on loopback: opening a client session and a query round trip through the plain,
the usrpwd + ACL and the TLS (client certificates, usrpwd, ACL) router configs of deploy/configs.

    python benchmarks/connect.py [--repeat N]

The TLS material is made by deploy/tls/make-certs.sh in a temporary directory.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import zenoh

from deploy.launcher import free_endpoint
from protocol.keys import Keys
from protocol.transport import session_config, wait_alive

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def routers(tls: Path) -> dict[str, tuple[zenoh.Config, str, Path | None, Path | None]]:
    """name -> (router config, endpoint, learner client file, expert client file)."""
    secure = DEPLOY / "configs" / "secure"
    out = {}
    for name, router_file, clients, proto in (("plain", DEPLOY / "configs" / "plain" / "router.json5", None, "tcp"),
                                              ("usrpwd+acl", secure / "router.json5", secure, "tcp"),
                                              ("tls+usrpwd+acl", tls / "router.json5", tls, "tls")):
        endpoint = free_endpoint().replace("tcp/", f"{proto}/")
        conf = zenoh.Config.from_file(str(router_file))
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        if clients is secure:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(secure / "credentials.txt")))
        learner, expert = (clients / f"client-{r}.json5" for r in ("learner", "expert")) if clients else (None, None)
        out[name] = (conf, endpoint, learner, expert)
    return out


def client(endpoint: str, config_file: Path | None) -> zenoh.Session:
    file = str(config_file) if config_file else None
    return zenoh.open(session_config("client", connect=[endpoint], config_file=file))


def percentile(values: list[float], q: float) -> float:
    return sorted(values)[min(len(values) - 1, int(q * len(values)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=50)
    n = parser.parse_args().repeat
    keys = Keys("bench")
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([str(DEPLOY / "tls" / "make-certs.sh"), "localhost", "127.0.0.1", tmp], check=True,
                       capture_output=True)
        print(f"{'router config':<16} {'open p50':>9} {'open p95':>9} {'query p50':>10} {'query p95':>10}  (ms, n={n})")
        for name, (conf, endpoint, learner, expert) in routers(Path(tmp)).items():
            with zenoh.open(conf):
                opens = []
                for _ in range(n):
                    start = time.perf_counter()
                    session = client(endpoint, learner)
                    opens.append(time.perf_counter() - start)
                    session.close()
                with client(endpoint, expert) as answering, client(endpoint, learner) as asking:
                    queryable = answering.declare_queryable(
                        keys.expert_act, lambda q: (q.reply(q.key_expr, b"a"), q.drop()))
                    token = answering.liveliness().declare_token(keys.alive("expert", "0"))
                    wait_alive(asking, keys.alive("expert", "0"))
                    trips = []
                    for _ in range(n):
                        start = time.perf_counter()
                        if not [r.ok for r in asking.get(keys.expert_act, timeout=2.0) if r.ok is not None]:
                            raise RuntimeError(f"{name}: the query got no reply")
                        trips.append(time.perf_counter() - start)
                    token.undeclare()
                    queryable.undeclare()
            ms = [1e3 * v for v in (statistics.median(opens), percentile(opens, 0.95),
                                    statistics.median(trips), percentile(trips, 0.95))]
            print(f"{name:<16} {ms[0]:>9.2f} {ms[1]:>9.2f} {ms[2]:>10.3f} {ms[3]:>10.3f}")


if __name__ == "__main__":
    main()
