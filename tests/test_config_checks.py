"""Config values that every run would refuse are refused where the config is read: one line
naming the key, exit status 2, and nothing written to the robot's store."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from app.cli import main
from app.config import Config, ConfigError, config_from_dict, load_config
from app.store import Store, store_path
from app.testing import open_runtime


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"map": {"seed": -1}}, "map.seed"),
        ({"runtime": {"seed": -1}}, "runtime.seed"),
        ({"robot": {"sim": {"seed": -1}}}, "robot.sim.seed"),
        ({"sim": {"seed": -1}}, "sim.seed"),
        ({"learning": {"prior": [0.0, 0.0]}}, "learning.prior"),
        ({"learning": {"prior": [-1.0, 1.0]}}, "learning.prior"),
        ({"map": {"rows": 100000}}, "map.rows"),
        ({"map": {"cols": 2**63 - 1}}, "map.cols"),
        ({"web": {"max_streams_per_client": 0}}, "web.max_streams_per_client"),
        ({"web": {"max_streams_per_client": 1001}}, "web.max_streams_per_client"),
        ({"web": {"stream_timeout_s": 0.5}}, "web.stream_timeout_s"),
        ({"web": {"stream_timeout_s": "20"}}, "web.stream_timeout_s"),
        ({"attributes": {"time_of_drive": {"bounds": []}}}, "attributes.time_of_drive.bounds"),
        ({"store": {"state_dir": ""}}, "store.state_dir"),
        ({"sim": {"minutes": 1e308}}, "sim.minutes"),
        ({"sim": {"minutes": 525601}}, "sim.minutes"),
        ({"store": {"state_dir": "  "}}, "store.state_dir"),
    ],
)
def test_values_no_run_could_use_are_config_errors_naming_the_key(data, key):
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, "robot.toml")
    assert info.value.key == key


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"learning": {"prior": [1.0]}},
            "learning.prior: expected an array of 2 numbers, got [1.0]",
        ),
        (
            {"web": {"face_addresses": "10.0.0.5"}},
            "web.face_addresses: expected an array of strings",
        ),
    ],
)
def test_a_wrong_array_says_what_array_was_expected(data, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        config_from_dict(data)


def _write(tmp_path, text):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return str(path)


def _runs(state):
    if not store_path(state).exists():
        return 0
    with Store.open(store_path(state), create=False, readonly=True) as store:
        return store.run_count()


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[runtime]\nseed = -1\n", "runtime.seed: a seed must be >= 0"),
        ("[learning]\nprior = [0.0, 0.0]\n", "learning.prior: both values"),
        (
            "[attributes.time_of_drive]\nenabled = false\n[attributes.audio_level]\n"
            "enabled = false\n[attributes.room_colour]\nenabled = false\n",
            # (the store learned all three: each would be missing, which leaves nothing)
            "attributes: nothing with a weight is measured now: the stored map's audio_level",
        ),
        ('[store]\nstate_dir = ""\n', "store.state_dir: must not be empty"),
    ],
)
def test_simulate_refuses_them_in_one_line_and_records_no_run(tmp_path, capsys, toml, message):
    state = tmp_path / "state"
    assert main(["simulate", "--state", str(state), "--minutes", "1", "--no-web", "--quiet"]) == 0
    capsys.readouterr()
    runs = _runs(state)
    config = _write(tmp_path, toml)
    argv = ["simulate", "--config", config, "--state", str(state), "--minutes", "1", "--no-web"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert _runs(state) == runs


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["simulate", "--seed", "-1"], "a seed is an integer >= 0"),
        (["simulate", "--minutes", "inf"], "expected a finite number > 0"),
        (["experiment", "--seed", "-3"], "a seed is an integer >= 0"),
    ],
)
def test_bad_seeds_and_lengths_on_the_command_line_are_usage_errors(
    tmp_path, capsys, argv, message
):
    with pytest.raises(SystemExit) as info:
        main([*argv, "--state" if argv[0] == "simulate" else "--out", str(tmp_path / "x")])
    assert info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["simulate", "--state", "", "--minutes", "1", "--no-web", "--quiet"], "--state"),
        (["status", "--state", ""], "--state"),
        (["map", "extend", "--attribute", "audio_level", "--to", ""], "--to"),
        (["map", "extend", "--state", "", "--attribute", "audio_level", "--to", "x"], "--state"),
        (["report", "--out", ""], "--out"),
        (["report", "--state", "", "--out", "x"], "--state"),
        (["experiment", "--out", "", "--jobs", "1"], "--out"),
        (["plugins", "--state", ""], "--state"),
        (["config", "show", "--state", ""], "--state"),
    ],
)
def test_an_empty_directory_option_is_refused_not_replaced_by_another(
    tmp_path, capsys, monkeypatch, argv, option
):
    """``Path("")`` is the current directory, and an empty ``--state`` fell back to the next
    state directory in line (the user's own): each wrote or read where nobody asked."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert f"argument {option}: must not be empty" in capsys.readouterr().err
    assert not any(cwd.iterdir()) and not (tmp_path / "state").exists()


@pytest.mark.parametrize(
    ("option", "value", "setting"),
    [
        ("--people", "20000", {"people": 20000}),
        ("--people", "-1", {"people": -1}),
        ("--minutes", "1e308", {"minutes": 1e308}),
    ],
)
def test_simulate_holds_people_and_minutes_to_the_configs_own_limits(
    tmp_path, capsys, monkeypatch, option, value, setting
):
    """A huge --people hung drawing them, and --minutes 1e308 ran without end: both are
    refused before the run opens, in the words the config uses for its [sim] setting."""
    from app.runtime import Runtime

    def no_run(*args, **kwargs):
        raise AssertionError("the run was opened")

    monkeypatch.setattr(Runtime, "open", no_run)
    argv = ["simulate", "--state", str(tmp_path / "s"), option, value, "--no-web", "--quiet"]
    assert main(argv) == 2
    with pytest.raises(ConfigError) as info:
        config_from_dict({"sim": setting})
    assert capsys.readouterr().err == f"affecta: {option} {info.value.problem}\n"
    assert not (tmp_path / "s" / "affecta.db").exists()


@pytest.mark.parametrize(
    ("kind", "problem"),
    [
        ("fifo", "a named pipe (FIFO), not a file of settings"),
        ("device", "more than 1 MiB: not a file of settings (a device?)"),
    ],
)
def test_a_config_that_is_not_a_regular_file_is_refused_not_waited_on(tmp_path, kind, problem):
    """``AFFECTA_CONFIG=/dev/zero`` read without end and a FIFO blocked the open: both hung.
    Run in a child with a time limit (and a memory cap, so the old reading of /dev/zero
    fails fast instead of filling the machine)."""
    if kind == "fifo":
        path = tmp_path / "fifo.toml"
        os.mkfifo(path)
    else:
        path = "/dev/zero"
    cap = "import resource; resource.setrlimit(resource.RLIMIT_DATA, (1 << 30, 1 << 30))\n"
    code = cap + "import sys\nfrom app.cli import main\nsys.exit(main(['config', 'show']))\n"
    env = {**os.environ, "AFFECTA_CONFIG": str(path)}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=20
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr == f"affecta: config error: {path}: {problem}\n"


def test_dev_null_and_a_pipe_from_the_shell_are_read_as_configs(tmp_path, monkeypatch):
    """``--config /dev/null`` says "the defaults" whatever $AFFECTA_CONFIG says, and
    ``--config <(...)`` hands a pipe the shell writes: neither is a FIFO to wait on."""
    monkeypatch.setenv("AFFECTA_CONFIG", str(_write(tmp_path, "[map]\nrows = 12\n")))
    assert load_config("/dev/null") == Config(source="/dev/null")
    read, write = os.pipe()
    code = (
        "import sys\nfrom app.config import load_config\nprint(load_config(sys.argv[1]).map.rows)"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code, f"/dev/fd/{read}"],
        pass_fds=[read],
        stdout=subprocess.PIPE,
        text=True,
    )
    os.close(read)
    os.write(write, b"[map]\nrows = 7\n")
    os.close(write)
    out, _ = child.communicate(timeout=20)
    assert child.returncode == 0 and out.strip() == "7"


