"""Config loading: validation messages, environment overrides and the documented
precedence (defaults < file < environment < command line), and ``posd check-config``."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from services.cli import main
from services.config import (
    ConfigFileError,
    PosdConfig,
    effective_document,
    load_config,
    to_toml,
)

ROOT = Path(__file__).resolve().parents[1]

UPP_CONFIG = """
[hal]
backend = "upp"
[hal.options]
path = "/dev/shm/posd-test-never-opened"

[[hal.channels]]
kind = "counter"
name = "enc_rl"
role = "left_wheel"
bits = 24
address = 0
[hal.channels.calibration]
metres_per_count = 0.0004

[[hal.channels]]
kind = "counter"
name = "enc_rr"
role = "right_wheel"
bits = 24
address = 1
[hal.channels.calibration]
metres_per_count = 0.0004

[[hal.channels]]
kind = "code"
name = "gyro_z"
role = "yaw_rate"
bits = 10
address = 0
[hal.channels.calibration]
scale = 0.01
offset = -5.12

[[hal.channels]]
kind = "code"
name = "acc_x"
role = "accel_x"
bits = 10
address = 1
[hal.channels.calibration]
scale = 0.05
offset = -25.6

[[hal.channels]]
kind = "code"
name = "acc_y"
role = "accel_y"
bits = 10
address = 2
[hal.channels.calibration]
scale = 0.05
offset = -25.6

[vehicle]
wheelbase_m = 0.3
track_m = 0.25

[daq]
rate_hz = 100.0
late_tolerance_ms = 3.0

