"""``affecta map show``: the learned map as text, read from a real store."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.cli import main
from app.clock import VirtualClock
from app.config import LearningConfig
from app.context_map import ContextMap
from app.learning import make_strategy
from app.memory import Memory
from app.store import DB_NAME, Store


def known_map() -> ContextMap:
    """A 3x4 map whose vectors are set by hand and whose votes do not spread (radius 0)."""
    cm = ContextMap(rows=3, cols=4, n_attributes=2, seed=0, radius=0, attributes=("tod", "sound"))
    vectors = np.zeros((3, 4, 2))
    vectors[:, :, 0] = [
        [0.05, 0.15, 0.25, 0.35],
        [0.45, 0.55, 0.65, 0.75],
        [0.85, 0.95, 1.0, 0.0],
    ]
    vectors[:, :, 1] = 0.5
    cm.vectors = vectors
    return cm


def make_store(state: Path) -> Memory:
    state.mkdir(parents=True, exist_ok=True)
    store = Store.open(state / DB_NAME)
    run = store.start_run(mode="sim", config={})
    return Memory.open(store, new_map_factory=known_map, run_id=run, clock=VirtualClock())


def grid_after(lines: list[str], title: str, rows: int) -> list[list[str]]:
    """The cells of the grid printed under the line starting with ``title``."""
    start = next(i for i, line in enumerate(lines) if line.startswith(title))
    body = lines[start + 2 : start + 2 + rows]  # skip the title and the column header
    return [line.split()[1:] for line in body]


def test_show_prints_best_behaviours_vectors_and_totals(tmp_path, capsys):
    state = tmp_path / "robot"
    with make_store(state) as memory:
        memory.record_interaction((1, 2), (3, 1), 3, source="sim", strategy="paper")
        memory.record_interaction((1, 2), (0, 3), 3, source="sim", strategy="paper")
        memory.record_interaction((2, 0), (0, 1), 0, source="sim", strategy="paper")
        memory.record_interaction((0, 0), (0, 1), None, source="sim", strategy="paper")
        # a measurement that does not learn, so the hand-set vectors stay as they are
        memory.observe({"tod": 1.0, "sound": None}, np.array([0.1, 0.5]), learn=False, mode="sim")

    assert main(["map", "show", "--state", str(state)]) == 0
    lines = capsys.readouterr().out.splitlines()

    best = grid_after(lines, "best behaviour per node", rows=3)
    assert best == [
        [".", ".", ".", "."],
        [".", ".", "3", "."],
        ["0", ".", ".", "."],
    ]
    tod = grid_after(lines, "attribute tod", rows=3)
    assert tod == [
        ["0", "1", "2", "3"],
        ["4", "5", "6", "7"],
        ["8", "9", "9", "0"],
    ]
    sound = grid_after(lines, "attribute sound", rows=3)
    assert sound == [["5"] * 4] * 3
    totals = next(line for line in lines if line.startswith("totals:"))
    assert "3 votes in 4 interactions" in totals
    assert "1 measurements (0 learned)" in totals
    assert "3 map events" in totals
    assert "attributes: tod, sound" in "\n".join(lines)


def test_show_uses_the_state_dir_from_the_config(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("AFFECTA_STATE_DIR", raising=False)
    state = tmp_path / "from-config"
    make_store(state).close()
    config = tmp_path / "affecta.toml"
    config.write_text(f'[store]\nstate_dir = "{state}"\n')
    assert main(["map", "show", "--config", str(config)]) == 0
    assert f"from {state / DB_NAME}" in capsys.readouterr().out


def test_show_without_a_store_says_how_to_make_one(tmp_path, capsys):
    state = tmp_path / "nothing-here"
    assert main(["map", "show", "--state", str(state)]) == 2
    err = capsys.readouterr().err
    assert f"no store in {state} (run affecta simulate --state {state} first)" in err
    assert not state.exists()  # looking does not create anything


def test_show_with_a_damaged_store_names_the_file(tmp_path, capsys):
    state = tmp_path / "robot"
    state.mkdir()
    (state / DB_NAME).write_bytes(b"this is not a database" * 50)
    assert main(["map", "show", "--state", str(state)]) == 2
    err = capsys.readouterr().err
    assert str(state / DB_NAME) in err and "not an SQLite database" in err


def test_show_names_the_best_by_the_strategy_the_store_learned_with(tmp_path, capsys):
    """At a node where 0 won its only duel and 1 won 8 of 10, fitness names 0 (1.0 > 0.8)
    and Thompson's posterior mean names 1 (9/12 > 2/3): the grid shows what the robot that
    learned the map performs there, whatever the default config's strategy is."""
    picks = {}
    for recorded in ("thompson", "paper", "someone-elses"):
        state = tmp_path / recorded
        with make_store(state) as memory:
            memory.record_interaction((1, 1), (0, 3), 0, source="sim", strategy=recorded)
            for i in range(10):
                winner = 1 if i < 8 else 2
                memory.record_interaction((1, 1), (1, 2), winner, source="sim", strategy=recorded)
            cm = memory.map
            thompson = make_strategy(LearningConfig(strategy="thompson"))
            assert thompson.best(cm.wins[1, 1], cm.votes[1, 1]) == 1
        config = tmp_path / "paper.toml"
        config.write_text('[learning]\nstrategy = "paper"\n')
        assert main(["map", "show", "--state", str(state), "--config", str(config)]) == 0
        lines = capsys.readouterr().out.splitlines()
        header = next(line for line in lines if line.startswith("best behaviour per node"))
        picks[recorded] = (header.split(", by ")[1].split(" (")[0], grid_after(lines, header, 3))
    assert picks["thompson"][0] == "the thompson strategy" and picks["thompson"][1][1][1] == "1"
    assert picks["paper"][0] == "the paper strategy" and picks["paper"][1][1][1] == "0"
    # a strategy this version does not know: the config's names the best
    assert picks["someone-elses"][0] == "the paper strategy"


