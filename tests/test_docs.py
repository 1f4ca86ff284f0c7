"""The RT-PC setup text and the shipped files agree (issue 10: the README said isolcpus=1 with
CPUAffinity=0 while the unit said CPUAffinity=0 1, and "start from hil/rig-sim.yaml" did not
give a CAN rig the gate accepts)."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

from bilateral import cli, config

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
UNIT = (ROOT / "hil" / "bilateral.service").read_text()


def _unit_value(key: str) -> str:
    joined = UNIT.replace("\\\n", " ")   # systemd's line continuations
    values = re.findall(rf"^{key}=(.*)$", joined, re.M)
    assert len(values) == 1, f"{key} set {len(values)} times in the unit"
    return values[0]


def test_the_unit_keeps_the_service_off_the_cpu_the_readme_isolates():
    isolated = {int(c) for c in re.search(r"isolcpus=([\d,]+)", README).group(1).split(",")}
    affinity = {int(c) for c in _unit_value("CPUAffinity").split()}
    assert affinity and not affinity & isolated, (affinity, isolated)
    readme_cpu = int(re.search(r"Set `rt\.cpu: (\d+)`", README).group(1))
    assert readme_cpu in isolated
    assert f"CPUAffinity={' '.join(map(str, sorted(affinity)))}" in README


def test_the_units_command_line_parses():
    argv = shlex.split(_unit_value("ExecStart"))
    assert Path(argv[0]).name == "bilateral"
    args = cli.build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.duration == 0 and "{time}" in args.out


def test_the_rig_config_the_readme_names_is_a_can_rig_the_gate_accepts(tmp_path):
    m = re.search(r"start from `(hil/[\w.-]+\.yaml)`[^`]*`can: \{interface: (\w+), channel: "
                  r"(\w+)\}`", README)
    assert m, "the README's install step must name the rig config to start from"
    path, interface, channel = m.groups()
    cfg = config.load(str(ROOT / path), [f"can.interface={interface}", f"can.channel={channel}"])
    assert cfg.driver == "can"
    # analyze never opens a bus, so this is safe on any machine
    r = subprocess.run([sys.executable, "-m", "bilateral.cli", "analyze", str(ROOT / path),
                        "--set", f"can.interface={interface}", "--set", f"can.channel={channel}",
                        "--no-validate"], capture_output=True, text=True, cwd=tmp_path,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verdict: STABLE" in r.stdout


def test_rig_sim_does_not_claim_to_be_the_can_rig():
    text = (ROOT / "hil" / "rig-sim.yaml").read_text()
    assert config.load(str(ROOT / "hil" / "rig-sim.yaml")).driver == "sim"
    assert "arrives with the bus driver" not in text and "rig.yaml" in text