def test_a_config_that_is_a_symlink_to_a_file_is_read(tmp_path, capsys, monkeypatch):
    real = _write(tmp_path, "[map]\nrows = 12\n")
    link = tmp_path / "link.toml"
    link.symlink_to(real)
    monkeypatch.setenv("AFFECTA_CONFIG", str(link))
    assert main(["config", "show"]) == 0
    assert "rows = 12" in capsys.readouterr().out


def test_config_show_refuses_what_a_run_would_refuse(tmp_path, capsys):
    config = _write(tmp_path, "[attributes.nope]\nweight = 2.0\n")
    assert main(["config", "show", "--config", config]) == 2
    err = capsys.readouterr().err
    assert "attributes.nope" in err and "Traceback" not in err
    fine = _write(tmp_path, "[map]\nrows = 12\n")
    assert main(["config", "show", "--config", fine]) == 0
    assert "rows = 12" in capsys.readouterr().out


def test_resuming_a_map_without_a_now_enabled_attribute_says_how_to_extend_it(tmp_path):
    import dataclasses

    from app.config import AttributeConfig
    from app.map_attributes import MapLayoutError
    from app.testing import quick_config

    state = tmp_path / "state"
    open_runtime(state, "explore", people=0).close()  # time of drive only
    config = quick_config()
    attributes = dict(config.attributes)
    attributes["audio_level"] = AttributeConfig(enabled=True)
    more = dataclasses.replace(config, attributes=attributes)
    runs = _runs(state)
    with pytest.raises(MapLayoutError) as info:
        open_runtime(state, "explore", people=0, config=more)
    assert f"affecta map extend --state {state} --attribute audio_level" in str(info.value)
    assert _runs(state) == runs


