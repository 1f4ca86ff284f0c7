"""The documentation and the tree agree.

- The RT-PC setup text and the shipped files agree (issue 10: the text said isolcpus=1 with
  CPUAffinity=0 while the unit said CPUAffinity=0 1, and "start from hil/rig-sim.yaml" did not
  give a CAN rig the gate accepts).
- The README is the front door (issue 11): it opens with the two commands and stays short.
- Every shell block marked ``runnable`` in README.md and docs/*.md runs (issue 11), so the
  examples cannot go stale.  Conventions, in a fence opened with ```sh runnable:
  - a line starting with ``$ `` is a command and the lines after it, up to the next ``$ ``,
    are what it prints: each must appear in its output, in order, with runs of whitespace
    counted as one space and ``...`` standing for anything;
  - in a block without ``$ ``, every line that is neither blank nor a comment is a command;
  - a command exits 0 unless its own line says ``# exit N``;
  - the commands of one block run in order in one fresh temp dir, each with a 120 s timeout.
  Mark only what takes seconds, touches no bus and needs no root.
- Every relative link and anchor in them resolves, the repo paths they name exist, and the wire
  table in docs/can.md is what ``python -m bilateral.bus.can.protocol`` prints.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import PY

from bilateral import cli, config

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
RT_DOC = (ROOT / "docs" / "real-time.md").read_text()   # the RT PC setup
UNIT = (ROOT / "hil" / "bilateral.service").read_text()

FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")


def _unit_value(key: str) -> str:
    joined = UNIT.replace("\\\n", " ")   # systemd's line continuations
    values = re.findall(rf"^{key}=(.*)$", joined, re.M)
    assert len(values) == 1, f"{key} set {len(values)} times in the unit"
    return values[0]


def test_the_unit_keeps_the_service_off_the_cpu_the_setup_text_isolates():
    isolated = {int(c) for c in re.search(r"isolcpus=([\d,]+)", RT_DOC).group(1).split(",")}
    affinity = {int(c) for c in _unit_value("CPUAffinity").split()}
    assert affinity and not affinity & isolated, (affinity, isolated)
    doc_cpu = int(re.search(r"Set `rt\.cpu: (\d+)`", RT_DOC).group(1))
    assert doc_cpu in isolated
    assert f"CPUAffinity={' '.join(map(str, sorted(affinity)))}" in RT_DOC


def test_the_units_command_line_parses():
    argv = shlex.split(_unit_value("ExecStart"))
    assert Path(argv[0]).name == "bilateral"
    args = cli.build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.duration == 0 and "{time}" in args.out


def test_the_rig_config_the_setup_text_names_is_a_can_rig_the_gate_accepts(tmp_path):
    m = re.search(r"start from `(hil/[\w.-]+\.yaml)`[^`]*`can: \{interface: (\w+), channel: "
                  r"(\w+)\}`", RT_DOC)
    assert m, "the RT PC setup's install step must name the rig config to start from"
    path, interface, channel = m.groups()
    cfg = config.load(str(ROOT / path), [f"can.interface={interface}", f"can.channel={channel}"])
    assert cfg.driver == "can"
    # analyze never opens a bus, so this is safe on any machine
    r = subprocess.run([*PY, "analyze", str(ROOT / path),
                        "--set", f"can.interface={interface}", "--set", f"can.channel={channel}",
                        "--no-validate"], capture_output=True, text=True, cwd=tmp_path,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verdict: STABLE" in r.stdout


def test_rig_sim_does_not_claim_to_be_the_can_rig():
    text = (ROOT / "hil" / "rig-sim.yaml").read_text()
    assert config.load(str(ROOT / "hil" / "rig-sim.yaml")).driver == "sim"
    assert "arrives with the bus driver" not in text and "rig.yaml" in text


# --- the README as the front door -------------------------------------------------------------

def test_the_readme_opens_with_the_two_commands_and_stays_short():
    opening = ("# bilateral\n\n```sh\npip install . && bilateral run\n```\n\n"
               "```sh\npip install '.[test]' && python -m pytest\n```\n")
    assert README.startswith(opening)
    n = README.count("\n")
    assert n <= 150, f"README.md has {n} lines; move detail into docs/"
    assert "## Safety: the promises and the tests behind them" in README


# --- fenced blocks ----------------------------------------------------------------------------

def _fences(text: str):
    """(info string, dedented body lines, 1-based line of the opening fence) of each block."""
    lines = text.split("\n")
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, info = m["indent"], m["fence"], m["info"].strip()
        start, body = i + 1, []
        i += 1
        while i < len(lines):
            close = FENCE.match(lines[i])
            if (close and close["fence"][0] == fence[0] and len(close["fence"]) >= len(fence)
                    and not close["info"].strip()):
                break
            line = lines[i]
            body.append(line[len(indent):] if line.startswith(indent) else line.lstrip())
            i += 1
        else:
            raise AssertionError(f"line {start}: a fence that is never closed")
        yield info, body, start
        i += 1


def _without_fences(text: str) -> str:
    """The text with fenced blocks blanked, line numbers kept."""
    lines = text.split("\n")
    for _, body, start in _fences(text):
        for j in range(start - 1, start + len(body) + 1):
            lines[j] = ""
    return "\n".join(lines)


def _without_code(text: str) -> str:
    """The text with fenced blocks blanked and inline code removed."""
    return re.sub(r"`[^`\n]*`", "", _without_fences(text))


def _runnable_blocks():
    for path in DOC_FILES:
        for info, body, start in _fences(path.read_text()):
            if "runnable" in info.split():
                yield pytest.param(body, id=f"{path.relative_to(ROOT)}:{start}")


def _commands(body: list[str]) -> list[tuple[str, list[str]]]:
    """(command, expected output lines) in order; backslash continuations joined."""
    joined: list[str] = []
    for line in body:
        if joined and joined[-1].endswith("\\"):
            joined[-1] = joined[-1][:-1] + " " + line.strip()
        else:
            joined.append(line)
    if any(line.startswith("$ ") for line in joined):
        out: list[tuple[str, list[str]]] = []
        for line in joined:
            if line.startswith("$ "):
                out.append((line[2:], []))
            elif line.strip():
                assert out, f"output before the first command: {line!r}"
                out[-1][1].append(line)
        return out
    return [(line, []) for line in joined if line.strip() and not line.lstrip().startswith("#")]


def _expected_exit(command: str) -> int:
    m = re.search(r"#\s*exit\s+(\d+)", command)
    return int(m.group(1)) if m else 0


def _squash(s: str) -> str:
    return " ".join(s.split())


def _assert_prints(command: str, output: str, expected: list[str]) -> None:
    text, pos = _squash(output), 0
    for line in expected:
        for fragment in (_squash(f) for f in line.split("...")):
            if not fragment:
                continue
            found = text.find(fragment, pos)
            assert found >= 0, (f"`{command}` no longer prints (in this order):\n  {fragment}\n"
                                f"it printed:\n{output}")
            pos = found + len(fragment)


RUNNABLE = list(_runnable_blocks())


def test_there_are_runnable_examples_in_the_readme_and_in_docs():
    ids = [p.id for p in RUNNABLE]
    assert any(i.startswith("README.md:") for i in ids), ids
    assert any(i.startswith("docs/") for i in ids), ids


@pytest.mark.parametrize("body", RUNNABLE)
@pytest.mark.slow
def test_runnable_example(body, tmp_path):
    env = dict(os.environ)
    # `bilateral` and `python` are this interpreter's, whether or not its venv is activated
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env.pop("BILATERAL_SOCKET", None)
    commands = _commands(body)
    assert commands, "a runnable block with no command"
    for command, expected in commands:
        r = subprocess.run(command, shell=True, cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=120, stdin=subprocess.DEVNULL)
        want = _expected_exit(command)
        assert r.returncode == want, (f"`{command}` exited {r.returncode}, the docs say {want}"
                                      f"\n{r.stdout}{r.stderr}")
        _assert_prints(command, r.stdout + r.stderr, expected)


def test_the_runnable_conventions_are_applied():
    """The parser itself: a prompt block pairs output with its command, and a comment names
    the exit code."""
    cmds = _commands(["$ true   # exit 2", "one", "...", "$ b \\", "  --x", "two"])
    assert cmds == [("true   # exit 2", ["one", "..."]), ("b  --x", ["two"])]
    assert _expected_exit(cmds[0][0]) == 2 and _expected_exit(cmds[1][0]) == 0
    assert _commands(["# a comment", "a", "", "b  # exit 1"]) == [("a", []), ("b  # exit 1", [])]
    _assert_prints("x", "alpha  beta\ngamma", ["alpha beta", "ga...ma"])
    with pytest.raises(AssertionError):
        _assert_prints("x", "alpha beta", ["beta", "alpha"])   # order counts


# --- links, anchors, paths --------------------------------------------------------------------

def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _without_fences(path.read_text()).split("\n"):
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        base = _slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def test_every_relative_link_and_anchor_resolves():
    bad = []
    links = 0
    for path in DOC_FILES:
        for target in re.findall(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)",
                                 _without_code(path.read_text())):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):   # http:, https:, mailto:
                continue
            links += 1
            file_part, _, anchor = target.partition("#")
            dest = (path.parent / file_part).resolve() if file_part else path
            where = f"{path.relative_to(ROOT)}: ({target})"
            if not dest.exists():
                bad.append(f"{where}: no such file")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                bad.append(f"{where}: no heading with anchor #{anchor} in "
                           f"{dest.relative_to(ROOT)}")
            elif anchor and dest.suffix != ".md":
                bad.append(f"{where}: an anchor into a file that is not markdown")
    assert links >= 10, f"only {links} relative links found: is the parser broken?"
    assert not bad, "\n".join(bad)


def test_the_link_checker_catches_a_broken_anchor():
    heading = "Inspecting a trace: `bilateral inspect`"
    assert _slug(heading) == "inspecting-a-trace-bilateral-inspect"
    assert _slug("Real-time rules for `rt_ext/`") == "real-time-rules-for-rt_ext"
    assert "inspecting-a-trace-bilateral-inspect" in _anchors(ROOT / "docs" / "traces.md")
    assert "inspecting-a-trace-bilateral-inspect" not in _anchors(ROOT / "README.md")


def test_every_repo_path_the_docs_name_exists():
    missing = set()
    for path in DOC_FILES:
        for p in re.findall(r"(?<![\w/.])((?:rt_ext|src|tests|bench|hil|docs)/[\w./-]*\w\.\w+)",
                            path.read_text()):
            if not (ROOT / p).exists():
                missing.add(f"{path.relative_to(ROOT)}: {p}")
    assert not missing, "\n".join(sorted(missing))


def test_the_wire_table_is_what_the_protocol_module_prints():
    r = subprocess.run([sys.executable, "-m", "bilateral.bus.can.protocol"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    table = r.stdout.strip("\n")
    assert table.startswith("| frame |"), table[:200]
    lines = (ROOT / "docs" / "can.md").read_text().split("\n")
    first = table.split("\n")[0]
    assert lines.count(first) == 1, "docs/can.md must hold the wire table exactly once"
    i = lines.index(first)
    doc_table = "\n".join(lines[i:i + table.count("\n") + 1])
    assert doc_table == table, "docs/can.md's wire table differs from " \
                               "`python -m bilateral.bus.can.protocol`; paste its output"
    assert not lines[i + table.count("\n") + 1].startswith("|"), "extra rows after the table"
