"""``affecta serve --state DIR`` as a real process: it serves a stored run read-only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import urllib.error
import urllib.request

import pytest
from test_web_server import make_store

from app.clock import VirtualClock
from app.config import LearningConfig
from app.learning import make_strategy
from app.store import Store


def test_serve_shows_a_stored_run_and_takes_no_votes(tmp_path):
    state = tmp_path / "run"
    state.mkdir()
    _nodes, memory = make_store(state / "affecta.db", VirtualClock())
    memory.close()
    with Store.open(state / "affecta.db", readonly=True) as store:
        # the store's interactions name no known strategy: the default config's names the best
        default = make_strategy(LearningConfig())
        expected_best = store.latest_map().best_behavior_map(default.best).tolist()
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", "--state", str(state), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # Ctrl-C as a terminal sends it: a test run as a background job (nohup ... &, some CI
        # runners) has SIGINT ignored, which a child inherits and Python then keeps ignoring
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        assert "read-only" in lines[0]
        url = lines[1].split("dashboard: ")[1].strip().removesuffix("/dashboard")
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url + "/api/map", timeout=5) as response:
            assert json.load(response)["best"] == expected_best
        with urllib.request.urlopen(url + "/dashboard", timeout=5) as response:
            assert response.status == 200
        vote = urllib.request.Request(
            url + "/api/vote",
            data=b'{"question_id": "q1", "choice": "first"}',
            headers={"Content-Type": "application/json"},
        )
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(vote, timeout=5)
        assert refused.value.code == 403
        assert "voting is off" in json.load(refused.value)["error"]
    finally:
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=10)
    assert proc.returncode == 130, err


def test_serve_without_a_store_is_a_clear_error(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "app", "serve", "--state", str(tmp_path / "none"), "--port", "0"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 2
    assert "no store in" in result.stderr
