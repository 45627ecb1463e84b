"""The paper's protocol on the simulated robot: phases, rooms, counts, participants, observers.

One reduced protocol (every phase, small counts) is run once for the module; one full run
checks the paper's counts (24 + 72 = 96 measurements, 6 participants, 72 interactions,
3 attempts, 90 observers). Every count is recounted from the store, not taken from the runner.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from app.config import ConfigError
from app.experiment.protocol import (
    PAPER_ATTRIBUTE,
    Protocol,
    experiment_config,
    pick_of_attempts,
    run_protocol,
    simulate_observers,
)
from app.plugins import load_plugins
from app.sim.people import PreferenceModel
from app.store import Store, store_path

REDUCED = Protocol.reduced()


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    state = tmp_path_factory.mktemp("reduced") / "state"
    return run_protocol(4, "paper", state_dir=state, protocol=REDUCED)


@pytest.fixture(scope="module")
def store(reduced_run):
    with Store.open(store_path(reduced_run.state_dir), create=False, readonly=True) as s:
        yield s


def test_the_phases_run_in_the_papers_order_and_rooms(reduced_run, store):
    phases = [(s.phase, s.room) for s in reduced_run.sessions]
    assert phases == [
        ("explore", "6x5"),
        ("explore", "2x3"),
        ("train", "6x5"),
        ("train", "2x3"),
        ("validate", "4x4"),
    ]
    runs = store.runs()
    assert [r.mode for r in runs] == ["explore", "explore", "train", "train", "validate"]
    assert [s.run_id for s in reduced_run.sessions] == [r.id for r in runs]


def test_measurements_and_interactions_per_room_as_the_protocol_says(store):
    by = Counter((m.mode, m.room) for m in store.measurements())
    n = REDUCED.explore_samples
    per_room = REDUCED.participants_per_room * REDUCED.interactions_per_participant
    assert by[("explore", "6x5")] == n and by[("explore", "2x3")] == n
    # one measurement before every interaction, nothing else
    assert by[("train", "6x5")] == per_room and by[("train", "2x3")] == per_room
    assert by[("validate", "4x4")] == REDUCED.validation_attempts
    for room in ("6x5", "2x3"):
        interactions = store.interactions(room=room)
        assert len(interactions) == per_room
        assert all(i.shown[0] != i.shown[1] for i in interactions)
        assert all(i.winner in i.shown for i in interactions)  # everyone answered
    assert store.interactions(room="4x4") == []  # validation learns nothing
    assert not any(m.learned for m in store.measurements() if m.mode == "validate")


def test_each_participant_takes_part_in_their_share_of_interactions(reduced_run, store):
    people = reduced_run.participants
    assert Counter(p.room for p in people) == {"6x5": 1, "2x3": 1}
    for p in people:
        mine = [i for i in store.interactions(run_id=p.run_id) if p.arrives <= i.mono <= p.leaves]
        assert len(mine) == REDUCED.interactions_per_participant
    # the store names each participant apart from every other: a per-person analysis of the
    # store alone (the rooms' first people were both "sim-person-1") finds each one's votes
    by_label = Counter(i.person for i in store.interactions() if i.room in ("6x5", "2x3"))
    assert len(by_label) == len(people)
    assert set(by_label.values()) == {REDUCED.interactions_per_participant}


def test_validation_locates_on_the_trained_map_and_asks_90_observers(reduced_run, store):
    v = reduced_run.validation
    stored = [m.node for m in store.measurements() if m.mode == "validate"]
    assert [a.node for a in v.attempts] == stored
    cm = store.latest_map()
    for a in v.attempts:
        r, c = a.node
        votes = cm.votes[r, c]
        fitness = np.where(votes > 0, cm.wins[r, c] / np.maximum(votes, 1e-300), -1.0)
        assert a.pick == int(np.argmax(fitness))  # the paper's strategy: best fitness
        # the run's figures and reports name each node's best by the same rule
        assert cm.best_behavior(a.node, reduced_run.best_rule()) == a.pick
    assert reduced_run.learning.strategy == "paper"
    assert v.picked == pick_of_attempts([a.pick for a in v.attempts])
    assert len(v.observers) == 90
    assert all(o.other != v.picked and 0 <= o.other <= 3 for o in v.observers)
    assert len({o.other for o in v.observers}) == 3  # every other behaviour is compared
    assert v.samples_per_attempt == 3


def test_a_non_empty_state_dir_is_refused(tmp_path):
    (tmp_path / "old").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        run_protocol(1, state_dir=tmp_path, protocol=REDUCED)


def test_the_experiment_config_measures_time_of_drive_only_and_is_simulated():
    config = experiment_config(7, "thompson")
    enabled = load_plugins(config).enabled
    assert [a.name for a in enabled] == [PAPER_ATTRIBUTE]
    assert config.learning.strategy == "thompson"
    assert config.robot.backend == "sim" and config.camera.backend == "sim"
    assert config.map.seed == 7 and config.runtime.seed == 7
    assert config.web.enabled is False
    with pytest.raises(ValueError, match="unknown learning strategy 'greedy'"):
        experiment_config(7, "greedy")


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"explore_samples": 0}, "explore_samples"),
        ({"observers": 2.5}, "observers"),
        ({"validation_room": "6x5"}, "must differ"),
        ({"large_room": "big"}, "big"),
    ],
)
def test_bad_protocols_are_refused_with_the_field_named(fields, message):
    with pytest.raises((ValueError, ConfigError), match=message):
        Protocol(**fields)


@pytest.mark.parametrize(
    ("picks", "expected"),
    [
        ([1, 2, 1], 1),  # majority
        ([0, 1, 2], 2),  # no majority: the last attempt
        ([2, 1], 1),
        ([None, 3, None], 3),  # attempts without a pick do not count
        ([None], None),
        ([2, 2, 1, 1], 1),  # a tie between two: the one picked last
    ],
)
def test_the_pick_is_the_majority_else_the_last_attempt(picks, expected):
    assert pick_of_attempts(picks) == expected


def test_observers_follow_the_preference_model():
    sure = PreferenceModel(lapse=0.0, sharpness=50.0, person_sd=0.0)
    area = 16.0
    best = sure.true_best(area)
    rng = np.random.default_rng(0)
    liked = simulate_observers(sure, area, best, 90, rng)
    assert sum(o.preferred_pick for o in liked) == 90
    worst = int(np.argmin(sure.expected_fitness(area)))
    disliked = simulate_observers(sure, area, worst, 90, rng)
    assert sum(o.preferred_pick for o in disliked) == 0
    # the others are drawn uniformly: each about a third of 900
    many = simulate_observers(PreferenceModel(), area, best, 900, rng)
    shares = Counter(o.other for o in many)
    assert set(shares) == {b for b in range(4) if b != best}
    assert all(240 < k < 360 for k in shares.values())


@pytest.mark.slow
def test_the_full_protocol_has_the_papers_counts(tmp_path):
    run = run_protocol(11, "paper", state_dir=tmp_path / "state")
    with Store.open(store_path(tmp_path / "state"), create=False, readonly=True) as s:
        modes = Counter(m.mode for m in s.measurements())
        trained = [i for i in s.interactions() if i.room in ("6x5", "2x3")]
        per_room = Counter(i.room for i in trained)
        counted = Counter(
            (p.room, p.person_id)
            for p in run.participants
            for i in s.interactions(run_id=p.run_id)
            if p.arrives <= i.mono <= p.leaves
        )
    assert modes["explore"] == 24 and modes["train"] == 72
    assert modes["explore"] + modes["train"] == 96
    assert modes["validate"] == 3
    assert len(trained) == 72 and per_room == {"6x5": 36, "2x3": 36}
    assert len(run.participants) == 6
    assert len(counted) == 6 and set(counted.values()) == {12}
    assert len(run.validation.attempts) == 3 and len(run.validation.observers) == 90


def test_a_seed_replays_the_whole_experiment(tmp_path):
    tiny = Protocol(
        explore_samples=1,
        participants_per_room=1,
        interactions_per_participant=1,
        validation_attempts=1,
    )
    a = run_protocol(9, "thompson", state_dir=tmp_path / "a", protocol=tiny)
    b = run_protocol(9, "thompson", state_dir=tmp_path / "b", protocol=tiny)
    assert [s.sim_s for s in a.sessions] == [s.sim_s for s in b.sessions]
    assert a.validation == b.validation
    with (
        Store.open(store_path(tmp_path / "a"), create=False, readonly=True) as sa,
        Store.open(store_path(tmp_path / "b"), create=False, readonly=True) as sb,
    ):
        assert [m.raw for m in sa.measurements()] == [m.raw for m in sb.measurements()]
        assert [i.shown for i in sa.interactions()] == [i.shown for i in sb.interactions()]


def test_each_session_makes_its_own_random_choices(tmp_path):
    """Every session opens its own runtime; given the experiment's one seed, each room's
    training opened with the same pair (the tree's generator restarted from it). Over a few
    seeds, the two rooms' first pairs must not all be the same."""
    same = []
    for seed in (1, 2, 3):
        run = run_protocol(seed, "paper", state_dir=tmp_path / f"s{seed}", protocol=REDUCED)
        with Store.open(store_path(run.state_dir), create=False, readonly=True) as store:
            pairs = {
                room: store.interactions(room=room)[0].shown
                for room in (REDUCED.large_room, REDUCED.small_room)
            }
        same.append(pairs[REDUCED.large_room] == pairs[REDUCED.small_room])
    assert not all(same)


def test_the_trees_randomness_is_not_the_maps_nor_the_peoples(tmp_path):
    """One --seed seeds the map's initial vectors, the people and the tree: each must draw
    its own numbers, not the same stream."""
    from app.runtime import TREE_STREAM
    from app.testing import open_runtime, quick_config

    seed = 12
    tree = np.random.default_rng([seed, TREE_STREAM]).random(8)
    assert not np.allclose(tree, np.random.default_rng(seed).random(8))

    rt = open_runtime(tmp_path, "explore", people=0, config=quick_config(seed))
    try:
        drawn = rt.services.rng.random(8)
    finally:
        rt.close()
    assert np.allclose(drawn, tree)  # the runtime's generator is that separate stream
    assert not np.allclose(drawn, np.random.default_rng(seed).random(8))


def _record(run):
    """Everything a run's summary is made of, less wall-clock times."""
    from app.experiment.summary import experiment_summary

    summary = experiment_summary(run)
    for key in ("wall_s", "state_dir", "figures"):
        summary.pop(key, None)
    for session in summary.get("sessions", []):
        session.pop("wall_s", None)
    with Store.open(store_path(run.state_dir), create=False, readonly=True) as store:
        cm = store.latest_map()
        stored = (
            [(m.node, m.raw, m.mode, m.room) for m in store.measurements()],
            [(i.node, i.shown, i.winner, i.strategy, i.room) for i in store.interactions()],
            cm.vectors.tolist(),
            cm.wins.tolist(),
            cm.votes.tolist(),
        )
    sessions = [(s.phase, s.room, s.sim_s, s.measurements, s.interactions) for s in run.sessions]
    return summary, stored, sessions, run.validation, run.participants


def test_a_shared_phase_one_gives_the_runs_separate_ones_give(tmp_path):
    """The repeat runs phase one once per seed for all strategies: that must change nothing."""
    from app.experiment.protocol import run_protocols

    strategies = ("thompson", "paper")
    shared = run_protocols(
        6,
        strategies,
        state_dirs=[tmp_path / f"shared-{s}" for s in strategies],
        protocol=REDUCED,
    )
    assert [r.strategy for r in shared] == list(strategies)
    for strategy, run in zip(strategies, shared, strict=True):
        alone = run_protocol(
            6, strategy, state_dir=tmp_path / f"alone-{strategy}", protocol=REDUCED
        )
        assert _record(run) == _record(alone)
        assert run.learning.strategy == strategy
    # and the strategies did take different paths in phase two (else the check proves little)
    assert _record(shared[0])[1][1] != _record(shared[1])[1][1]


def test_run_protocols_refuses_bad_arguments(tmp_path):
    from app.experiment.protocol import run_protocols

    with pytest.raises(ValueError, match="one state directory per strategy"):
        run_protocols(1, ("paper", "thompson"), state_dirs=[tmp_path / "a"], protocol=REDUCED)
    with pytest.raises(ValueError, match="named twice"):
        run_protocols(1, ("paper", "paper"), state_dirs=[tmp_path / "a", tmp_path / "b"])
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x").write_text("")
    with pytest.raises(ValueError, match="is not empty"):
        run_protocols(1, ("paper", "thompson"), state_dirs=[tmp_path / "a", tmp_path / "b"])
    assert not (tmp_path / "a").exists()  # refused before anything ran