def test_show_uses_the_prior_the_store_learned_with(tmp_path, capsys):
    """Thompson's best depends on its prior: 3 of 3 against 9 of 12 is the first behaviour
    under Beta(1, 1) (4/5 > 10/14) and the second under Beta(5, 5) (8/13 < 14/22)."""
    import dataclasses

    from app.config import Config, config_to_dict

    learned_with = Config()
    learned_with = dataclasses.replace(
        learned_with, learning=dataclasses.replace(learned_with.learning, prior=(5.0, 5.0))
    )
    state = tmp_path / "robot"
    state.mkdir()
    store = Store.open(state / DB_NAME)
    run = store.start_run(mode="sim", config=config_to_dict(learned_with))
    with Memory.open(store, new_map_factory=known_map, run_id=run, clock=VirtualClock()) as memory:
        for _ in range(3):
            memory.record_interaction((1, 1), (0, 2), 0, source="sim", strategy="thompson")
        for i in range(12):
            winner = 1 if i < 9 else 3
            memory.record_interaction((1, 1), (1, 3), winner, source="sim", strategy="thompson")
        cm = memory.map
        wins, votes = cm.wins[1, 1], cm.votes[1, 1]
        picks = {
            prior: make_strategy(LearningConfig(strategy="thompson", prior=prior)).best(wins, votes)
            for prior in ((1.0, 1.0), (5.0, 5.0))
        }
    assert picks[(1.0, 1.0)] != picks[(5.0, 5.0)]  # (so the check below can tell them apart)
    assert main(["map", "show", "--state", str(state)]) == 0  # the default config: Beta(1, 1)
    lines = capsys.readouterr().out.splitlines()
    assert grid_after(lines, "best behaviour per node", rows=3)[1][1] == str(picks[(5.0, 5.0)])


def test_a_store_whose_snapshots_are_gone_is_damaged_to_show_report_and_extend(tmp_path, capsys):
    """Map events with no initial snapshot: simulate refused the store as damaged while
    ``map show``, ``report`` and ``map extend`` said it held no map yet."""
    import sqlite3

    state = tmp_path / "robot"
    with make_store(state) as memory:
        memory.record_interaction((1, 2), (3, 1), 3, source="sim", strategy="paper")
    with sqlite3.connect(state / DB_NAME) as db:
        db.execute("DELETE FROM snapshots")
    db.close()
    damaged = f"affecta: {state / DB_NAME}: damaged: map events but no initial snapshot\n"
    assert main(["map", "show", "--state", str(state)]) == 2
    assert capsys.readouterr().err == damaged
    assert main(["report", "--state", str(state), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == damaged
    config = tmp_path / "extend.toml"
    config.write_text("[attributes.audio_level]\nenabled = true\n")
    argv = ["map", "extend", "--config", str(config), "--state", str(state),
            "--attribute", "audio_level", "--to", str(tmp_path / "new")]  # fmt: skip
    assert main(argv) == 2
    assert capsys.readouterr().err == damaged
