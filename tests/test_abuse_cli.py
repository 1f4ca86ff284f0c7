"""Smaller defects of issue 10 found on the command line: each reproduced as it was found."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from bilateral.trace import read_trace

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, cwd, timeout=300):
    return subprocess.run([sys.executable, "-m", "bilateral.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd)


def test_allow_unstable_never_silently_lets_go_at_the_start(tmp_path):
    """`simulate --allow-unstable` set operator.release = 0 on a config whose force profile
    never changes: the operator let go before the run began, and only stderr said so."""
    r = _cli("simulate", str(ROOT / "hil" / "rig-sim.yaml"), "--set", "period=0.008",
             "--set", "duration=4", "--allow-unstable", "-q", "--out", "u.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    note = [x for x in r.stdout.splitlines() if x.strip().startswith("operator")]
    assert len(note) == 1 and "lets go at t = 2 s" in note[0], r.stdout
    t = read_trace(tmp_path / "u.mcap")
    events = [e for e in t.events if "lets go" in e["message"]]
    assert len(events) == 1 and "t = 2 s" in events[0]["message"]
    assert yaml.safe_load(t.config_yaml)["operator"]["release"] == 2.0
