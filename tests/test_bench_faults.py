"""``python -m bench.faults`` (issue 16's fault-and-input suite): its JSON shape, its
verdicts on known cases, and zero failures on the quick categories. The full run (every
category, 30 random configs, 5 kills) is the benchmark's; here the categories that take
seconds, with issue 16 item 2's six config values among them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench import faults
from tests.daemon_helpers import ROOT, posd_env


@pytest.mark.slow
def test_quick_categories_are_all_zero(tmp_path: Path) -> None:
    out = tmp_path / "faults.json"
    done = subprocess.run(
        [sys.executable, "-m", "bench.faults", "--json", str(out), "--configs", "2",
         "--only", "config_values", "environment", "umask", "output_paths"],
        cwd=ROOT, env=posd_env(), capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    report = json.loads(out.read_text())
    assert done.returncode == 0, done.stdout + done.stderr
    assert set(report) == {"seed", "categories", "wall_s", "all_zero"} and report["all_zero"]
    cats = report["categories"]
    assert list(cats) == ["config_values", "environment", "umask", "output_paths"]
    for name, cat in cats.items():
        assert cat["tried"] == len(cat["cases"]) == sum(cat[o] for o in faults.OUTCOMES), name
        assert cat["tried"] >= 1 and cat["ok"] == cat["tried"], cat["cases"]
    configs = [c["case"] for c in cats["config_values"]["cases"]]
    assert len(configs) == len(faults.ISSUE_CASES) + 2
    assert configs[0] == "virtual.toml: prefilter.gyro_cutoff_hz = 1e-320"
    assert "POSD_MCAP_OUT_DIR=/var/log/posd" in [c["case"] for c in cats["environment"]["cases"]]
    assert "all zero" in done.stdout and "crashed" in done.stdout  # the table's header


def test_the_verdicts() -> None:
    ok = faults.Ran(0, "", "")
    refused = faults.Ran(2, "", "posd run: error: x.toml: daq.rate_hz = 0: too small\n")
    assert faults._judge_command("c", ok) is None
    assert faults._judge_command("c", refused) is None  # refused in one line per problem
    hung = faults._judge_command("c", faults.Ran(None, "", ""))
    assert hung is not None and hung["outcome"] == "hung"
    traceback = faults.Ran(1, "", "Traceback (most recent call last):\n  ...\nKeyError: 'x'\n")
    crashed = faults._judge_command("c", traceback)
    assert crashed is not None and crashed["outcome"] == "crashed"
    assert crashed["detail"] == "KeyError: 'x'"
    chatty = faults._judge_command("c", faults.Ran(2, "", "something went wrong\n"))
    assert chatty is not None and chatty["outcome"] == "wrong_output"
    assert faults._judge_command("c", faults.Ran(1, "", "")) is not None  # not 0 or 2


def test_config_leaves_and_paths() -> None:
    doc = {"a": {"b": 1, "c": [{"d": 2.5, "e": True}], "f": "x"}}
    assert list(faults._leaves(doc)) == [("a", "b"), ("a", "c", 0, "d")]  # no bools, strings
    faults._set(doc, ("a", "c", 0, "d"), 7)
    assert doc["a"]["c"][0]["d"] == 7  # type: ignore[index]
    assert faults._dotted(("hal", "channels", 2, "options", "v_ref")) == (
        "hal.channels[2].options.v_ref"
    )


def test_bad_arguments_are_one_line(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "bench.faults", "--json", str(tmp_path / "no" / "x.json")],
        cwd=ROOT, env=posd_env(), capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 2 and "no such directory" in done.stderr
    assert "Traceback" not in done.stderr