def test_a_relative_behaviors_file_is_read_beside_the_config_file(tmp_path, capsys):
    from importlib import resources

    (tmp_path / "conf").mkdir()
    table = resources.files("app.data").joinpath("behaviors.toml").read_text(encoding="utf-8")
    (tmp_path / "conf" / "mine.toml").write_text(table)
    config = tmp_path / "conf" / "robot.toml"
    config.write_text('[tree]\nbehaviors_file = "mine.toml"\n')
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    argv = ["simulate", "--config", str(config), "--state", str(tmp_path / "s"),
            "--minutes", "1", "--no-web", "--quiet"]  # fmt: skip
    cwd = os.getcwd()
    os.chdir(elsewhere)
    try:
        assert main(argv) == 0, capsys.readouterr().err
        config.write_text('[tree]\nbehaviors_file = "missing.toml"\n')
        assert main(argv) == 2
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert "tree.behaviors_file = 'missing.toml'" in err and "no such file" in err


@pytest.mark.parametrize("command", ["tree", "doctor", "run"])
def test_a_bad_behaviour_table_is_named_by_tree_doctor_and_run(command, tmp_path, capsys):
    """The table's header says to check an edit with ``affecta tree`` or ``doctor``; ``run``
    on the robot must refuse it in one line (exit 2), not with a traceback."""
    from importlib import resources

    table = resources.files("app.data").joinpath("behaviors.toml").read_text(encoding="utf-8")
    fast = table.replace("speed_mm_s = 280", "speed_mm_s = 900", 1)
    assert fast != table
    (tmp_path / "fast.toml").write_text(fast)
    config = tmp_path / "robot.toml"
    config.write_text(
        '[robot]\nbackend = "roomba"\nport = "/dev/nonexistent-affecta"\n'
        '[tree]\nbehaviors_file = "fast.toml"\n'
    )
    argv = {
        "tree": ["tree", "--config", str(config)],
        "doctor": ["doctor", "--config", str(config), "--state", str(tmp_path / "s")],
        "run": ["run", "--config", str(config), "--state", str(tmp_path / "s"), "--votes", "none"],
    }[command]
    code = main(argv)
    out, err = capsys.readouterr()
    said = out + err
    assert code != 0, said
    assert "tree.behaviors_file = 'fast.toml'" in said and "speed_mm_s" in said and "900" in said
    assert "Traceback" not in said
    if command != "doctor":
        assert code == 2 and "Perform" not in out  # refused before anything else happened


def test_output_cut_short_by_its_reader_is_not_a_traceback(tmp_path):
    import json

    state = tmp_path / "state"
    open_runtime(state, "explore", people=0).close()
    with (state / "transitions.jsonl").open("a", encoding="utf-8") as log:
        for tick in range(1, 5001):  # far more than a pipe holds, so the writer meets EPIPE
            t = {"tick": tick, "t": tick / 10, "node": "Measure context", "from": "RUNNING",
                 "to": "SUCCESS"}  # fmt: skip
            log.write(json.dumps(t) + "\n")
    shell = f"{sys.executable} -m app status --state {state} --transitions | head -n 1 >/dev/null"
    done = subprocess.run(["sh", "-c", shell], capture_output=True, text=True)
    assert "Traceback" not in done.stderr and "BrokenPipeError" not in done.stderr, done.stderr


def test_a_plugins_own_settings_pass_through_and_the_apps_keys_stay_checked(tmp_path):
    from app.config import load_config

    text = (
        "[attributes.light_level]\nweight = 0.5\n"
        '[attributes.light_level.settings]\nframes = 5\nmode = "fast"\n'
    )
    config = load_config(_write(tmp_path, text))
    assert config.attributes["light_level"].settings == {"frames": 5, "mode": "fast"}
    with pytest.raises(ConfigError, match=r"attributes\.light_level\.frames: unknown key"):
        config_from_dict({"attributes": {"light_level": {"frames": 5}}})  # not in settings
    with pytest.raises(ConfigError, match=r"attributes\.x\.weight: expected a finite number"):
        config_from_dict({"attributes": {"x": {"weight": float("nan")}}})


def test_a_multi_dimensional_attribute_takes_one_bounds_pair_per_dimension():
    from app.plugins import load_plugins

    per_dim = {"room_colour": {"bounds": [[-1.0, 1.0], [-0.5, 0.5]]}}
    plugins = load_plugins(config_from_dict({"attributes": per_dim}), autoload=False)
    assert plugins.attributes["room_colour"].bounds == ((-1.0, 1.0), (-0.5, 0.5))
    with pytest.raises(ConfigError, match=r"low must be below high, got \[0\.5, -0\.5\]"):
        config_from_dict({"attributes": {"room_colour": {"bounds": [[-1.0, 1.0], [0.5, -0.5]]}}})
    three = {"room_colour": {"bounds": [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]}}
    with pytest.raises(ConfigError, match=r"room_colour\.bounds: .*3 bounds pairs for its 2"):
        load_plugins(config_from_dict({"attributes": three}), autoload=False)


def test_an_empty_behaviour_table_name_is_a_config_error():
    with pytest.raises(ConfigError, match=r"tree\.behaviors_file: must not be empty"):
        config_from_dict({"tree": {"behaviors_file": ""}})
