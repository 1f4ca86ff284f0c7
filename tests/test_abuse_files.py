"""Nothing lost, nothing overwritten (issue 10, item 6).

Every case runs the real command line in a subprocess and then looks at the directory: the
bytes of every file that was there before, what is new, and whether a trace that is left
reads back (with mcap's own reader, through `bilateral inspect --check`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_runner import PY, one_line, run_cli
from mcap.reader import make_reader


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()}


def _messages(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(topics=["/master"]))


@pytest.mark.realtime
def test_refused_run_leaves_an_existing_trace_as_it_was(tmp_path):
    """A refused `run` once replaced a 1.66 MB trace with a 9 881-byte one."""
    old = b"an existing trace the user wants to keep"
    (tmp_path / "t.mcap").write_bytes(old)
    before = _snapshot(tmp_path)
    r = run_cli("run", "paper-experiment", "--set", "period=0.008", "--out", "t.mcap",
             "--socket", str(tmp_path / "s.sock"), "-q", cwd=tmp_path)
    assert r.returncode == 3
    assert "refused" in one_line(r.stderr)
    assert _snapshot(tmp_path) == before


@pytest.mark.realtime
@pytest.mark.slow
def test_a_run_that_faults_keeps_its_trace_beside_an_existing_one(tmp_path):
    """A failed run never replaces a file: its trace goes beside it, complete."""
    old = b"an older, good trace"
    (tmp_path / "t.mcap").write_bytes(old)
    r = run_cli("run", "paper-experiment", "--set", "limits.position=0.05", "--duration", "3",
             "--out", "t.mcap", "--socket", str(tmp_path / "s.sock"), "-q", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert (tmp_path / "t.mcap").read_bytes() == old
    new = [p for p in tmp_path.iterdir() if p.name.startswith("t.") and p.name != "t.mcap"]
    assert len(new) == 1 and new[0].suffix == ".mcap", sorted(os.listdir(tmp_path))
    assert f"trace     {new[0].name}" in r.stdout
    c = run_cli("inspect", str(new[0]), "--check", "--json", cwd=tmp_path)
    assert c.returncode == 0, c.stdout + c.stderr
    doc = json.loads(c.stdout)
    assert doc["faults"] and "position" in doc["faults"][0]["names"]


@pytest.mark.slow
def test_a_run_that_succeeds_replaces_its_older_trace(tmp_path):
    (tmp_path / "t.mcap").write_bytes(b"old")
    r = run_cli("simulate", "paper-simulation", "--periods", "500", "--out", "t.mcap", "-q",
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["t.mcap"]
    assert _messages(tmp_path / "t.mcap") == 500


@pytest.mark.slow
def test_two_simulations_into_one_file_never_damage_it(tmp_path):
    """Two `simulate` runs in one directory once wrote one file at once: both exit 0, and
    100 of 217 chunks were bad.  Now the second is refused while the first writes."""
    args = [*PY, "simulate", "paper-experiment", "-q",
            "--out", "t.mcap"]
    procs = [subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(300), *p.communicate()) for p in procs]
    codes = sorted(rc for rc, _, _ in results)
    assert codes in ([0, 0], [0, 4]), results
    for rc, _, err in results:
        if rc == 4:
            assert "another bilateral run is writing" in one_line(err)
    assert sorted(os.listdir(tmp_path)) == ["t.mcap"]
    c = run_cli("inspect", "t.mcap", "--check", cwd=tmp_path)
    assert c.returncode == 0, c.stdout
    assert _messages(tmp_path / "t.mcap") == 10000


@pytest.mark.realtime
@pytest.mark.slow
def test_sigkill_leaves_a_staging_file_that_inspect_reads_and_recover_repairs(tmp_path):
    proc = subprocess.Popen([*PY, "run", "paper-experiment",
                             "--duration", "0", "--out", "k.mcap", "--socket",
                             str(tmp_path / "s.sock"), "-q"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        staging = tmp_path / "k.mcap.partial"
        end = time.monotonic() + 60
        while time.monotonic() < end and (not staging.exists() or staging.stat().st_size < 50_000):
            time.sleep(0.1)
        time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    assert staging.exists() and not (tmp_path / "k.mcap").exists()
    r = run_cli("inspect", "k.mcap.partial", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["run"]["periods"] > 100
    rec = run_cli("inspect", "k.mcap.partial", "--recover", "fixed.mcap", cwd=tmp_path)
    assert rec.returncode in (0, 1), rec.stderr
    assert run_cli("inspect", "fixed.mcap", "--check", cwd=tmp_path).returncode == 0
    # the next run keeps the crashed run's staging file, moved aside, and says so
    again = run_cli("simulate", "paper-experiment", "--periods", "100", "--out", "k.mcap", "-q",
                 cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("k.mcap.") and
            p.name.endswith(".partial")]
    assert len(kept) == 1 and "kept" in again.stderr
    again_doc = json.loads(run_cli("inspect", kept[0].name, "--json", cwd=tmp_path).stdout)
    assert again_doc["run"]["periods"] == doc["run"]["periods"]


# ---- a full disk -----------------------------------------------------------------------------

@pytest.fixture
def full_disk(tmp_path):
    """A directory on a 256 KiB tmpfs: a trace of any length fills it."""
    d = tmp_path / "small"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs to fill (needs root): {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.mark.slow
def test_simulate_on_a_full_disk_says_so_inone_line(full_disk):
    r = run_cli("simulate", "paper-experiment", "-q", cwd=full_disk)
    assert r.returncode == 1
    line = one_line(r.stderr)
    assert "No space left on device" in line and "paper-experiment.mcap" in line
    left = sorted(os.listdir(full_disk))
    # what was recorded is kept, readable up to its last complete chunk, never an empty file
    assert left in ([], ["paper-experiment.mcap"]), left
    if left:
        assert "partial trace is" in line
        assert run_cli("inspect", left[0], "--json", cwd=full_disk).returncode == 0


@pytest.mark.realtime
@pytest.mark.slow
def test_run_on_a_full_disk_stops_safely_inone_line(full_disk):
    r = run_cli("run", "paper-experiment", "--duration", "20", "-q", "--socket",
             str(full_disk.parent / "s.sock"), cwd=full_disk)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    # the start-up report is on stderr too; the failure is one line of its own at the end
    lines = [x for x in r.stderr.splitlines() if "No space left on device" in x]
    assert lines[-1].endswith("stopped safely (zero command); the partial trace is "
                              "paper-experiment.mcap"), lines
    # the loop was stopped well before its 20 s: the full disk ended the run
    assert "periods of 3 ms" in r.stdout
    periods = int(r.stdout.split(" periods of")[0].split()[-1])
    assert periods < 20 / 0.003 / 2


@pytest.mark.slow
def test_inspect_csv_on_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, full_disk):
    assert run_cli("simulate", "paper-experiment", "-q", "--out", "t.mcap",
                cwd=tmp_path).returncode == 0
    r = run_cli("inspect", str(tmp_path / "t.mcap"), "--csv", str(full_disk / "t.csv"),
             cwd=tmp_path)
    assert r.returncode == 1
    line = one_line(r.stderr)
    assert "No space left on device" in line and str(full_disk / "t.csv") in line
    assert os.listdir(full_disk) == []


@pytest.mark.parametrize("kind", ["fifo", "chardev", "symlink"])
@pytest.mark.slow
def test_outputs_never_replace_what_is_not_a_regular_file(tmp_path, kind):
    """`--out` (and inspect's outputs) replaced whatever was at the target: as root,
    `--out /dev/null` turned the device node into a 720 KB file."""
    target = tmp_path / "t.mcap"
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "chardev":
        try:
            os.mknod(target, 0o666 | __import__("stat").S_IFCHR, os.makedev(1, 3))
        except PermissionError:
            pytest.skip("mknod needs root")
    else:
        (tmp_path / "precious.txt").write_text("keep me")
        target.symlink_to("precious.txt")
    before = os.lstat(target)
    r = run_cli("simulate", "paper-simulation", "--periods", "100", "--out", str(target), "-q",
             cwd=tmp_path)
    assert r.returncode == 2
    assert "not a regular file" in one_line(r.stderr)
    after = os.lstat(target)
    assert (after.st_mode, after.st_ino) == (before.st_mode, before.st_ino)
    assert sorted(os.listdir(tmp_path)) in (["t.mcap"], ["precious.txt", "t.mcap"])
    ok = run_cli("simulate", "paper-simulation", "--periods", "100", "--out", "ok.mcap", "-q",
              cwd=tmp_path)
    assert ok.returncode == 0
    c = run_cli("inspect", "ok.mcap", "--csv", str(target), cwd=tmp_path)
    assert c.returncode == 2 and "not a regular file" in one_line(c.stderr)
    assert os.lstat(target).st_ino == before.st_ino


def test_inspect_of_a_fifo_is_refused_not_blocked_on(tmp_path):
    os.mkfifo(tmp_path / "f.mcap")
    r = run_cli("inspect", "f.mcap", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "is a FIFO" in one_line(r.stderr)


@pytest.mark.slow
def test_a_simulation_that_ends_in_fault_fails_and_keeps_the_older_trace(tmp_path):
    """`simulate` that ended in fault exited 0, printed no fault and replaced --out."""
    (tmp_path / "keep.mcap").write_bytes(b"older")
    r = run_cli("simulate", "paper-simulation", "--set", "limits.position=0.001", "--out",
             "keep.mcap", "-q", cwd=tmp_path)
    assert r.returncode == 1
    assert "ended in fault (position limit)" in one_line(r.stderr)
    assert (tmp_path / "keep.mcap").read_bytes() == b"older"
    fault = [x for x in r.stdout.splitlines() if x.strip().startswith("fault ")]
    assert len(fault) == 1 and "position limit; not cleared" in fault[0]
    beside = [p for p in tmp_path.iterdir() if p.name != "keep.mcap"]
    assert len(beside) == 1 and f"trace     {beside[0].name}" in r.stdout
