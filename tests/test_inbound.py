"""What the learner pushes to an actor process, taken in (actors/inbound.py): a command resent is taken once."""

from __future__ import annotations

from actors.inbound import Inbound
from protocol.messages import Control


def test_a_stop_resent_ends_a_training_actor_as_one_does_and_only_shutdown_ends_the_evaluator():
    """The learner resends ``stop`` until every training actor is done: copies after the first change nothing."""
    inbound = Inbound([0, 1])
    for _ in range(3):
        inbound.on_control(Control(command="stop", reason="episode budget"))
        assert inbound.stop.is_set() and not inbound.shutdown.is_set()
    inbound.on_control(Control(command="shutdown", reason="finished"))
    inbound.on_control(Control(command="stop", reason="episode budget"))
    assert inbound.stop.is_set() and inbound.shutdown.is_set()
