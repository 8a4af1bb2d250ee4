"""The learner's view of the run around it, without transport: which actors are still running, when the
run is over, and the run's figures at the end.

- :class:`Roster`: each logical actor's last status and whether its liveliness token is gone; an actor is
  done once it reported ``done`` or has been gone for ``transport.departure_grace_s`` (a router outage is
  shorter). The run's training is over when every actor is done.
- :class:`Ending`: after that, the final weights go out (resent until acknowledged) and the learner waits
  for the evaluator's final evaluation, for at most ``transport.final_eval_timeout_s``, and not at all
  once the evaluator has been gone for the grace.
- :class:`Farewell`: then ``shutdown`` to every role, resent until none of them is left (their liveliness
  tokens gone), for at most ``transport.departure_grace_s``.
- :func:`run_stats`: ``learner_stats.json``, the figures ``summary.json`` is built from.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

from protocol.config import TransportSection
from protocol.messages import ActorStatus
from protocol.resend import Resender

if TYPE_CHECKING:
    from learner.core import LearnerCore
    from learner.durable import DurableStore


def progress(status: ActorStatus) -> tuple[int, int, bool]:
    """How far along an actor's status is: its steps, then what it sent, then whether it is the final one."""
    return status.env_steps, status.transitions_sent, status.done


class Roster:
    def __init__(self, actors: Iterable[int], grace_s: float, statuses: Iterable[ActorStatus] = ()) -> None:
        """``statuses``: those a restarted learner found in its log."""
        self.actors = list(actors)
        self.grace_s = grace_s
        self.status: dict[int, ActorStatus] = {}
        self.departed: dict[int, float] = {}
        self.evaluator_alive = False
        for msg in statuses:
            self.on_status(msg)

    def on_status(self, msg: ActorStatus) -> bool:
        """Take an actor's latest status; False (ignored) for an actor not of this run, or for a status behind
        the one held (a late copy overtaken by a newer one: the counts only grow, and ``done`` comes last)."""
        held = self.status.get(msg.actor_id)
        if msg.actor_id not in self.actors or held is not None and progress(msg) < progress(held):
            return False
        self.status[msg.actor_id] = msg
        return True

    def on_presence(self, actor_id: int | None, alive: bool, now: float) -> None:
        """Actor ``actor_id``'s token (None: the evaluator's) appeared or went away (exit, crash, or a
        router outage)."""
        if actor_id is None:
            self.evaluator_alive = alive
        elif alive:
            self.departed.pop(actor_id, None)
        else:
            self.departed.setdefault(actor_id, now)

    def all_departed(self, now: float) -> None:
        """A recovered learner counts every actor as gone until its token is seen again."""
        self.departed = dict.fromkeys(self.actors, now)

    def done(self, actor_id: int, now: float) -> bool:
        status = self.status.get(actor_id)
        gone = now - self.departed.get(actor_id, now) >= self.grace_s
        return status is not None and status.done or gone

    def final_logged(self) -> set[int]:
        """The actors whose final status (``done``) the roster holds: ``Credits.final_status``."""
        return {i for i, status in self.status.items() if status.done}

    def running(self, now: float) -> list[int]:
        """The actors still running (every actor when none is: the credits of a run that ends)."""
        return [i for i in self.actors if not self.done(i, now)] or list(self.actors)

    def finished(self, now: float) -> bool:
        return all(self.done(i, now) for i in self.actors)

    def figures(self, stored: dict[int, int]) -> dict:
        """What the actors' statuses say, against ``stored`` (rows stored per actor)."""
        status = self.status.values()
        return {
            "sent": sum(s.transitions_sent for s in status),
            "lost": sum(max(s.env_steps - stored[i], 0) for i, s in self.status.items()),
            "resent_chunks": sum(s.resent_chunks for s in status),
            "finished_episodes": sum(s.episodes - s.aborted for s in status),
            "actor_env_steps": sum(s.env_steps for s in status),
            "aborted": sum(s.aborted for s in status),
            "handovers": sum(s.handovers for s in status),
            "watched": sum(s.watched for s in status),
            "actors": {str(i): {"done": (s := self.status.get(i)) is not None and s.done,
                                "departed": i in self.departed,
                                "weight_versions": s.weight_versions if s else 0,
                                "expert_timeouts": s.expert_timeouts if s else 0} for i in self.actors},
        }


class Ending:
    """The wait for the final evaluation once the actors are done, the final weights (``final``, sent once
    already) resent meanwhile; :meth:`over` says why it ended."""

    def __init__(self, t: TransportSection, now: float, evaluator_alive: bool, final: Resender) -> None:
        self.final = final
        self.deadline = now + t.final_eval_timeout_s
        self.grace_s = t.departure_grace_s
        self.last_seen = now
        self.evaluator_alive = evaluator_alive

    def on_evaluator(self, alive: bool, now: float) -> None:
        if self.evaluator_alive:
            self.last_seen = now
        self.evaluator_alive = alive

    def over(self, now: float, final_logged: bool) -> str | None:
        """None while the final evaluation is worth waiting for; else why the wait ended."""
        if self.evaluator_alive:
            self.last_seen = now
        if final_logged:
            self.final.ack(1)
            return "final evaluation logged"
        if now >= self.deadline:
            return "no final evaluation within transport.final_eval_timeout_s"
        if now - self.last_seen > self.grace_s:
            return "no evaluator"
        self.final.resend_due()
        return None

    def pause(self, now: float) -> float:
        """Until the next reason to look again (a resend, a deadline), if nothing arrives."""
        due = max(0.0, min(self.deadline, self.last_seen + self.grace_s) - now) + 1e-3
        return min(due, self.final.next_due() or due)


