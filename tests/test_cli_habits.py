"""The command line's habits (issue 15 item 4): a mistyped command or config key names the
nearest right one, a bad flag gets its own subcommand's usage, and the command completes
in the shell (argcomplete)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.daemon_helpers import POSD, ROOT, posd_env, run_posd


def test_a_mistyped_command_names_the_nearest() -> None:
    proc = run_posd("rn")
    assert proc.returncode == 2
    assert "unknown command 'rn' (did you mean 'run'?)" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_bad_flag_gets_the_subcommands_own_usage() -> None:
    proc = run_posd("run", "--duraton", "5")
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert lines[0].startswith("usage: posd run ")
    assert lines[-1] == "posd run: error: unrecognized arguments: --duraton 5"


def test_a_misspelt_config_key_names_the_nearest(tmp_path: Path) -> None:
    config = tmp_path / "c.toml"
    text = (ROOT / "configs" / "virtual.toml").read_text()
    config.write_text(text.replace("stale_after_ms =", "stale_afer_ms =", 1))
    proc = run_posd("check-config", str(config))
    assert proc.returncode == 2
    assert "daq.stale_afer_ms = 100.0: unknown field; did you mean daq.stale_after_ms?" in (
        proc.stderr
    )


def test_the_command_completes_in_the_shell(tmp_path: Path) -> None:
    """argcomplete's protocol, as bash's completion function drives it: the candidates
    for ``posd ru`` and ``posd run --du`` are written to file descriptor 8."""
    posd = Path(sys.executable).parent / "posd"
    assert posd.is_file(), "the posd console script is installed beside the interpreter"
    for line, expected in (("posd ru", "run"), ("posd run --du", "--duration")):
        out = tmp_path / "candidates"
        env = posd_env(
            _ARGCOMPLETE="1", COMP_LINE=line, COMP_POINT=str(len(line)), _ARGCOMPLETE_IFS="\n"
        )
        subprocess.run(
            ["bash", "-c", f'"{posd}" 8>"{out}" 9>/dev/null'],
            env=env,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=60,
            check=False,
        )
        candidates = [c.strip() for c in out.read_text().split("\n")]
        assert expected in candidates, (line, candidates)


def test_a_reader_that_goes_away_is_no_traceback() -> None:
    """``posd check-config FILE | head -1`` where head has already gone: stdout is a pipe
    whose read end is closed before posd writes (EPIPE on its first write)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run(
            [*POSD, "check-config", str(ROOT / "configs" / "virtual.toml")],
            stdout=write_end,
            stderr=subprocess.PIPE,
            env=posd_env(),
            cwd=ROOT,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)
    err = done.stderr.decode()
    assert done.returncode == 141 and "Traceback" not in err, err
