"""The Zenoh queryable on ``udwer/<run>/expert/act``: decode request → backend → reply → record.

A "wait" answer (queued for a person) is not an answer yet: it is neither counted nor recorded."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from expert_service.backends import Backend
from expert_service.dataset import AnswerRecorder
from protocol.codec import ProtocolError, decode, encode
from protocol.keys import Keys
from protocol.messages import InterventionRequest

log = logging.getLogger(__name__)


class ExpertService:
    """Answers every actor's intervention queries; bad requests get a Zenoh error reply and are counted."""

    def __init__(self, session: zenoh.Session, keys: Keys, backend: Backend, expert_id: str,
                 recorder: AnswerRecorder | None) -> None:
        self.backend, self.expert_id, self.recorder = backend, expert_id, recorder
        self.answers = 0
        self.interventions = 0
        self.protocol_errors = 0
        self._lock = threading.Lock()
        self.queryable = session.declare_queryable(keys.expert_act, self._on_query)
        self.token = session.liveliness().declare_token(keys.alive("expert", expert_id))

    def _on_query(self, query: zenoh.Query) -> None:
        """Reply once, then drop the query at once: Zenoh finalises a query only when it is dropped,
        and a lingering reference (a logged exception's traceback) would keep the asker waiting."""
        try:
            try:
                request = decode(query.payload.to_bytes() if query.payload is not None else b"", InterventionRequest)
            except ProtocolError as exc:
                with self._lock:
                    self.protocol_errors += 1
                log.warning("bad intervention request: %s", str(exc))
                query.reply_err(f"protocol error: {exc}")
                return
            with self._lock:
                answer = self.backend.answer(request)
                if not answer.wait:
                    self.answers += 1
                    self.interventions += answer.intervene
                    if self.recorder is not None:
                        self.recorder.record(request, answer, time.time())
            query.reply(query.key_expr, encode(answer.reply(self.expert_id)))
        finally:
            query.drop()

    def close(self) -> None:
        self.token.undeclare()
        self.queryable.undeclare()
        if self.recorder is not None:
            self.recorder.close()
