"""Faults injected into whole ``udwer run`` jobs: a process killed with SIGKILL mid-run, an interrupted run
resumed, a corrupt checkpoint. Each is a real multi-process run on loopback; every process is reaped."""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import re
import signal
import time

import pytest
import zenoh
from conftest import SMALL_RUN, leftover_children, reap_group, start_udwer, wait_for_env_steps
from old_files import run_dir_with_an_old

from deploy.supervise import BAD_INPUT_EXIT
from expert_service.dataset import load_dataset
from learner.durable import read_checkpoint
from protocol.transport import session_config

pytestmark = pytest.mark.system

FAULT_RUN = [*SMALL_RUN, "--set", "learner.buffer_size=20000", "--set", "learner.checkpoint_every=200"]

log = logging.getLogger(__name__)


def records(run_dir) -> list[dict]:
    return json.loads((run_dir / "processes.json").read_text())


def pid_of(run_dir, role: str, ident: str = "0") -> int:
    (record,) = [r for r in records(run_dir) if r["role"] == role and r["id"] == ident]
    return record["pid"]


def record_of(summary: dict, role: str, ident: str = "0") -> dict:
    (record,) = [p for p in summary["processes"] if p["role"] == role and p["id"] == ident]
    return record


READY = {"actor": "resumes at", "learner": "learner.durable INFO recovered", "expert": "serving",
         "router": "zenoh router listening"}


def report(name: str, summary: dict, run_dir, role: str | None = None) -> None:
    """Print the figures docs/RELIABILITY.md quotes; recovery: the crash to the restarted process's
    first sign of having taken up its state (from the launcher's record and the role's log)."""
    t = summary["transitions"]
    recovery = ""
    if role is not None:
        crashed = record_of(summary, role)["crashes"][0]["wall_time"]
        for line in (run_dir / "logs" / f"{role}-0.log").read_text().splitlines():
            if READY[role] in line:
                at = datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
                if at > crashed:
                    recovery = f" recovery {at - crashed:.1f} s"
                    break
    log.info(f"figures {name}: lost {t['lost']} duplicated {t['duplicated']} resends_dropped {t['resends_dropped']} "
          f"protocol_errors {summary['protocol_errors']} restarts {summary['restarts']} aborted {summary['aborted']} "
          f"redone_updates {summary['redone_updates']} expert_timeouts {summary['expert_timeouts']} "
          f"stored {t['stored']} episodes {summary['episodes']} "
          f"episode_resends_dropped {summary['episode_summaries']['resends_dropped']}{recovery}")


def assert_each_finished_episode_logged_once(run_dir, summary: dict) -> None:
    """episodes.jsonl holds one line for every episode the actors finished, none twice; the summary agrees."""
    logged = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    ids = [(e["actor_id"], e["seq"]) for e in logged]
    assert len(set(ids)) == len(ids) == len({(e["actor_id"], e["episode"]) for e in logged})
    book = summary["episode_summaries"]
    assert len(ids) == book["finished"] == book["logged"] == summary["episodes"] > 0


def launch(run_dir, endpoint: str, run_id: str, steps: int, actors: int = 1, *extra: str):
    return start_udwer(["run", "--actors", str(actors), "--steps", str(steps), "--listen", endpoint,
                        "--run-id", run_id, "--run-dir", str(run_dir), "--no-progress", *FAULT_RUN, *extra])


def finish(proc, run_dir, timeout: float = 400) -> tuple[int, str, dict]:
    out, _ = proc.communicate(timeout=timeout)
    assert leftover_children(run_dir) == []
    return proc.returncode, out, json.loads((run_dir / "summary.json").read_text())


