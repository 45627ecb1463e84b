"""``affecta simulate`` serves the live pages by default, and can be paced for people to watch."""

from __future__ import annotations

import json
import re
import time
import urllib.request

import pytest

from app.cli import main
from app.clock import VirtualClock
from app.config import config_from_dict
from app.events import EventHub
from app.hardware import build_robot
from app.hardware.errors import HardwareError
from app.web.face import WebFace


@pytest.fixture
def web_config(tmp_path):
    path = tmp_path / "web.toml"
    path.write_text("[web]\nport = 0\n")
    return str(path)


def test_simulate_serves_the_pages_while_it_runs_and_stops_them_after(
    tmp_path, web_config, capsys, monkeypatch
):
    seen = {}
    from app.runtime import Runtime

    real_step = Runtime.step

    def step_and_look(self):
        status = real_step(self)
        if "state" not in seen and self.ticks == 50:
            url = re.search(r"(http://127\.0\.0\.1:\d+)/face", capsys.readouterr().err).group(1)
            seen["url"] = url
            with urllib.request.urlopen(url + "/api/state", timeout=5) as response:
                seen["state"] = json.load(response)
        return status

    monkeypatch.setattr(Runtime, "step", step_and_look)
    code = main(
        [
            "simulate",
            "--config",
            web_config,
            "--minutes",
            "0.5",
            "--quiet",
            "--state",
            str(tmp_path / "s"),
            "--seed",
            "4",
        ]
    )
    assert code == 0
    assert seen["state"]["voting"] is True
    assert seen["state"]["latest"]["tree"]["data"]["mode"] == "train"
    with pytest.raises(OSError):  # the server is gone once the run ends
        urllib.request.urlopen(seen["url"] + "/api/state", timeout=2)


def test_no_web_serves_nothing(tmp_path, web_config, capsys):
    assert (
        main(
            [
                "simulate",
                "--config",
                web_config,
                "--minutes",
                "0.2",
                "--quiet",
                "--no-web",
                "--state",
                str(tmp_path / "s"),
            ]
        )
        == 0
    )
    assert "web pages" not in capsys.readouterr().err


def test_pace_holds_the_simulation_to_the_asked_speed(tmp_path, web_config, capsys):
    start = time.monotonic()
    # 6 simulated seconds at 20x real time: at least 0.3 s of wall time
    assert (
        main(
            [
                "simulate",
                "--config",
                web_config,
                "--minutes",
                "0.1",
                "--quiet",
                "--no-web",
                "--pace",
                "20",
                "--state",
                str(tmp_path / "s"),
            ]
        )
        == 0
    )
    assert time.monotonic() - start >= 0.3
    assert main(["simulate", "--pace", "0", "--no-web", "--state", str(tmp_path / "t")]) == 2
    assert "--pace must be > 0" in capsys.readouterr().err


def test_the_web_face_backend_publishes_to_the_runtime_hub():
    config = config_from_dict({"face": {"backend": "web"}})
    hub = EventHub()
    robot = build_robot(config, clock=VirtualClock(), hub=hub)
    try:
        assert isinstance(robot.face, WebFace)
        robot.face.show("excited", 3)
        assert hub.latest("face")["face"].data == {"expression": "excited", "intensity": 3}
    finally:
        robot.close()
    with pytest.raises(HardwareError, match="event hub"):
        build_robot(config, clock=VirtualClock())


def test_the_tick_loop_feeds_the_systemd_watchdog_and_reports_ready(tmp_path, monkeypatch):
    import socket

    from app.runtime import Runtime
    from app.sim.world import SimWorld
    from app.testing import sim_config

    sock_path = tmp_path / "notify"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(sock_path))
    server.settimeout(2)
    monkeypatch.setenv("NOTIFY_SOCKET", str(sock_path))
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    config = sim_config(1)
    rt = Runtime.open(config, "explore", state_dir=tmp_path / "s", world=SimWorld("6x5", seed=1))
    try:
        messages = [server.recv(4096).decode()]
        messages.append(server.recv(4096).decode())
        rt.run(max_ticks=3, handle_signals=False)
        messages.append(server.recv(4096).decode())
    finally:
        rt.close()
    messages.append(server.recv(4096).decode())
    server.close()
    assert messages[0] == "READY=1"
    assert messages[1].startswith("STATUS=explore")
    assert messages[2] == "WATCHDOG=1"
    assert messages[3] == "STOPPING=1"


def test_a_seeded_simulation_replays_exactly(tmp_path, capsys):
    from app.store import Store, store_path

    def run(name: str) -> list[tuple]:
        state = tmp_path / name
        assert (
            main(
                [
                    "simulate",
                    "--minutes",
                    "3",
                    "--quiet",
                    "--no-web",
                    "--seed",
                    "7",
                    "--state",
                    str(state),
                ]
            )
            == 0
        )
        with Store.open(store_path(state), readonly=True) as store:
            return [(m.vector, m.node) for m in store.measurements()] + [
                (i.node, i.shown, i.winner) for i in store.interactions()
            ]

    first, second = run("a"), run("b")
    assert first and first == second


def test_the_printed_pages_put_the_lan_addresses_first_and_the_token_in_the_face_link():
    from app.commands._web import web_pages_text

    text = web_pages_text(["http://127.0.0.1:8765", "http://192.0.2.2:8765"], "834408")
    lines = text.splitlines()
    assert lines[0] == "web pages:"
    assert lines[1].split()[0] == "http://192.0.2.2:8765/face?token=834408"  # a phone's link
    assert "http://127.0.0.1:8765/face?token=834408" in lines[2]
    assert "http://192.0.2.2:8765/vote" in lines[1] and "pairing token 834408" in lines[3]
    plain = web_pages_text(["http://127.0.0.1:8765"], None)
    assert "?token" not in plain and "pairing" not in plain
