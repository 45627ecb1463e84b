"""An answer the vote box accepted is never dropped: not when a hazard pre-empts the question
before the tree picks the answer up, not when the app stops in that moment, and not when it
comes at the very end of the time to answer. (The web page has already told the person
"accepted".)"""

from __future__ import annotations

import os
import signal

from app.store import Store, store_path
from app.testing import open_runtime


def _tip(rt):
    tip = rt.root.tip()
    return tip.name if tip is not None else None


def _asking(rt):
    """Run until the robot asks; the open question (the simulated people never answer)."""
    assert rt.run(until=lambda r: _tip(r) == "Ask which fitted", seconds=900) == "until"
    question = rt.votebox.current
    assert question is not None
    return question


def _hand_on_the_bumper(rt, side="left"):
    """At the question, a hand on the bumper: two steps later the guard has pre-empted it."""
    question = _asking(rt)
    rt.robot.sim.roomba.set_bump(side)
    rt.step()
    rt.step()
    return question


def _interactions(state):
    with Store.open(store_path(state), create=False, readonly=True) as store:
        return store.interactions(), store.totals().votes


def test_a_vote_that_arrives_with_a_hazard_is_learned_after_the_recovery(tmp_path):
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        question = _asking(rt)
        rt.robot.sim.roomba.set_cliff("front_left")
        rt.step()  # the poll after this tick sees the cliff
        answer = rt.votebox.submit(question.id, "first", source="web", now=rt.now)
        rt.step()  # the guard pre-empts the question before it reads the answer
        guard = next(n for n in rt.root.iterate() if n.name == "Safety guard")
        assert guard.phase == "hold"
        rt.robot.sim.roomba.set_cliff("front_left", False)
        assert rt.run(until=lambda r: r.counts.interactions >= 1, seconds=300) == "until"
        asked_again = rt.votebox.current is not None and rt.votebox.current.id != question.id
    finally:
        rt.close()
    (interaction,), votes = _interactions(tmp_path)
    assert (interaction.winner, interaction.source) == (answer.winner, "web")
    assert votes == 1
    assert not asked_again  # the person was not asked again for the vote they gave


def test_a_vote_accepted_just_before_the_app_stops_is_in_the_store(tmp_path):
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    accepted = []
    try:
        question = _asking(rt)

        def vote_then_sigterm(r):
            if not accepted:
                accepted.append(r.votebox.submit(question.id, "second", source="web", now=r.now))
                os.kill(os.getpid(), signal.SIGTERM)  # systemctl stop, between two ticks
            return False

        assert rt.run(until=vote_then_sigterm, seconds=60) == "stopped"
    finally:
        rt.close()
    (interaction,), votes = _interactions(tmp_path)
    assert (interaction.winner, interaction.source) == (accepted[0].winner, "web")
    assert votes == 1
    restarted = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        assert restarted.counts.votes == 1  # and the restarted robot has learned it
    finally:
        restarted.close()


def test_a_stop_without_an_answer_records_no_interaction(tmp_path):
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        _asking(rt)
    finally:
        rt.close()
    interactions, votes = _interactions(tmp_path)
    assert interactions == [] and votes == 0  # nothing is made up for a half-done round


def test_a_vote_accepted_at_the_deadline_counts(tmp_path):
    """The web thread's vote lands between the step's look at the box and its look at the
    clock (forced here; on the robot a microsecond's window): it was on time, so it counts."""
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        question = _asking(rt)
        box, clock = rt.votebox, rt.clock
        look = box.answer_for
        accepted = []

        def answer_for(question_id):
            found = look(question_id)
            if found is None and not accepted and clock.now() + rt.tick_s > question.deadline:
                accepted.append(box.submit(question_id, "second", source="web", now=clock.now()))
                clock.advance(question.deadline - clock.now() + 1e-6)
            return found

        box.answer_for = answer_for  # type: ignore[method-assign]
        assert rt.run(until=lambda r: r.counts.interactions >= 1, seconds=120) == "until"
    finally:
        rt.close()
    assert accepted
    (interaction,), votes = _interactions(tmp_path)
    assert (interaction.winner, interaction.source) == (accepted[0].winner, "web")
    assert votes == 1


def test_an_answer_given_while_the_robot_recovers_from_a_hand_on_its_bumper_counts(tmp_path):
    """A person touches the robot while it asks: the guard takes over, and the question stays
    open meanwhile, so their answer (the web page says "accepted") is the round's vote."""
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        question = _hand_on_the_bumper(rt)
        guard = next(n for n in rt.root.iterate() if n.name == "Safety guard")
        assert guard.status.name == "RUNNING"  # the guard has pre-empted the question
        rt.robot.sim.roomba.set_bump("left", False)
        answer = rt.votebox.submit(question.id, "second", source="web", now=rt.now)
        said = len(rt.robot.voice.said)
        assert rt.run(until=lambda r: r.counts.interactions >= 1, seconds=300) == "until"
        ask = next(n for n in rt.root.iterate() if n.name == "Ask which fitted")
        asked_again = ask.question in [u.text for u in rt.robot.voice.said[said:]]
    finally:
        rt.close()
    (interaction,), votes = _interactions(tmp_path)
    assert (interaction.winner, interaction.source) == (answer.winner, "web")
    assert votes == 1 and not asked_again  # not asked again for the answer they gave


def test_an_answer_given_during_a_recovery_the_app_stops_in_is_in_the_store(tmp_path):
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        question = _hand_on_the_bumper(rt, "right")
        answer = rt.votebox.submit(question.id, "first", source="web", now=rt.now)
    finally:
        rt.close()  # still recovering: the step never resumed to take the answer
    (interaction,), votes = _interactions(tmp_path)
    assert (interaction.winner, interaction.source, votes) == (answer.winner, "web", 1)


def test_unanswered_over_a_recovery_the_question_is_asked_again(tmp_path):
    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        question = _hand_on_the_bumper(rt)
        said = len(rt.robot.voice.said)  # (the question was said before the hand came)
        rt.robot.sim.roomba.set_bump("left", False)
        assert rt.run(until=lambda r: _tip(r) == "Ask which fitted", seconds=120) == "until"
        again = rt.votebox.current
        assert again is not None and again.id != question.id  # a new question, a new deadline
        ask = next(n for n in rt.root.iterate() if n.name == "Ask which fitted")
        assert ask.question in [u.text for u in rt.robot.voice.said[said:]]  # said aloud again
    finally:
        rt.close()


def test_an_answer_kept_over_a_round_begun_anew_is_not_taken_for_the_new_round(tmp_path, caplog):
    """A custom tree that resets the round while the robot recovers: the answer was to the
    old round's question, and the new round asks its own (even for the same pair)."""
    import py_trees

    from behaviors.common import DONE

    rt = open_runtime(tmp_path, "train", room="6x5", no_answer=1.0)
    try:
        question = _hand_on_the_bumper(rt)
        rt.votebox.submit(question.id, "first", source="web", now=rt.now)
        py_trees.blackboard.Blackboard.set(DONE, set())  # the round begun anew
        rt.robot.sim.roomba.set_bump("left", False)
        assert rt.run(until=lambda r: r.counts.interactions >= 1, seconds=600) == "until"
    finally:
        rt.close()
    (interaction,), votes = _interactions(tmp_path)
    assert interaction.source != "web" and votes == 0  # the new round's own question timed out
    assert f"an answer to question {question.id} came while the robot recovered" in caplog.text