def kill_mid_run(tmp_path, endpoint, run_id, role: str, at_steps: int, steps: int, actors: int = 1, *extra: str,
                 sig: int = signal.SIGKILL):
    """Run a job, send ``sig`` to ``role`` 0 once the learner has stored ``at_steps``; (exit code, stdout, summary)."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, endpoint, run_id, steps, actors, *extra)
    try:
        wait_for_env_steps(run_dir, at_steps)
        os.kill(pid_of(run_dir, role, "eval" if role == "evaluator" else "0"), sig)
        return (*finish(proc, run_dir), run_dir)
    finally:
        reap_group(proc)


def test_a_killed_actor_is_restarted_and_what_it_lost_is_counted(tmp_path, endpoint, run_id):
    code, out, summary, run_dir = kill_mid_run(tmp_path, endpoint, run_id, "actor", 1200, 4000, actors=2)
    assert code == 0, out
    assert summary["status"] == "ok"
    actor = record_of(summary, "actor")
    assert actor["restarts"] == 1 and [c["exit_code"] for c in actor["crashes"]] == [-signal.SIGKILL]
    assert summary["restarts"] == 1
    t = summary["transitions"]
    assert summary["actor_env_steps"] == 4000 == t["stored"] + t["lost"]
    assert t["sent"] == t["stored"] and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["aborted"] in (0, 1) and t["lost"] <= 2 * summary["aborted"]
    assert "resumes at" in (run_dir / "logs" / "actor-0.log").read_text()
    assert f"lost {t['lost']}" in out and "restarts 1" in out
    assert_each_finished_episode_logged_once(run_dir, summary)
    report("kill -9 actor", summary, run_dir, "actor")


def test_a_killed_process_of_three_envs_restarts_every_lane_from_its_journal(tmp_path, endpoint, run_id):
    code, out, summary, run_dir = kill_mid_run(tmp_path, endpoint, run_id, "actor", 1200, 4000, 1,
                                               "--set", "actor.envs=3")
    assert code == 0, out
    assert summary["status"] == "ok" and summary["logical_actors"] == 3
    assert record_of(summary, "actor")["restarts"] == 1 and summary["restarts"] == 1
    t = summary["transitions"]
    assert summary["actor_env_steps"] == 4000 == t["stored"] + t["lost"]
    assert t["sent"] == t["stored"] and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["aborted"] <= 3 and t["lost"] <= 2 * summary["aborted"]
    actor_log = (run_dir / "logs" / "actor-0.log").read_text()
    assert {int(i) for i in re.findall(r"actor (\d+) resumes at", actor_log)} == {0, 1, 2}
    assert_each_finished_episode_logged_once(run_dir, summary)
    report("kill -9 actor process of 3 envs", summary, run_dir, "actor")


@pytest.mark.parametrize("ahead", [None, 1500], ids=["default", "actor-runs-on-while-the-learner-is-down"])
def test_a_killed_learner_is_rebuilt_from_checkpoint_and_log_and_nothing_is_lost(tmp_path, endpoint, run_id, ahead):
    """With ``ahead``, the actor may run that far ahead of the updates, so it goes on while the learner is
    down and episodes may end then: their summaries go nowhere and must be resent. Whether one ends inside
    the outage depends on timing (the resend itself is covered by tests/test_journal.py), so what is
    checked is the outcome: every finished episode logged exactly once. 8,000 steps: on an idle machine the
    actor steps ~1,000 a second and the kill lands up to ~2.5 s after 1,500 (the learner's metrics interval
    and this poll), and with 3,000 the actor had once finished before the kill."""
    extra = ["--set", f"learner.tolerance={ahead}"] if ahead else []
    code, out, summary, run_dir = kill_mid_run(tmp_path, endpoint, run_id, "learner", 1500, 8000, 1, *extra)
    assert code == 0, out
    assert summary["status"] == "ok" and record_of(summary, "learner")["restarts"] == 1
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["env_steps"] == summary["actor_env_steps"] == 8000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    recovered = re.search(r"recovered: (\d+) updates from the checkpoint, (\d+) chunks from the log, (\d+) env steps "
                          r"stored; (\d+) updates to redo", (run_dir / "logs" / "learner-0.log").read_text())
    assert recovered and int(recovered.group(3)) >= 1500 - 500
    assert summary["redone_updates"] == int(recovered.group(4))
    assert summary["recovery_problems"] == [] and summary["protocol_errors"] == 0
    assert summary["final_eval"]["episodes"] == 3
    assert_each_finished_episode_logged_once(run_dir, summary)
    resent = re.search(r"(\d+) episode summaries and its final status \d+ times resent",
                       (run_dir / "logs" / "actor-0.log").read_text())
    assert resent is not None
    report(f"kill -9 learner ({'actor ahead' if ahead else 'default'}; summaries resent {resent.group(1)})", summary,
           run_dir, "learner")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "stopped"])
def test_a_killed_or_stopped_expert_is_restarted_and_asked_again(tmp_path, endpoint, run_id, sig):
    """SIGTERM stops the expert cleanly, and it exits 143: not the end of the run, so it is restarted too.
    6,000 steps: the run must outlast the restart for the new expert to be asked (2,500 were over first)."""
    code, out, summary, run_dir = kill_mid_run(tmp_path, endpoint, run_id, "expert", 300, 6000, sig=sig)
    assert code == 0, out
    expert = record_of(summary, "expert")
    assert expert["restarts"] == 1
    assert [c["exit_code"] for c in expert["crashes"]] == [-signal.SIGKILL if sig == signal.SIGKILL else 128 + sig]
    crashed_at = expert["crashes"][0]["wall_time"]
    answers = load_dataset(run_dir / "expert")
    assert (answers.wall_time < crashed_at).any() and (answers.wall_time > crashed_at).any()
    assert summary["expert_timeouts"] > 0
    assert summary["transitions"]["lost"] == 0 and summary["transitions"]["stored"] == 6000
    report(f"{'kill -9' if sig == signal.SIGKILL else 'SIGTERM'} expert", summary, run_dir, "expert")


RESUMED_RUN_STEPS = 6000
"""Long enough that the SIGINT sent once the learner reports 1,200 env steps lands before the actors finish,
however fast the machine (at 3,000 an idle one had finished)."""


@pytest.mark.parametrize("corrupt", [False, True], ids=["resume", "resume-past-a-corrupt-checkpoint"])
def test_an_interrupted_run_resumes_and_the_summary_covers_both_parts(tmp_path, endpoint, run_id, corrupt):
    run_dir = tmp_path / "run"
    proc = launch(run_dir, endpoint, run_id, RESUMED_RUN_STEPS)
    try:
        wait_for_env_steps(run_dir, 1200)
        proc.send_signal(signal.SIGINT)
        code, out, first = finish(proc, run_dir, timeout=60)
    finally:
        reap_group(proc)
    assert code == 130, out
    assert first["status"] == "interrupted" and 1200 < first["env_steps"] < RESUMED_RUN_STEPS
    answers_before = len(load_dataset(run_dir / "expert"))
    if corrupt:
        newest = sorted((run_dir / "checkpoints").glob("state-*.ckpt"))[-1]
        data = bytearray(newest.read_bytes())
        data[len(data) // 2] ^= 0xFF
        newest.write_bytes(bytes(data))

    proc = start_udwer(["run", "--resume", str(run_dir), "--listen", endpoint, "--no-progress"])
    try:
        code, out, summary = finish(proc, run_dir)
    finally:
        reap_group(proc)
    assert code == 0, out
    assert summary["status"] == "ok"
    assert [p["status"] for p in summary["parts"]] == ["interrupted", "ended"]
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["env_steps"] == summary["actor_env_steps"] == RESUMED_RUN_STEPS
    assert t["lost"] == 0 and t["duplicated"] == 0
    assert summary["episodes"] >= first["episodes"] and summary["aborted"] <= 1
    assert summary["evals"][: len(first["evals"])] == first["evals"]
    assert len(load_dataset(run_dir / "expert")) > answers_before
    assert summary["wall_seconds"] > first["wall_seconds"]
    learner_log = (run_dir / "logs" / "learner-0.log").read_text()
    if corrupt:
        (problem,) = summary["recovery_problems"]
        assert newest.name in problem and "checksum mismatch" in problem and "falling back" in problem
        assert "ERROR" in learner_log and "checksum mismatch" in learner_log
    else:
        assert summary["recovery_problems"] == []
    assert summary["learner_updates"] >= first["learner_updates"]
    assert_each_finished_episode_logged_once(run_dir, summary)
    report("SIGINT + resume" + (" past a corrupt checkpoint" if corrupt else ""), summary, run_dir)


@pytest.mark.parametrize("old", ["checkpoint", "journal"])
def test_a_resume_of_a_run_from_before_the_formats_is_refused_before_any_role_starts(tmp_path, endpoint, old):
    """Refused with one error naming the file, the field and the version expected, exit 2, no process of the
    run started (before: every role started, and the role that read the file failed on it; an actor's
    journal had it restarted up to the launcher's limit)."""
    run_dir = tmp_path / "run"
    path = run_dir_with_an_old(old, run_dir)
    launch_before = (run_dir / "launch.json").read_text()
    proc = start_udwer(["run", "--resume", str(run_dir), "--listen", endpoint, "--no-progress"])
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        reap_group(proc)
    assert proc.returncode == 2, out
    field = "format_version" if old == "checkpoint" else "format"
    (error,) = [line for line in out.splitlines() if "ERROR" in line]
    assert f"cannot resume {run_dir}: {path}: field '{field}' missing" in error and "no role started" in error
    assert re.search(f"expected {field} ", error)
    assert not list((run_dir / "logs").iterdir()) and not (run_dir / "processes.json").exists()
    assert (run_dir / "launch.json").read_text() == launch_before


def test_a_fresh_run_given_a_guidance_dataset_from_before_the_formats_is_refused_before_any_role_starts(
        tmp_path, endpoint):
    """``udwer run --guidance OLD``: one error naming the file and the field, exit 2, no run directory made
    (before: every role started and the learner exited 65 on the dataset)."""
    old = run_dir_with_an_old("guidance dataset", tmp_path / "old")
    run_dir = tmp_path / "run"
    proc = start_udwer(["run", "--guidance", str(old), "--run-dir", str(run_dir), "--listen", endpoint,
                        "--no-progress", *SMALL_RUN])
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        reap_group(proc)
    assert proc.returncode == 2, out
    (error,) = [line for line in out.splitlines() if "ERROR" in line]
    assert f"cannot start a run in {run_dir}: {old}: field 'format' missing" in error and "no role started" in error
    assert not run_dir.exists()


@pytest.mark.parametrize("role", ["learner", "actor"])
def test_a_role_started_on_a_file_from_before_the_formats_exits_with_the_code_not_restarted(tmp_path, endpoint,
                                                                                             role):
    """The learner on its checkpoint, an actor on its journal: the error on stderr and ``BAD_INPUT_EXIT``
    (before: a traceback and exit 1, which the launcher restarts)."""
    run_dir = tmp_path / "run"
    path = run_dir_with_an_old("checkpoint" if role == "learner" else "journal", run_dir)
    place = ["--run-dir", str(run_dir)] if role == "learner" else ["--id", "1", "--journal", str(run_dir / "journal")]
    with zenoh.open(session_config("router", listen=[endpoint])):
        proc = start_udwer([role, "--connect", endpoint, "--run-id", "old", "--config", str(run_dir / "config.json"),
                            *place])
        try:
            out, _ = proc.communicate(timeout=120)
        finally:
            reap_group(proc)
    assert proc.returncode == BAD_INPUT_EXIT, out
    assert f"udwer {role}: {path}: field '" in out and "Traceback" not in out


def test_sigint_ends_every_process_soon_after_a_final_checkpoint(tmp_path, endpoint, run_id):
    """The time is printed, not asserted: the launcher's own grace bounds it (INTERRUPT_GRACE_S)."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, endpoint, run_id, 1_000_000)
    try:
        wait_for_env_steps(run_dir, 600)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code, out, summary = finish(proc, run_dir, timeout=60)
        log.info(f"SIGINT to exit: {time.monotonic() - sent:.1f} s")
    finally:
        reap_group(proc)
    assert code == 130
    assert record_of(summary, "learner")["exit_code"] == 128 + signal.SIGTERM
    newest = sorted((run_dir / "checkpoints").glob("state-*.ckpt"))[-1]
    assert read_checkpoint(newest)["core"]["replay"]["inserted"] == summary["env_steps"] > 600


@pytest.mark.parametrize("algo,sig", [("udwer", signal.SIGKILL), ("ddqn", signal.SIGTERM)])
def test_a_killed_or_stopped_router_is_restarted_and_nothing_is_lost(tmp_path, endpoint, run_id, algo, sig):
    """With ``ddqn`` no actor waits on the expert during the outage, so chunks are put into the void. A router
    stopped by SIGTERM exits 0, but while the run goes on that is no end either: it is restarted."""
    code, out, summary, run_dir = kill_mid_run(tmp_path, endpoint, run_id, "router", 1200, 3000, 2, "--algo", algo,
                                               sig=sig)
    assert code == 0, out
    router = record_of(summary, "router")
    assert router["restarts"] == 1
    assert [c["exit_code"] for c in router["crashes"]] == [-signal.SIGKILL if sig == signal.SIGKILL else 0]
    assert summary["status"] == "ok" and summary["restarts"] == 1
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["env_steps"] == summary["actor_env_steps"] == 3000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["protocol_errors"] == 0 and summary["final_eval"]["episodes"] == 3
    assert_each_finished_episode_logged_once(run_dir, summary)
    assert_each_evaluation_sent_logged_once(run_dir, summary)
    report(f"{'kill -9' if sig == signal.SIGKILL else 'SIGTERM'} router, {algo} (resent chunks {t['resent_chunks']})",
           summary, run_dir, "router")


EVAL_EVENT = re.compile(r"eval v(\d+) (?:@\d+ env steps: (playing)|\((\d+) episodes(, final)?\)"
                        r"(?: from an earlier incarnation,)? (sending|acknowledged))")


def evaluator_events(run_dir) -> list[tuple[str, tuple | None]]:
    """What the evaluator's log says it did, in order: ("playing", None), or ("sending" | "acknowledged",
    the evaluation's (weight version, episodes, final))."""
    events = []
    for match in EVAL_EVENT.finditer((run_dir / "logs" / "evaluator-eval.log").read_text()):
        version, playing, episodes, final, what = match.groups()
        events.append(("playing", None) if playing else (what, (int(version), int(episodes), final is not None)))
    return events


def assert_each_evaluation_sent_logged_once(run_dir, summary: dict) -> None:
    """evals.jsonl holds every evaluation the evaluator logged as sent, each once; the summary agrees."""
    logged = [(e["weight_version"], e["episodes"], e["final"])
              for e in map(json.loads, (run_dir / "evals.jsonl").read_text().splitlines())]
    sent = {identity for what, identity in evaluator_events(run_dir) if what == "sending"}
    assert len(logged) == len(set(logged)) == summary["eval_results"]["logged"]
    assert set(logged) == sent and any(final for _, _, final in sent)


def freeze_with_an_evaluation_pending(run_dir, learner_pid: int, attempts: int = 40) -> tuple:
    """SIGSTOP the learner, so the result the evaluator sends next cannot be acknowledged; returns that
    result's identity once the evaluator has sent it and no acknowledgement followed (the learner still
    stopped). Stopped while the evaluator waited for weights, nothing comes: the learner is continued and
    stopped again a little later."""
    for _ in range(attempts):
        os.kill(learner_pid, signal.SIGSTOP)
        if (identity := unacknowledged_send(run_dir)) is not None:
            return identity
        os.kill(learner_pid, signal.SIGCONT)
        if any(what == "acknowledged" and identity[2] for what, identity in evaluator_events(run_dir)):
            break
        time.sleep(0.3)
    raise AssertionError("the evaluator never sent a result while the learner was stopped; its log ends:\n"
                         + "\n".join((run_dir / "logs" / "evaluator-eval.log").read_text().splitlines()[-15:]))


def unacknowledged_send(run_dir, playing_s: float = 30.0, quiet_s: float = 1.0) -> tuple | None:
    """With the learner stopped: the identity of the result the evaluator sent (now or before the stop) once
    no acknowledgement has followed it for ``quiet_s``; None if the evaluator stays idle for ``quiet_s``."""
    deadline = time.monotonic() + playing_s
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        events = evaluator_events(run_dir)
        if events[-1:] != last:
            last, since = events[-1:], time.monotonic()
        elif time.monotonic() - since >= quiet_s and last != [("playing", None)]:
            return last[0][1] if last and last[0][0] == "sending" else None
        time.sleep(0.05)
    return None


@pytest.mark.parametrize("victim", ["learner", "evaluator"])
def test_an_evaluation_pending_when_a_process_dies_is_logged_exactly_once(tmp_path, endpoint, run_id, victim):
    """An evaluation of 10 episodes every 100 env steps keeps the evaluator playing most of the time; the
    learner is stopped (SIGSTOP) while it plays, so its result is sent and stays unacknowledged. Then
    ``victim`` is killed with SIGKILL: a dead learner's successor gets the result from the evaluator's
    resends, a dead evaluator's successor sends it again from its pending file (the learner, continued, may
    have logged it meanwhile and then drops the resend)."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, endpoint, run_id, 3000, 1, "--set", "eval.every_steps=100", "--set", "eval.episodes=10")
    learner_pid = None
    try:
        wait_for_env_steps(run_dir, 1200)
        learner_pid = pid_of(run_dir, "learner")
        pending = freeze_with_an_evaluation_pending(run_dir, learner_pid)
        assert (run_dir / "journal" / "evaluator.pending").exists()
        os.kill(pid_of(run_dir, victim, "eval" if victim == "evaluator" else "0"), signal.SIGKILL)
        killed_at = time.time()
        if victim == "evaluator":
            os.kill(learner_pid, signal.SIGCONT)
        code, out, summary = finish(proc, run_dir)
    finally:
        if learner_pid is not None and victim == "evaluator":
            with contextlib.suppress(ProcessLookupError):
                os.kill(learner_pid, signal.SIGCONT)
        reap_group(proc)
    assert code == 0, out
    assert record_of(summary, victim, "eval" if victim == "evaluator" else "0")["restarts"] == 1
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["actor_env_steps"] == 3000 and t["lost"] == 0
    assert summary["protocol_errors"] == 0
    assert_each_evaluation_sent_logged_once(run_dir, summary)
    evaluator_log = (run_dir / "logs" / "evaluator-eval.log").read_text()
    version, episodes, _ = pending
    ack = re.search(rf"(.{{23}}) .*eval v{version} \({episodes} episodes\) acknowledged.*", evaluator_log)
    assert ack is not None
    acked_at = datetime.datetime.strptime(ack.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
    if victim == "evaluator":
        assert f"eval v{version} ({episodes} episodes) from an earlier incarnation, sending" in evaluator_log
    log.info(f"figures pending eval, kill -9 {victim}: pending {pending}, evaluations logged "
             f"{summary['eval_results']['logged']}, resends dropped {summary['eval_results']['resends_dropped']}, "
             f"acknowledged {acked_at - killed_at:.1f} s after the kill: {ack.group(0)[24:]}")