class Farewell:
    """The learner's last act: ``shutdown`` (put once already through the resender ``shutdown``) resent every
    ``transport.resend_after_s`` while any other role's liveliness token is there, for at most
    ``transport.departure_grace_s`` (a role cut off longer is treated as gone, as an actor is);
    :meth:`over` says why it ended. A single put lost (a router away at that moment) left the evaluator and
    the expert waiting for the launcher's SIGTERM."""

    LOOK_S = 0.5
    """How often the learner looks at the liveliness tokens meanwhile."""

    def __init__(self, t: TransportSection, now: float, shutdown: Resender) -> None:
        self.shutdown = shutdown
        self.deadline = now + t.departure_grace_s

    def over(self, now: float, others_alive: int) -> str | None:
        """None while ``others_alive`` roles are still there and the bound has not passed; else why it ended."""
        if others_alive == 0:
            return "every role has gone"
        if now >= self.deadline:
            return f"{others_alive} role(s) still there after transport.departure_grace_s"
        self.shutdown.resend_due()
        return None

    def pause(self, now: float) -> float:
        """Until the next look at the tokens (a role's exit need not wake the learner), resend or deadline."""
        due = self.shutdown.next_due()
        return min(self.LOOK_S, self.LOOK_S if due is None else due, max(0.0, self.deadline - now))


def run_stats(core: LearnerCore, roster: Roster, books: dict, durable: DurableStore, extra: dict, final: bool) -> dict:
    """The run's figures. ``lost``: env steps an actor took whose transitions were never stored (a crashed
    actor's n-step window; anything unacknowledged at the end). ``duplicated``: rows stored twice, counted
    in the replay itself, only at the end (``final``; null before: not measured); ``resends_dropped``:
    chunks that arrived again and were dropped as duplicates. ``handovers``, ``watched``: the actors' own
    totals (the steps an expert watched: ``EpisodeSummary.watched``), episodes cut short included.
    ``replay``: the replay's rows, the expert's held and overwritten
    (:meth:`~learner.replay.ReplayBuffer.figures`). ``episode_summaries``: the episodes the
    actors finished (not aborted), those logged, and resent summaries dropped as already logged;
    ``eval_results`` likewise for the evaluations in ``evals.jsonl``. ``extra``: the shell's own figures
    (guidance, redone updates, recovery problems, protocol errors, inbox drops). ``expert_trust``: the
    trust in the expert now, the Q-filter's verdicts of the run and whether the trust steered the updates
    (``learner.trust.ExpertTrust``)."""
    ledgers = core.ledgers
    actors = roster.figures({i: ledger.stored for i, ledger in ledgers.items()})
    return {
        "env_steps": core.replay.inserted, "expert_steps": core.expert_steps,
        "steps_by_source": dict(core.steps_by_source), "episodes": books["episodes"],
        "preloaded_expert_rows": core.preloaded_expert_rows, "guidance": extra["guidance"],
        "outcomes": books["outcomes"],
        "transitions": {"sent": actors["sent"], "stored": sum(ledger.stored for ledger in ledgers.values()),
                        "lost": actors["lost"], "duplicated": core.replay.repeated_rows() if final else None,
                        "resends_dropped": sum(ledger.duplicates for ledger in ledgers.values()),
                        "gaps": sum(ledger.gaps for ledger in ledgers.values()),
                        "resent_chunks": actors["resent_chunks"],
                        "inbox_dropped_chunks": extra["inbox_dropped_chunks"]},
        "episode_summaries": {"finished": actors["finished_episodes"], "logged": books["episodes"],
                              "resends_dropped": books["episode_resends_dropped"]},
        "actor_env_steps": actors["actor_env_steps"], "aborted": actors["aborted"], "handovers": actors["handovers"],
        "watched": actors["watched"],
        "redone_updates": extra["redone_updates"], "recovery_problems": extra["recovery_problems"],
        "checkpoint": {"written": durable.checkpoints_written, "last_bytes": durable.checkpoint_bytes,
                       "last_seconds": round(durable.checkpoint_seconds, 3)},
        "actors": actors["actors"],
        "learner_protocol_errors": extra["protocol_errors"],
        "weight_version": core.version, "learner_updates": core.ddqn.updates, "replay": core.replay.figures(),
        "expert_trust": {**core.trust.figures(), "q_filter": core.cfg.imitation.q_filter},
        **{k: books[k] for k in ("eval_results", "evals", "final_eval", "solved_at_env_steps", "solve_threshold",
                                 "solved_checkpoint")},
    }
