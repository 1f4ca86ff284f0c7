"""The packaged Foxglove layout: well-formed, and every message path it plots exists in a trace.

The paths are resolved against a real trace written by ``bilateral simulate`` and decoded the
way Foxglove decodes it (ros1 messages through mcap-ros1-support, ``/events`` as JSON), with a
small resolver for the part of Foxglove's message-path syntax the layout uses:
``/topic.field[index].field...``.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
from typing import Any

import pytest
from cli_runner import PY
from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory

from bilateral.foxglove import LAYOUT_PATH, load_layout, message_paths

# Panel types the layout uses; ids are "<type>!<suffix>" (Foxglove's getPanelTypeFromId splits
# at the first "!").  RosOut is the Log panel's type name.
PANEL_TYPES = {"Plot", "StateTransitions", "RosOut"}
TIMESTAMP_METHODS = {"receiveTime", "headerStamp"}

# What the paper's figures need; the layout may plot more.
REQUIRED_PATHS = {
    "/master.exogenous_force[0]", "/master.external_force[0]",
    "/master.position[0]", "/slave.position[0]",
    "/master.position_measured[0]", "/slave.position_measured[0]",
    "/master.applied[0]", "/slave.applied[0]", "/slave.external_force[0]",
    "/loop/timing.wake_latency_ns", "/loop/timing.compute_ns",
    "/events",
}


# ------------------------------------------------------------------------- message paths

_PATH_RE = re.compile(r"(?P<topic>/[^.\[\]{}\"\s]*)(?P<rest>.*)")
_STEP_RE = re.compile(r"\.(?P<field>[A-Za-z_]\w*)|\[(?P<index>-?\d+)\]")


def parse_path(path: str) -> tuple[str, list[str | int]]:
    """(topic, steps) of ``/topic.a[0].b``; ValueError for anything else."""
    m = _PATH_RE.fullmatch(path)
    if not m:
        raise ValueError(f"not a message path: {path!r}")
    rest, steps, pos = m["rest"], [], 0
    while pos < len(rest):
        s = _STEP_RE.match(rest, pos)
        if not s:
            raise ValueError(f"unsupported syntax at {rest[pos:]!r} in {path!r}")
        steps.append(s["field"] if s["field"] is not None else int(s["index"]))
        pos = s.end()
    return m["topic"], steps


_MISSING = object()


def resolve(message: Any, steps: list[str | int]) -> Any:
    """The value ``steps`` reach in a decoded message, or _MISSING."""
    value = message
    for step in steps:
        if isinstance(step, int):
            if not isinstance(value, (list, tuple)) or not -len(value) <= step < len(value):
                return _MISSING
            value = value[step]
        elif isinstance(value, dict):
            value = value.get(step, _MISSING)
        elif step in getattr(type(value), "__slots__", ()):  # mcap_ros1 message classes
            value = getattr(value, step)
        else:
            return _MISSING
        if value is _MISSING:
            return _MISSING
    return value


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def trace(tmp_path_factory) -> dict[str, Any]:
    """Schema name and first few decoded messages of every topic of a short simulated trace."""
    out = tmp_path_factory.mktemp("foxglove") / "t.mcap"
    run = subprocess.run(
        [*PY, "simulate", "paper-simulation",
         "--periods", "200", "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    topics: dict[str, dict[str, Any]] = {}
    ros1 = DecoderFactory()
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            topics[ch.topic] = {"schema": summary.schemas[ch.schema_id].name,
                                "encoding": ch.message_encoding, "messages": []}
        for _schema, ch, msg in reader.iter_messages():
            entry = topics[ch.topic]
            if len(entry["messages"]) >= 5:
                continue
            if ch.message_encoding == "json":
                entry["messages"].append(json.loads(msg.data))
            else:
                decode = ros1.decoder_for(ch.message_encoding, summary.schemas[ch.schema_id])
                assert decode is not None, ch.topic
                entry["messages"].append(decode(msg.data))
    return topics


def resolves_to_number(trace: dict[str, Any], path: str) -> bool:
    try:
        topic, steps = parse_path(path)
    except ValueError:
        return False
    if topic not in trace or not trace[topic]["messages"] or not steps:
        return False
    return all(is_number(resolve(m, steps)) for m in trace[topic]["messages"])


# --------------------------------------------------------------------------------- tests


def mosaic_leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict), node
    assert set(node) <= {"first", "second", "direction", "splitPercentage"}, node
    assert node["direction"] in ("row", "column"), node
    if "splitPercentage" in node:
        assert 0 < node["splitPercentage"] < 100, node
    return mosaic_leaves(node["first"]) + mosaic_leaves(node["second"])


def test_layout_file_is_a_foxglove_layout():
    layout = json.loads(LAYOUT_PATH.read_text(encoding="utf-8"))
    assert layout == load_layout()
    assert {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"} <= set(layout)
    assert isinstance(layout["globalVariables"], dict) and isinstance(layout["userNodes"], dict)
    assert layout["playbackConfig"]["speed"] > 0

    leaves = mosaic_leaves(layout["layout"])
    assert len(leaves) == len(set(leaves)), "a panel appears twice in the mosaic"
    assert set(leaves) == set(layout["configById"]), "mosaic and configById disagree"

    for panel_id, config in layout["configById"].items():
        panel_type, sep, suffix = panel_id.partition("!")
        assert sep and suffix and panel_type in PANEL_TYPES, panel_id
        if panel_type == "Plot":
            assert config["xAxisVal"] == "timestamp" and isinstance(config["showLegend"], bool)
            assert config["paths"], panel_id
            for p in config["paths"]:
                assert isinstance(p["value"], str) and p["enabled"] is True, (panel_id, p)
                assert p["timestampMethod"] == "receiveTime", (panel_id, p)  # log_time = sample t
        elif panel_type == "StateTransitions":
            assert config["paths"], panel_id
            for p in config["paths"]:
                assert p["timestampMethod"] in TIMESTAMP_METHODS, (panel_id, p)
        else:
            assert isinstance(config["topicToRender"], str), panel_id
            assert isinstance(config["searchTerms"], list) and config["minLogLevel"] in range(6)


def test_layout_holds_the_paper_plots():
    paths = message_paths(load_layout())
    assert REQUIRED_PATHS <= set(paths), REQUIRED_PATHS - set(paths)
    assert len(paths) == len(set(paths))


def test_message_paths_collects_every_panel_kind():
    layout = {"configById": {
        "Plot!a": {"paths": [{"value": "/x.a[0]"}, {"value": "2.5"}, {"value": ""}],
                   "xAxisPath": {"value": "/x.t"}},
        "StateTransitions!b": {"paths": [{"value": "/x.a[0]"}, {"value": "/y.s"}]},
        "RosOut!c": {"topicToRender": "/log"},
    }}
    assert message_paths(layout) == ["/x.a[0]", "/x.t", "/y.s", "/log"]


def test_every_path_resolves_against_a_real_trace(trace):
    layout = load_layout()
    for panel_id, config in layout["configById"].items():
        panel_type = panel_id.partition("!")[0]
        if panel_type == "RosOut":
            topic = config["topicToRender"]
            assert topic in trace, (panel_id, topic, sorted(trace))
            assert trace[topic]["schema"] == "foxglove.Log", (panel_id, trace[topic])
            assert trace[topic]["messages"], "no events in the trace"
            continue
        for p in config["paths"]:
            assert resolves_to_number(trace, p["value"]), (panel_id, p["value"])
            if panel_type == "StateTransitions":  # integer-valued fields only make states
                topic, steps = parse_path(p["value"])
                assert all(isinstance(resolve(m, steps), int)
                           for m in trace[topic]["messages"]), p["value"]
    for path in message_paths(layout):
        topic, _ = parse_path(path)
        assert topic in trace, path


@pytest.mark.parametrize("path", [
    "/master.nonexistent[0]",      # no such field
    "/master.position[1]",         # one joint only
    "/master.position",            # an array, not a number
    "/nothere.position[0]",        # no such topic
    "/loop/timing.k[0]",           # a scalar indexed
    "/master.position[0].x",       # a number has no fields
    "/master.__class__",           # Python attribute, not a message field
    "master.position[0]",          # topic must start with /
    "/master.position[0]{x==1}",   # syntax the resolver does not do
])
def test_wrong_paths_do_not_resolve(trace, path):
    assert not resolves_to_number(trace, path)


def test_hardware_position_field_is_the_measured_one(trace):
    """On hardware ``position`` is NaN; the layout must plot ``position_measured`` too."""
    paths = set(message_paths(load_layout()))
    for side in ("/master", "/slave"):
        assert f"{side}.position_measured[0]" in paths
        values = [resolve(m, ["position_measured", 0]) for m in trace[side]["messages"]]
        assert all(is_number(v) and math.isfinite(v) for v in values)
