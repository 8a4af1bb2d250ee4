"""The expert role: the queryable on ``udwer/<run>/expert/act`` (decode request → backend → reply → record)
and its step (metrics on their cadence, until ``shutdown``).

A "wait" answer (queued for a person) is not an answer yet: it is neither counted nor recorded."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

from expert_service.backends import Backend
from expert_service.dataset import AnswerRecorder
from protocol.bus import Bus, Inbox, Refused, run_steps
from protocol.codec import ProtocolError, decode, encode
from protocol.keys import Keys
from protocol.messages import Control, InterventionRequest, Metrics

log = logging.getLogger(__name__)

SIGNAL_CHECK_S = 0.25
"""The longest the expert sleeps between steps: a signal sets ``stop`` without waking the bus."""


class ExpertService:
    """Answers every actor's intervention queries; bad requests get an error reply and are counted. With
    ``stats`` (a path) its figures are written there when it closes. The backend is its creator's to close."""

    def __init__(self, bus: Bus, keys: Keys, backend: Backend, expert_id: str, recorder: AnswerRecorder | None,
                 stop: threading.Event | None = None, metrics_every_s: float = 1.0, stats: Path | None = None) -> None:
        self.bus, self.keys, self.backend, self.expert_id, self.recorder = bus, keys, backend, expert_id, recorder
        self.stop, self.metrics_every_s, self.stats = stop or threading.Event(), metrics_every_s, stats
        self.answers = 0
        self.interventions = 0
        self.protocol_errors = 0
        self._lock = threading.Lock()
        self.closed = False
        self.shutdown = threading.Event()
        self.control = Inbox(Control, self._on_control)
        self.handles = [bus.serve(keys.expert_act, self._answer), bus.subscribe(keys.control, self.control.on),
                        bus.announce(keys.alive("expert", expert_id))]
        self.next_metrics = bus.clock.now()

    def _on_control(self, msg: Control) -> None:
        if msg.command == "shutdown":
            self.shutdown.set()

    def _answer(self, _key: str, payload: bytes) -> bytes:
        try:
            request = decode(payload, InterventionRequest)
        except ProtocolError as exc:
            with self._lock:
                self.protocol_errors += 1
            log.warning("bad intervention request: %s", str(exc))
            raise Refused(f"protocol error: {exc}") from None
        with self._lock:
            if self.closed:
                raise Refused("the expert is shutting down")
            answer = self.backend.answer(request)
            if not answer.wait:
                self.answers += 1
                self.interventions += answer.intervene
                if self.recorder is not None:
                    self.recorder.record(request, answer, self.bus.clock.wall())
        return encode(answer.reply(self.expert_id))

    def values(self) -> dict[str, float]:
        return {"answers": self.answers, "interventions": self.interventions,
                "protocol_errors": self.protocol_errors + self.backend.protocol_errors + self.control.errors,
                **self.backend.metrics()}

    def step(self) -> float | None:
        """Metrics when due; None once the run is shut down or ``stop`` (a signal) is set."""
        if self.stop.is_set() or self.shutdown.is_set():
            return None
        now = self.bus.clock.now()
        if now >= self.next_metrics:
            self.next_metrics = now + self.metrics_every_s
            self.bus.put(self.keys.metrics("expert", self.expert_id),
                         encode(Metrics(role="expert", id=self.expert_id, values=self.values())))
        return min(self.next_metrics - now, SIGNAL_CHECK_S)

    def run(self) -> None:
        run_steps(self, self.bus)

    def close(self) -> None:
        """Undeclare, then close the recorder; a query whose callback was already running when the
        queryable went (Zenoh does not wait for it) gets an error reply, not a write to the closed file."""
        for handle in reversed(self.handles):
            handle.close()
        with self._lock:
            self.closed = True
            if self.recorder is not None:
                self.recorder.close()
        if self.stats is not None:
            self.stats.write_text(json.dumps(self.values(), indent=2))
        log.info("expert %s answered %d requests", self.expert_id, self.answers)
