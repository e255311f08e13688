"""runtime.config and the `lidarpilot run` flags: TOML validated with errors that name the key; flags override."""

from __future__ import annotations

import pytest

from runtime.cli import prepare_run
from runtime.config import ConfigError, DaemonConfig, load_config, parse_goal

FULL = """
model = "m.onnx"
goals = [[1.0, 0.5], [0, -1]]
exit_on_goal = true
log_level = "DEBUG"
startup_timeout_s = 5

[lidar]
device = "/dev/ttyUSB0"
baudrate = 256000
mount_yaw_deg = 180
read_interval_ms = 0

[base]
device = "kobuki:/dev/kobuki"

[supervisor]
stop_distance_m = 0.35
latency_budget_ms = 20
overrun_limit = 5

[realtime]
enabled = true
priority = 20
cpus = [1]
gc = "disable"
"""


def write(tmp_path, text: str):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_full_file_is_read(tmp_path):
    cfg = load_config(write(tmp_path, FULL))
    assert cfg.model == "m.onnx" and cfg.goals == ((1.0, 0.5), (0.0, -1.0)) and cfg.exit_on_goal
    assert cfg.log_level == "debug" and cfg.startup_timeout_s == 5.0
    assert cfg.lidar.baudrate == 256000 and cfg.lidar.mount_yaw_deg == 180.0 and cfg.lidar.read_interval_ms == 0.0
    assert cfg.base.device == "kobuki:/dev/kobuki"
    assert cfg.supervisor.stop_distance_m == 0.35 and cfg.supervisor.overrun_limit == 5
    assert cfg.realtime.cpus == (1,) and cfg.realtime.gc == "disable"
    cfg.require_runnable()


def test_defaults():
    cfg = load_config(None)
    assert cfg == DaemonConfig()
    assert cfg.supervisor.latency_budget_ms == 50.0 and cfg.supervisor.stale_revolutions == 2.0
    assert cfg.startup_timeout_s == 30.0 and cfg.lidar.baudrate == 115200


@pytest.mark.parametrize("text,key", [
    ('[lidar]\nbaud = 1', "lidar.baud"),
    ('speed = 2', "speed"),
    ('[lidar]\nbaudrate = "fast"', "lidar.baudrate"),
    ('[lidar]\nbaudrate = 1.5', "lidar.baudrate"),
    ('[supervisor]\nstop_distance_m = -1', "supervisor.stop_distance_m"),
    ('[supervisor]\nlatency_budget_ms = 0', "supervisor.latency_budget_ms"),
    ('[supervisor]\noverrun_limit = true', "supervisor.overrun_limit"),
    ('exit_on_goal = "yes"', "exit_on_goal"),
    ('log_level = "loud"', "log_level"),
    ('goals = [[1, 2, 3]]', "goals[0]"),
    ('goals = "1,2"', "goals"),
    ('[realtime]\ncpus = [-1]', "realtime.cpus"),
    ('[realtime]\ngc = "sometimes"', "realtime.gc"),
    ('[lidar]\nmin_range_m = 5\nmax_range_m = 4', "lidar.min_range_m"),
    ('[base]\ndevice = "/dev/kobuki"', "base.device"),
    ('lidar = 3', "[lidar]"),
])
def test_bad_values_name_the_key(tmp_path, text, key):
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, text))
    assert key in str(e.value)
    assert str(tmp_path / "c.toml") in str(e.value)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "model = \n"))
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "absent.toml")


def test_overrides_win_and_none_is_ignored(tmp_path):
    cfg = load_config(write(tmp_path, FULL), {"lidar.device": "/dev/pts/9", "model": None, "lidar.baudrate": 115200})
    assert cfg.lidar.device == "/dev/pts/9" and cfg.model == "m.onnx" and cfg.lidar.baudrate == 115200


def test_require_runnable_names_what_is_missing():
    with pytest.raises(ConfigError, match="model"):
        DaemonConfig().require_runnable()
    cfg = load_config(None, {"model": "m.onnx", "lidar.device": "/dev/x", "base.device": "kobuki:/dev/y"})
    with pytest.raises(ConfigError, match="goals"):
        cfg.require_runnable()


def test_parse_goal():
    assert parse_goal("1.5,-0.5") == (1.5, -0.5)
    for bad in ("1", "a,b", "1,2,3", "nan,0"):
        with pytest.raises(ValueError, match="--goal"):
            parse_goal(bad)


def test_run_flags_override_the_file(tmp_path):
    cfg_path = write(tmp_path, FULL)
    cfg = prepare_run(["--config", str(cfg_path), "--lidar", "/dev/pts/3", "--lidar-baud", "115200",
                       "--goal", "2,3", "--report", str(tmp_path / "r.json"), "--max-decisions", "10"])
    assert cfg.lidar.device == "/dev/pts/3" and cfg.lidar.baudrate == 115200
    assert cfg.goals == ((2.0, 3.0),)  # flags replace the file's goal list
    assert cfg.exit_on_goal and cfg.model == "m.onnx" and cfg.max_decisions == 10


@pytest.mark.parametrize("argv,needle", [
    (["--lidar", "/dev/x", "--base", "kobuki:/dev/y", "--goal", "1,1"], "model"),
    (["--model", "m", "--lidar", "/dev/x", "--base", "roomba:/dev/y", "--goal", "1,1"], "roomba"),
    (["--model", "m", "--lidar", "/dev/x", "--base", "kobuki:/dev/y", "--goal", "1;1"], "--goal"),
    (["--model", "m", "--lidar", "/dev/x", "--base", "kobuki:/dev/y", "--goal", "1,1", "--bogus"], "--bogus"),
    (["--model", "m", "--lidar", "/dev/x", "--base", "kobuki:/dev/y", "--goal", "1,1",
      "--report", "/nonexistent-dir/r.json"], "report"),
])
def test_run_flag_errors(argv, needle):
    with pytest.raises(ValueError) as e:
        prepare_run(argv)
    assert needle in str(e.value)
