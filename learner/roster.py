"""The learner's view of the run around it, without transport: which actors are still running, when the
run is over, and the run's figures at the end.

- :class:`Roster`: each logical actor's last status and whether its liveliness token is gone; an actor is
  done once it reported ``done`` or has been gone for ``transport.departure_grace_s`` (a router outage is
  shorter). The run's training is over when every actor is done.
- :class:`Ending`: after that, the final weights go out (resent until acknowledged) and the learner waits
  for the evaluator's final evaluation, for at most ``transport.final_eval_timeout_s``, and not at all
  once the evaluator has been gone for the grace.
- :class:`Insist`: a control command resent while any role it is for is left, for at most
  ``transport.departure_grace_s``: ``stop`` until every training actor is done, then at the end ``shutdown``
  until no other role's liveliness token is left.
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

    def remaining(self, now: float) -> list[int]:
        """The actors not done yet."""
        return [i for i in self.actors if not self.done(i, now)]

    def running(self, now: float) -> list[int]:
        """The actors still running (every actor when none is: the credits of a run that ends)."""
        return self.remaining(now) or list(self.actors)

    def finished(self, now: float) -> bool:
        return not self.remaining(now)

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


class Insist:
    """A control command to the roles that act on it (put once already through the resender ``command``),
    resent every ``transport.resend_after_s`` while any of them is left, for at most
    ``transport.departure_grace_s`` (one cut off longer is treated as gone, as an actor is); :meth:`over`
    says why it ended. ``whom``: those roles, as the reasons name them. The learner's ``stop`` insists until
    every training actor is done, its ``shutdown`` until no other role's liveliness token is left: a single
    put lost (a router away at that moment) left the actors running to their step budget, the evaluator and
    the expert waiting for the launcher's SIGTERM."""

    LOOK_S = 0.5
    """How often the learner looks at who is left meanwhile."""

    def __init__(self, t: TransportSection, now: float, command: Resender, whom: str) -> None:
        self.command, self.whom = command, whom
        self.deadline = now + t.departure_grace_s
        self.ended: str | None = None

    def over(self, now: float, left: int) -> str | None:
        """None while ``left`` of those the command is for are still there and the bound has not passed (the
        command resent when due); else why it ended (then it is never sent again)."""
        if self.ended is None:
            if left == 0:
                self.ended = f"no {self.whom} left"
            elif now >= self.deadline:
                self.ended = f"{left} {self.whom} still there after transport.departure_grace_s"
            else:
                self.command.resend_due()
        return self.ended

    @property
    def sent(self) -> int:
        return 1 + self.command.resent

    def pause(self, now: float) -> float:
        """Until the next look at who is left (a role's exit need not wake the learner), resend or deadline."""
        due = self.command.next_due()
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
    trust in the expert now, the Q-filter's verdicts of the run, whether the filter (and with it the trust)
    steered the updates and since which update (``learner.trust.ExpertTrust.figures``)."""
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
        "expert_trust": core.trust.figures(),
        **{k: books[k] for k in ("eval_results", "evals", "final_eval", "solved_at_env_steps", "solve_threshold",
                                 "solved_checkpoint", "best_eval", "last_eval", "best_checkpoint")},
    }
