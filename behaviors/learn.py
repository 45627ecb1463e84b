"""Learn: write the interaction and its vote to the store, then update the map's statistics.

:meth:`app.memory.Memory.record_interaction` is journal-first: the row and the vote event are
committed before the map's wins and votes change, so a vote counts only once it is durable and
a restart resumes with it. An interaction without an answer is recorded with no winner and
leaves the map alone. How many of the round's performances the safety guard broke off (each
then shown again from its start) goes with it. The ``vote`` and ``map_changed`` events are
published after the commit, so a page that refetches on them sees the vote.

When the app stops between the vote and this step (SIGTERM, Ctrl-C, ``systemctl stop``),
:meth:`Learn.shutdown` records the round's accepted vote before the store closes: a person who
answered just before the stop is not lost.
"""

from __future__ import annotations

import logging
from typing import Any

from py_trees.common import Status

from app.votes import Answer
from app.web.schema import publish_map_changed, publish_vote
from behaviors.common import (
    ANSWER,
    NODE,
    PAIR,
    PERSON,
    Services,
    Step,
    broken_off,
    done_steps,
)

log = logging.getLogger(__name__)


def record_round(bb: Any, s: Services, answer: Answer | None) -> bool:
    """Record the round's interaction at ``NODE`` of ``PAIR`` with ``answer`` (None: no vote),
    the person and how many shows were broken off; False (logged) with no node or pair."""
    node, pair, person = bb.get(NODE), bb.get(PAIR), bb.get(PERSON)
    if node is None or pair is None:
        log.error("learn: no node or pair on the blackboard")
        return False
    s.memory.record_interaction(
        tuple(node),
        tuple(pair),
        None if answer is None else answer.winner,
        source="none" if answer is None else answer.source,
        strategy=s.strategy.name,
        person=person.get("who") if isinstance(person, dict) else None,
        room=s.room(),
        interrupted=broken_off(bb),
    )
    return True


class Learn(Step):
    """Record the round's interaction (and vote, if any); SUCCESS."""

    def __init__(self, name: str = "Learn") -> None:
        super().__init__(name=name)

    def on_tick(self) -> Status:
        s = self.s
        node, answer = self.bb.get(NODE), self.bb.get(ANSWER)
        if not record_round(self.bb, s, answer):
            return Status.FAILURE
        room = s.room()
        if answer is not None:
            now = s.clock.now()
            publish_vote(
                s.hub,
                now,
                node=node,
                winner=answer.winner,
                loser=answer.loser,
                source=answer.source,
                room=room,
            )
            publish_map_changed(s.hub, now, reason="vote")
        return Status.SUCCESS

    def shutdown(self) -> None:
        """The tree is going away: record a vote this round took but has not learned yet.

        py_trees calls ``shutdown()`` when the runtime closes, after the tree was stopped
        (which is when :class:`~behaviors.vote.AskForVote` keeps an answer it had not taken)
        and before the store closes.
        """
        if self.services is None or self.name in done_steps():
            return
        if not isinstance(self.bb.get(ANSWER), Answer):
            return
        log.info("learn: the app stops with a vote not yet learned; recording it")
        if self.on_tick() == Status.SUCCESS:
            done_steps().add(self.name)