[mcap]
out_dir = "from-file"
"""


@pytest.fixture
def upp_file(tmp_path: Path) -> Path:
    path = tmp_path / "upp.toml"
    path.write_text(UPP_CONFIG)
    return path


def test_defaults_then_file(upp_file: Path) -> None:
    cfg = load_config(upp_file, environ={})
    assert cfg.daq.late_tolerance_ms == 3.0  # file
    assert cfg.daq.queue_batches == 1000  # default
    assert cfg.prefilter.gyro_order == 2 and cfg.prefilter.accel_order == 4
    assert cfg.prefilter.gyro_cutoff_hz == cfg.prefilter.accel_cutoff_hz == 30.0
    assert cfg.mcap.out_dir == "from-file" and cfg.mcap.compression == "zstd"


def test_precedence_defaults_file_env_cli(upp_file: Path) -> None:
    env = {
        "POSD_MCAP__OUT_DIR": "/var/log/posd",  # plain string
        "POSD_DAQ__LATE_TOLERANCE_MS": "1.5",  # TOML number
        "POSD_DAQ__DURATION_S": "30",
        "POSD_PREFILTER__ENABLED": "false",
        "POSD_HAL__CHANNELS__2__STALE_TIMEOUT_S": "0.05",  # list element by index
        "POSD_FUSION__GATE_PROBABILITY": "0.999",
        "HOME": "/root",  # not ours
        "POSDX": "ignored",
    }
    cfg = load_config(upp_file, environ=env)
    assert cfg.mcap.out_dir == "/var/log/posd"  # env beats file
    assert cfg.daq.late_tolerance_ms == 1.5
    assert cfg.prefilter.enabled is False  # env beats default
    assert cfg.hal.channels[2].stale_timeout_s == 0.05
    assert cfg.fusion["gate_probability"] == 0.999
    cfg = load_config(upp_file, environ=env, cli={"mcap.out_dir": "cli", "daq.duration_s": 2.0})
    assert cfg.mcap.out_dir == "cli" and cfg.daq.duration_s == 2.0  # CLI beats env
    cfg = load_config(upp_file, environ=env, cli={"mcap.out_dir": None})
    assert cfg.mcap.out_dir == "/var/log/posd"  # an absent flag does not override


def test_errors_name_path_value_and_expectation(upp_file: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        UPP_CONFIG.replace("rate_hz = 100.0", 'rate_hz = "fast"').replace(
            "late_tolerance_ms = 3.0", "late_tolerance_ms = 3.0\nlate_toleranse = 1"
        )
    )
    with pytest.raises(ConfigFileError) as err:
        load_config(bad, environ={})
    text = str(err.value)
    assert f"{bad}: daq.rate_hz = 'fast': Input should be a valid number" in text
    assert "daq.late_toleranse = 1: unknown field" in text
    with pytest.raises(
        ConfigFileError,
        match=r"POSD_DAQ__QUEUE_BATCHES \(environment\): "
        r"daq.queue_batches = 3: Input should be greater than or equal to 10",
    ):
        load_config(upp_file, environ={"POSD_DAQ__QUEUE_BATCHES": "3"})
    with pytest.raises(ConfigFileError, match=r"hal.channels\[0\].bits = 99: Input should be"):
        load_config(upp_file, environ={"POSD_HAL__CHANNELS__0__BITS": "99"})
    with pytest.raises(ConfigFileError, match=r"fusion.gate_probability = 2.0: "):
        load_config(upp_file, environ={"POSD_FUSION__GATE_PROBABILITY": "2.0"})
    with pytest.raises(ConfigFileError, match=r"hal.options.io = 'serial'"):
        load_config(upp_file, environ={"POSD_HAL__OPTIONS__IO": "serial"})
    with pytest.raises(ConfigFileError, match="unknown config section 'dqa'"):
        load_config(upp_file, environ={"POSD_DQA__RATE_HZ": "1"})
    with pytest.raises(ConfigFileError, match="must be below the Nyquist rate"):
        load_config(upp_file, environ={"POSD_PREFILTER__ACCEL_CUTOFF_HZ": "60"})


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigFileError, match="no such config file"):
        load_config(tmp_path / "missing.toml", environ={})
    broken = tmp_path / "broken.toml"
    broken.write_text("[hal\nbackend = 1")
    with pytest.raises(ConfigFileError, match="not valid TOML"):
        load_config(broken, environ={})
    nohal = tmp_path / "nohal.toml"
    nohal.write_text("[daq]\nrate_hz = 100\n")
    with pytest.raises(ConfigFileError, match=r"missing \[hal\] table"):
        load_config(nohal, environ={})


def test_effective_config_round_trips_through_toml(upp_file: Path) -> None:
    cfg = load_config(upp_file, environ={})
    doc = effective_document(cfg)
    assert "gate_probability" in doc["fusion"]  # fusion defaults are filled in
    text = to_toml(doc)
    again = tomllib.loads(text)
    assert again == doc
    assert effective_document(PosdConfig.model_validate(again)) == doc


def test_check_config_cli(upp_file: Path, tmp_path: Path, capsys) -> None:
    assert main(["check-config", str(upp_file)]) == 0
    out = capsys.readouterr().out
    assert 'backend = "upp"' in out and "[prefilter]" in out and "gyro_order = 2" in out
    bad = tmp_path / "bad.toml"
    bad.write_text(UPP_CONFIG.replace("bits = 10", "bits = 0", 1))
    assert main(["check-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "posd check-config: error:" in err and "hal.channels[2].bits = 0" in err
    assert "Traceback" not in err


def test_run_refuses_a_bad_config_before_opening_anything(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    out = tmp_path / "logs"
    bad.write_text(UPP_CONFIG.replace("late_tolerance_ms = 3.0", "late_tolerance_ms = -1"))
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", "--config", str(bad), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "daq.late_tolerance_ms = -1: Input should be greater than or equal to 0" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()  # no file, no directory


def test_run_refuses_an_unusable_log_directory(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "run",
            "--duration",
            "1",
            "--out",
            str(blocker / "logs"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert f"mcap.out_dir = '{blocker / 'logs'}': cannot create the log directory" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert blocker.read_text() == "not a directory"


def test_offline_replays_need_lockstep_and_lockstep_needs_no_duration() -> None:
    """An offline run of a recording: in lockstep its end ends the run (no duration
    needed); at the recorded pace the ticks would outrun it (refused, one line)."""
    from services.config import ConfigFileError, load_config

    husky = ROOT / "configs" / "husky-rl-test1.toml"
    lockstep = {"POSD_HAL__OPTIONS__LOCKSTEP": "true", "POSD_DAQ__OFFLINE": "true"}
    config = load_config(husky, environ=lockstep)
    assert config.daq.offline and config.daq.duration_s is None
    with pytest.raises(ConfigFileError, match="recorded pace: the ticks would outrun it"):
        load_config(husky, environ={"POSD_DAQ__OFFLINE": "true", "POSD_DAQ__DURATION_S": "5"})
    virtual = ROOT / "configs" / "virtual.toml"
    with pytest.raises(ConfigFileError, match=r"daq.offline = true needs daq.duration_s"):
        load_config(virtual, environ={"POSD_DAQ__OFFLINE": "true"})


# issue 16 item 4: a POSD_ variable that is not a config path (no '__') used to be
# ignored silently (POSD_MCAP_OUT_DIR=/var/log/posd left out_dir = "logs", exit 0)
@pytest.mark.parametrize(
    ("name", "value", "nearest"),
    [
        ("POSD_MCAP_OUT_DIR", "/var/log/posd", "POSD_MCAP__OUT_DIR"),
        ("POSD_DAQ_RATE_HZ", "50", "POSD_DAQ__RATE_HZ"),
        ("POSD_BOGUS", "1", None),
        ("POSD_DAQ", "1", "POSD_DAQ__"),
        ("POSD_FUSION", "{a=1}", "POSD_FUSION__"),
        ("posd_mcap_out_dir", "x", "POSD_MCAP__OUT_DIR"),  # names are case-insensitive
        ("POSD_DQA__RATE_HZ", "1", "POSD_DAQ__RATE_HZ"),  # unknown section
        ("POSD_TEST_STALL", "1:1", "POSD_TEST_STALL_HAL_READ"),
    ],
)
def test_unknown_posd_variable_is_an_error_naming_the_nearest(
    upp_file: Path, name: str, value: str, nearest: str | None
) -> None:
    with pytest.raises(ConfigFileError) as err:
        load_config(upp_file, environ={name: value})
    [line] = str(err.value).splitlines()
    assert line.startswith(f"{name} (environment): "), line
    suggestion = line.rsplit("nearest valid: ", 1)[1].split()[0]
    assert suggestion.startswith("POSD_") and suggestion != name.upper(), line
    if nearest is not None:
        assert suggestion.startswith(nearest), line


def test_valid_posd_variables_still_work(upp_file: Path) -> None:
    """What the unit, the tests and the process set stays valid: config paths (with the
    backend's free-form options), and the variables meant for the process."""
    from services.config import PROCESS_VARIABLES
    from services.daemon import TEST_STALL_ENV

    assert TEST_STALL_ENV in PROCESS_VARIABLES
    cfg = load_config(
        upp_file,
        environ={
            "POSD_MCAP__OUT_DIR": "/var/log/posd",  # the systemd unit's
            "POSD_HAL__OPTIONS__LATCH_TIMEOUT_S": "0.01",  # a backend option
            "POSD_TEST_STALL_HAL_READ": "200:2.5",  # the daemon's test hook
            "POSDX": "not ours",
        },
    )
    assert cfg.mcap.out_dir == "/var/log/posd"
    assert cfg.hal.options["latch_timeout_s"] == 0.01
    husky = ROOT / "configs" / "husky-rl-test1.toml"
    load_config(husky, environ={"POSD_HAL__OPTIONS__LOCKSTEP": "true"})


def test_unknown_posd_variable_refused_by_run_and_check_config(tmp_path: Path) -> None:
    """One line, exit 2, in both commands, before anything is opened."""
    out = tmp_path / "logs"
    env = {k: v for k, v in os.environ.items() if not k.startswith("POSD_")}
    env["POSD_MCAP_OUT_DIR"] = str(out)
    for args in (
        ["run", "--duration", "1", "--offline", "--out", str(out)],
        ["check-config", str(ROOT / "configs" / "virtual.toml")],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
            env=env,
        )
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert proc.stderr.strip().splitlines() == [
            f"posd {args[0]}: error: POSD_MCAP_OUT_DIR (environment): unknown variable, "
            "nearest valid: POSD_MCAP__OUT_DIR (config variables are "
            "POSD_<SECTION>__<FIELD>[__<SUBFIELD>...], '__' between the parts)"
        ], proc.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    ("variable", "value", "expected"),
    [
        (
            "POSD_FUSION__GYRO_BAIS_RW",
            "1e-5",
            "fusion.gyro_bais_rw = 1e-05: unknown field; did you mean fusion.gyro_bias_rw?",
        ),
        ("POSD_FUSION__GYRO_BIAS_RW", "-1", "fusion.gyro_bias_rw = -1: Input should be greater"),
        ("POSD_HAL__OPTIONS__SED", "1", "hal.options.sed = 1: unknown field; did you mean seed?"),
    ],
)
def test_plugin_fields_set_from_the_environment_name_the_variable(
    variable: str, value: str, expected: str
) -> None:
    """[fusion] and [hal.options] are validated by their own packages; a bad value there
    that an environment variable set is that variable's, not the file's."""
    with pytest.raises(ConfigFileError) as info:
        load_config(ROOT / "configs" / "virtual.toml", environ={variable: value})
    line = str(info.value).splitlines()[-1]
    assert line.startswith(f"{variable} (environment): {expected}"), line
