"""deploy/affecta.service passes `systemd-analyze verify`, and says what the app relies on;
deploy/config.example.toml is a real-robot config the loader accepts."""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import build_parser
from app.config import RuntimeConfig, is_loopback_host, load_config

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "deploy" / "affecta.service"
EXAMPLE = ROOT / "deploy" / "config.example.toml"
INSTALLED_BIN = "/opt/affecta/.venv/bin/affecta"


def unit_settings(text: str) -> dict[tuple[str, str], list[str]]:
    """(section, key) -> values in order (systemd keys may repeat, e.g. Environment=)."""
    out: dict[tuple[str, str], list[str]] = {}
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault((section, key.strip()), []).append(value.strip())
    return out


def one(settings: dict[tuple[str, str], list[str]], section: str, key: str) -> str:
    values = settings[(section, key)]
    assert len(values) == 1, f"{key}= set {len(values)} times"
    return values[0]


def venv_affecta() -> Path:
    """The `affecta` script of the venv running the tests (what ExecStart points at)."""
    found = Path(sys.executable).parent / "affecta"
    if not found.exists():
        pytest.skip(f"no affecta script next to {sys.executable}: pip install -e . first")
    return found


def verify(unit_text: str, folder: Path) -> subprocess.CompletedProcess[str]:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (Debian package: systemd)")
    path = folder / "affecta.service"
    path.write_text(unit_text)
    return subprocess.run(
        [tool, "verify", str(path)], capture_output=True, text=True, timeout=60, cwd=folder
    )


def test_unit_passes_systemd_analyze_verify_without_a_warning(tmp_path):
    text = UNIT.read_text()
    assert INSTALLED_BIN in text
    # verify needs ExecStart's binary to exist: point it at this venv's affecta.
    done = verify(text.replace(INSTALLED_BIN, str(venv_affecta())), tmp_path)
    assert done.returncode == 0, done.stderr
    # verify exits 0 on ignored lines too (a misspelt key, a bad value): they are warnings.
    assert done.stderr.strip() == "" and done.stdout.strip() == "", done.stderr


def test_verify_would_catch_a_broken_unit(tmp_path):
    """The check above can fail: a misspelt key and a bad value are reported."""
    text = UNIT.read_text().replace(INSTALLED_BIN, str(venv_affecta()))
    broken = text.replace("NotifyAccess=main", "NotifyAcess=main").replace(
        "WatchdogSec=10s", "WatchdogSec=ten"
    )
    done = verify(broken, tmp_path)
    assert "NotifyAcess" in done.stderr and "ten" in done.stderr


def test_unit_is_a_notify_service_with_a_watchdog_restart_and_state_dir():
    s = unit_settings(UNIT.read_text())
    assert one(s, "Service", "Type") == "notify"
    assert one(s, "Service", "NotifyAccess") == "main"
    assert one(s, "Service", "Restart") == "on-failure"
    assert one(s, "Service", "StateDirectory") == "affecta"
    assert "AFFECTA_STATE_DIR=%S/affecta" in s[("Service", "Environment")]
    assert set(one(s, "Service", "SupplementaryGroups").split()) == {"dialout", "audio", "video"}
    assert one(s, "Service", "KillSignal") == "SIGTERM"
    assert one(s, "Install", "WantedBy") == "multi-user.target"
    # The feeder sends every WatchdogSec/2; that must outlast the slowest allowed tick.
    watchdog_s = float(one(s, "Service", "WatchdogSec").removesuffix("s"))
    slowest_tick = RuntimeConfig.__dataclass_fields__["tick_s"].metadata["check"]
    assert slowest_tick(1.0) is None and slowest_tick(1.01) is not None  # tick_s <= 1 s
    assert watchdog_s / 2 >= 5 * 1.0
    # Hardening must not hide the devices the groups grant.
    for key in ("PrivateDevices", "DevicePolicy", "MemoryDenyWriteExecute", "PrivateUsers"):
        assert ("Service", key) not in s, f"{key}= would break serial, camera or audio"


def test_unit_gives_the_web_servers_connections_and_the_apps_files_room():
    """A service's default soft limit of 1024 open files was all one device's idle
    connections needed to starve the robot (no descriptor left to reopen its serial port)."""
    from app.web.server import APP_FILES, MAX_CONNECTIONS

    s = unit_settings(UNIT.read_text())
    limit = int(one(s, "Service", "LimitNOFILE"))
    assert limit > 1024 and limit >= MAX_CONNECTIONS + APP_FILES


def test_exec_start_is_a_command_line_affecta_accepts():
    s = unit_settings(UNIT.read_text())
    argv = shlex.split(one(s, "Service", "ExecStart"))
    assert argv[0] == INSTALLED_BIN
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run"
    assert args.config == "/etc/affecta/config.toml"
    assert args.votes == "buttons"  # no terminal under systemd


def test_config_example_is_a_real_robot_on_the_lan_with_a_token():
    config = load_config(EXAMPLE)
    assert config.robot.backend == "roomba"
    assert config.robot.port.startswith("/dev/serial/by-id/usb-FTDI")
    for device in (config.voice, config.camera, config.microphone):
        assert device.backend not in ("sim",)
    assert config.antenna.backend == "roomba-pwm"
    assert config.web.enabled is True
    assert not is_loopback_host(config.web.host)
    assert config.web.token_required


def test_config_example_drives_every_behaviour_at_its_own_speed():
    """A speed limit below the table's fastest behaviour caps it, and two intensities drive
    alike; the shipped robot config must not (doctor warns about it)."""
    from app.behavior_table import configured_behavior_table

    config = load_config(EXAMPLE)
    table = configured_behavior_table(config)
    assert table.capped_by(config.robot.speed_limit_mm_s) == []
    assert config.robot.speed_limit_mm_s < 500  # and still below the OI's top speed


def test_config_example_commented_settings_are_valid_when_uncommented(tmp_path):
    """Every `# key = value` line in the example is a setting a user may switch on."""
    lines = EXAMPLE.read_text().splitlines()
    switched = []
    for line in lines:
        body = line.removeprefix("# ")
        if line.startswith("# ") and " = " in body and body.split(" = ")[0].isidentifier():
            switched.append(body)
        else:
            switched.append(line)
    assert len(switched) == len(lines) and switched != lines
    path = tmp_path / "all.toml"
    path.write_text("\n".join(switched) + "\n")
    config = load_config(path)
    assert config.voice.audio_device == "plughw:1,0"
    assert config.microphone.device == "USB"
    assert config.web.token is not None
