"""``--write-config``: the identified plant into a config file.

An existing file keeps every byte but the plant values of the identified side: the values'
spans are found with pyyaml's composer (its nodes carry their marks) and replaced in the text,
so comments, order and layout stay.  The result is loaded again and must give the identified
plant, and only then is it written: staged beside the file, synced, and renamed over it
(trace/staging.py), so a failure leaves the file as it was.  A file that does not exist yet
gets the whole config.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import yaml

from ..config import Config
from ..config.loading import MAX_BYTES
from ..errors import BadInput


def _mapping_value(node, key: str):
    if not isinstance(node, yaml.MappingNode):
        return None
    for k, v in node.value:
        if isinstance(k, yaml.ScalarNode) and k.value == key:
            return v
    return None


def edit_text(text: str, side: str, values: dict[str, float], label: str) -> str:
    """text with plant.<side>'s model values replaced: its gain and time_constant if it
    gives them, else its mass and damping (from ``values``, which holds all four)."""
    try:
        events = list(yaml.parse(text, Loader=yaml.SafeLoader))
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as e:
        raise BadInput(f"{label}: not YAML: {str(e).splitlines()[0]}") from None
    if any(isinstance(e, yaml.AliasEvent) for e in events):
        raise BadInput(f"{label}: uses YAML aliases; --write-config edits only files without "
                       "them (an alias may share the plant with other keys)")
    node = _mapping_value(_mapping_value(root, "plant"), side)
    if node is None or not isinstance(node, yaml.MappingNode):
        raise BadInput(f"{label}: has no plant.{side} mapping to edit")
    keys = ("gain", "time_constant") if _mapping_value(node, "gain") is not None else (
        "mass", "damping")
    spans = []
    for key in keys:
        v = _mapping_value(node, key)
        if not isinstance(v, yaml.ScalarNode):
            raise BadInput(f"{label}: plant.{side}.{key} is not a plain value to replace")
        spans.append((v.start_mark.index, v.end_mark.index, f"{values[key]:.6g}"))
    for start, end, new in sorted(spans, reverse=True):
        text = text[:start] + new + text[end:]
    return text


def write_plant(path, cfg_identified: Config, side: str) -> str:
    """Write the identified plant to path; what was done, for the report."""
    from .. import config as config_mod
    from ..trace.staging import StagedOutput

    path = Path(path)
    p = cfg_identified.plant.master if side == "master" else cfg_identified.plant.slave
    values = {"gain": 1.0 / p.damping, "time_constant": p.mass / p.damping,
              "mass": p.mass, "damping": p.damping}
    if path.exists():
        if path.stat().st_size > MAX_BYTES:
            raise BadInput(f"{path}: larger than {MAX_BYTES // 1024} KiB")
        try:
            # bytes, not read_text: a CRLF file keeps its line ends
            old = path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as e:
            raise BadInput(f"{path}: not UTF-8 text (byte {e.start}); left as it was") from None
        new = edit_text(old, side, values, str(path))
        done = f"plant.{side} in {path} (the rest of the file as it was)"
    else:
        new = cfg_identified.to_yaml()
        old = None
        done = f"{path}, the whole config with the identified plant.{side}"
    check = config_mod.load_text(new, str(path))
    got = check.plant.master if side == "master" else check.plant.slave
    if not (math.isclose(got.mass, p.mass, rel_tol=1e-5)
            and math.isclose(got.damping, p.damping, rel_tol=1e-5)):
        raise BadInput(f"{path}: the edited file does not give the identified plant.{side} "
                       f"(mass {got.mass:g}, damping {got.damping:g}); left as it was")
    staged = StagedOutput(path).open()
    try:
        assert staged.file is not None
        staged.file.write(new.encode("utf-8"))
        staged.file.flush()
        os.fsync(staged.file.fileno())
        staged.file.close()
        if old is not None:
            os.chmod(staged.path, path.stat().st_mode & 0o7777)
    except BaseException:
        staged.discard()
        raise
    final = staged.commit(success=True)
    if final != path:
        done = f"{final} ({path} changed while this ran, and was left as it was)"
    if staged.kept_aside:
        done += f"; kept {staged.kept_aside}, the staging file of an earlier write"
    return done
