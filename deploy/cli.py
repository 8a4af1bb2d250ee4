"""The ``udwer`` command: ``run`` a whole local job, or start one role for a multi-host run.

Role subcommands import only their own package, so an actor process never loads torch.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import sys
import time
from pathlib import Path

from deploy.supervise import BAD_INPUT_EXIT
from protocol.codec import PROTOCOL_VERSION
from protocol.config import ALGOS, EXPERTS, Config, ConfigError, load_config, to_toml
from protocol.keys import check_run_id
from protocol.records import FormatError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
BUSES = ("zenoh", "memory")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def _log_level(parser: argparse.ArgumentParser, default: str = "INFO") -> None:
    parser.add_argument("--log-level", default=default, type=str.upper, choices=LOG_LEVELS,
                        help="what this process logs to stderr: %(choices)s (default %(default)s)")


def _version() -> str:
    try:
        version = importlib.metadata.version("udwer")
    except importlib.metadata.PackageNotFoundError:
        version = "(not installed)"
    return f"udwer {version}, wire protocol {PROTOCOL_VERSION}, Python {sys.version.split()[0]}"


def _common(parser: argparse.ArgumentParser, connect: bool = True) -> None:
    """Options every config-reading command takes; roles that join a router also take ``--connect`` and
    ``--zenoh-config``."""
    parser.add_argument("--config", help="run config (TOML or JSON); embedded defaults otherwise")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one config value (repeatable)")
    parser.add_argument("--run-id", default="default", type=check_run_id, help="key prefix udwer/<run-id>/")
    if connect:
        parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                            help=f"Zenoh router endpoint (repeatable; default {DEFAULT_ENDPOINT})")
        parser.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (auth, TLS); endpoints still apply")
    _log_level(parser)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="udwer", description="Uncertainty-based dynamic weighted experience "
                                     "replay for human-in-the-loop DRL, as a distributed actor-learner system.")
    parser.add_argument("--version", action="version", version=_version(),
                        help="print the version of udwer, of its wire protocol (roles must match) and of Python")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a whole job locally: router, learner, actors, evaluator, expert")
    _common(run, connect=False)
    run.set_defaults(run_id=None)
    run.add_argument("--env", help="gymnasium env id with discrete actions (run.env_id)")
    run.add_argument("--algo", choices=ALGOS, help="run.algo")
    run.add_argument("--expert", choices=EXPERTS, help="expert.backend (human: a person at the operator page)")
    run.add_argument("--http", metavar="HOST:PORT", help="operator.http: where the human backend serves its page")
    run.add_argument("--guidance", nargs="+", metavar="FILE", type=lambda p: str(Path(p).resolve()),
                     help="run.guidance: guidance datasets of earlier runs to preload as expert rows")
    run.add_argument("--actors", type=int, help="actor processes (run.actors)")
    run.add_argument("--envs", type=int, help="envs per actor process, each a logical actor (actor.envs)")
    run.add_argument("--steps", type=int, help="total env steps over all actors (run.steps)")
    run.add_argument("--seed", type=int, help="run.seed")
    run.add_argument("--run-dir", help="output directory (default runs/<run-id>)")
    run.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint of the embedded router")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--overwrite", action="store_true", help="delete an earlier run in --run-dir first")
    run.add_argument("--resume", metavar="RUN_DIR", help="continue the interrupted run in RUN_DIR with its own config "
                     "and run id, from its last checkpoint (no other config options)")
    run.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")
    run.add_argument("--bus", choices=BUSES, default="zenoh", help="zenoh: every role its own process over an "
                     "embedded router; memory: the whole job in this process on the in-memory bus and a virtual "
                     "clock, so that one config and seed give the same run bit for bit (no person as the expert)")

    config = sub.add_parser("config", help="print the resolved config as TOML, each field with its meaning")
    _common(config, connect=False)
    config.add_argument("--algo", choices=ALGOS, help="run.algo")
    config.add_argument("--env", help="run.env_id")

    study = sub.add_parser("study", help="every (method, seed) as a full run, resumable; then the report")
    study.add_argument("--algos", default=",".join(ALGOS), help="comma-separated methods")
    study.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,5")
    study.add_argument("--steps", type=int, help="env steps per run (run.steps)")
    study.add_argument("--episodes", type=int, help="training episodes per run at most (run.max_episodes)")
    study.add_argument("--expert", choices=EXPERTS, help="expert.backend")
    study.add_argument("--config", help="base run config (TOML or JSON)")
    study.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="override one config value of every run (repeatable)")
    study.add_argument("--out", required=True, help="study directory (one run directory per method and seed)")
    study.add_argument("--bus", choices=BUSES, default="zenoh", help="zenoh: each run a multi-process job, one "
                       "after the other; memory: each run one process on the in-memory bus (repeatable), as many "
                       "in parallel as there are cores")
    _log_level(study)

    report = sub.add_parser("report", help="figures 3-5 and report.md from run or study directories")
    report.add_argument("paths", nargs="+", help="run directories or study directories")
    report.add_argument("--out", help="output directory (default: the first path)")
    _log_level(report)

    play = sub.add_parser("play", help="watch a run's greedy agent: an MP4 or GIF of its episodes, each episode's "
                          "return and outcome")
    play.add_argument("run_dir", metavar="RUN_DIR", help="the run directory (runs/<run-id>)")
    play.add_argument("--weights", choices=("solved", "best", "final"), default="solved",
                      help="checkpoints/solved.ckpt (the weights whose evaluation solved the task; default), "
                      "checkpoints/best.ckpt (those of the best evaluation: the policy the run delivers) or "
                      "checkpoints/final.ckpt (the learner's last weights)")
    play.add_argument("--episodes", type=int, default=3, help="episodes to play (default 3)")
    play.add_argument("--out", metavar="FILE", help="the clip, .mp4 or .gif (default RUN_DIR/play-<weights>.mp4)")
    play.add_argument("--seed", type=int, help="reset seed of the first episode, episode i gets seed + i (default: "
                      "the run's evaluation actor's, so the episodes are those of its first evaluation)")
    _log_level(play, "WARNING")

    bench = sub.add_parser("bench", help="every hot path beside its limit (learner, transport, scaling, solve)")
    bench.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    bench.add_argument("--quick", action="store_true", help="tiny sizes, no default run (CI)")
    _log_level(bench, "WARNING")

    router = sub.add_parser("router", help="a Zenoh router (Python session in router mode)")
    router.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help=f"repeatable; default: the --zenoh-config file's endpoints, else {DEFAULT_ENDPOINT}")
    router.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="other routers")
    router.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (auth, TLS); --listen and --connect, "
                        "when given, replace its endpoints")
    _log_level(router)

    learner = sub.add_parser("learner", help="the learner role")
    _common(learner)
    learner.add_argument("--run-dir", required=True, help="where the learner writes its logs, checkpoints, guidance "
                         "dataset and learner_stats.json")

    actor = sub.add_parser("actor", help="a training actor process, or with --eval the evaluation actor")
    _common(actor)
    actor.add_argument("--id", type=int, default=0, help="the actor process's index P (0 .. run.actors - 1); it "
                       "hosts logical actors P*actor.envs .. P*actor.envs + actor.envs - 1")
    actor.add_argument("--eval", action="store_true", help="be the evaluation actor: the greedy agent alone on the "
                       "learner's weights, no expert, nothing stored (then --id is not used)")
    actor.add_argument("--journal", metavar="DIR", help="keep each lane's journal in DIR, so a restarted actor "
                       "continues where it stopped; the evaluator keeps there the result the learner has not "
                       "acknowledged (udwer run passes <run_dir>/journal)")

    expert = sub.add_parser("expert", help="the expert service")
    _common(expert)
    expert.add_argument("--id", default="0", help="the expert service's name: its liveliness token and the file "
                        "of its answers, <run-dir>/expert/<id>.msgpack (default %(default)s)")
    expert.add_argument("--run-dir", help="where the answers are recorded")
    expert.add_argument("--backend", choices=EXPERTS, help="expert.backend (human: a person at the operator page)")
    expert.add_argument("--http", metavar="HOST:PORT", help="operator.http: where the human backend serves its page")
    return parser


def _flag_overrides(args: argparse.Namespace, flags: dict[str, str]) -> list[str]:
    out = list(args.overrides)
    for flag, key in flags.items():
        value = getattr(args, flag, None)
        if value is not None:
            out.append(f"{key}={json.dumps(value)}" if isinstance(value, (str, list)) else f"{key}={value}")
    return out


RUN_FLAGS = {"env": "run.env_id", "algo": "run.algo", "expert": "expert.backend", "actors": "run.actors",
             "envs": "actor.envs", "steps": "run.steps", "seed": "run.seed", "http": "operator.http", "guidance": "run.guidance"}
EXPERT_FLAGS = {"backend": "expert.backend", "http": "operator.http"}


def _resume(args: argparse.Namespace) -> int:
    from deploy.launcher import run
    from deploy.supervise import read_launch

    run_dir = Path(args.resume)
    try:
        launch = read_launch(run_dir)
    except FileNotFoundError as exc:
        print(f"udwer: {exc}", file=sys.stderr)
        return 2
    if launch["parts"] and launch["parts"][-1]["status"] == "ended":
        print(f"udwer: the run in {run_dir} has ended; nothing to resume", file=sys.stderr)
        return 2
    cfg = load_config(str(run_dir / "config.json"))
    return run(cfg, launch["run_id"], run_dir, args.listen, progress=not args.no_progress, resume=True)


def _play(args: argparse.Namespace) -> int:
    from deploy.play import play
    from learner.durable import CheckpointError

    try:
        played = play(Path(args.run_dir), args.weights, args.episodes, Path(args.out) if args.out else None, args.seed)
    except (FileNotFoundError, ValueError, CheckpointError) as exc:
        print(f"udwer play: {exc}", file=sys.stderr)
        return 2
    for i, (episode, seed) in enumerate(zip(played.episodes, played.seeds)):
        print(f"episode {i + 1} (seed {seed}): return {episode.ret:.3f}, {episode.outcome}, {episode.length} steps")
    returns = [e.ret for e in played.episodes]
    print(f"mean return {sum(returns) / len(returns):.3f} over {len(returns)} episodes; {played.frames} frames "
          f"in {played.out}")
    return 0


def _print_report(report: Path) -> None:
    """The statistics a report's directory holds, then the report's path."""
    from deploy.comparison import STATISTICS_MD

    print((report.parent / STATISTICS_MD).read_text() + str(report))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.command == "router":
            from deploy.router import main as router_main

            listen = args.listen or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
            return router_main(listen, args.connect, args.zenoh_config)
        if args.command == "bench":
            from deploy.bench import main as bench_main

            return bench_main(args.json, args.quick)
        if args.command == "report":
            from deploy.report import write_report

            try:
                _print_report(write_report([Path(p) for p in args.paths], Path(args.out or args.paths[0])))
            except FileNotFoundError as exc:
                print(f"udwer report: {exc}", file=sys.stderr)
                return 2
            return 0
        if args.command == "play":
            return _play(args)
        if args.command == "study":
            from deploy.study import StudyFailed, parse_seeds, run_study

            algos = args.algos.split(",")
            unknown = sorted(set(algos) - set(ALGOS))
            if unknown:
                raise ConfigError(f"--algos: unknown {unknown}, known {list(ALGOS)}")
            extra = [f"run.steps={args.steps}"] if args.steps else []
            extra += [f"run.max_episodes={args.episodes}"] if args.episodes else []
            extra += [f'expert.backend="{args.expert}"'] if args.expert else []
            base = load_config(args.config, [*args.overrides, *extra])
            if args.bus == "memory":
                from deploy.simulate import check_simulable

                check_simulable(base)
            try:
                report = run_study(algos, parse_seeds(args.seeds), Path(args.out), args.config,
                                   [*args.overrides, *extra], args.bus)
            except StudyFailed as exc:
                print(f"udwer study: {exc}", file=sys.stderr)
                return 1
            if report is None:
                return 130
            _print_report(report)
            return 0
        flags = {"run": RUN_FLAGS, "config": RUN_FLAGS, "expert": EXPERT_FLAGS}.get(args.command, {})
        overrides = _flag_overrides(args, flags)
        if args.command == "run" and args.resume:
            if overrides or args.config or args.run_dir or args.run_id or args.overwrite:
                raise ConfigError("--resume continues a run with its own config, run id and directory: "
                                  "pass none of --config, --set, --run-dir, --run-id, --overwrite or a run flag")
            if args.bus == "memory":
                raise ConfigError("--resume continues a run over Zenoh, as separate processes; a run on the memory "
                                  "bus repeats exactly from its start, so run its command again instead")
            return _resume(args)
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        print(f"udwer: config error: {exc}", file=sys.stderr)
        return 2
    if args.command == "config" or args.command == "run" and args.print_config:
        print(to_toml(cfg), end="")
        return 0
    if args.command == "run":
        run_id = args.run_id or f"{cfg.run.algo}-s{cfg.run.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / run_id
        if args.bus == "memory":
            from deploy import simulate

            try:
                simulate.check_simulable(cfg)
            except ConfigError as exc:
                print(f"udwer: {exc}", file=sys.stderr)
                return 2
            return simulate.run(cfg, run_id, run_dir, overwrite=args.overwrite)
        from deploy.launcher import run

        return run(cfg, run_id, run_dir, args.listen, progress=not args.no_progress, overwrite=args.overwrite)
    try:
        return _role(args, cfg)
    except FormatError as exc:
        print(f"udwer {args.command}: {exc}", file=sys.stderr)
        return BAD_INPUT_EXIT


def _role(args: argparse.Namespace, cfg: Config) -> int:
    """Run the role ``args.command`` names; a file of another format it refuses at start ends it with
    ``BAD_INPUT_EXIT``, which the launcher does not restart (``deploy/supervise.py``)."""
    connect = args.connect or [DEFAULT_ENDPOINT]
    if args.command == "learner":
        from learner.main import main as learner_main

        return learner_main(cfg, args.run_id, connect, args.run_dir, args.zenoh_config)
    if args.command == "actor":
        from actors.main import main as actor_main

        return actor_main(cfg, args.run_id, connect, args.id, args.eval, args.zenoh_config, args.journal)
    from expert_service.main import main as expert_main

    return expert_main(cfg, args.run_id, connect, args.id, args.run_dir, args.zenoh_config)


if __name__ == "__main__":
    sys.exit(main())
