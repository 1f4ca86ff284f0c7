"""The contract between C and Python: every constant both sides use is the C core's, exported
by `_rt` (rt_ext/bilateral_rt.h), and every Python name for it agrees.

Issue 11 found the wire scaling written five times, the SYNC counter three times, and the
joint, delay and register-bit limits disagreeing between config.py and the C core.  Each test
here compares a Python value against the C one, so a second copy that drifts fails."""

from __future__ import annotations

import numpy as np
import pytest

from bilateral import _rt, config, model, record, reference
from bilateral.bus.can import protocol
from bilateral.rt import faults


def test_the_record_layout_is_the_c_one():
    assert tuple(record.HEADER) == _rt.HEADER_FIELDS
    assert tuple(record.JOINT) == _rt.JOINT_FIELDS


def test_fault_bits_states_and_can_causes_are_named_once_each():
    bits = [v for k, v in vars(_rt).items() if k.startswith("FAULT_")]
    assert sorted(faults.FAULTS) == sorted(bits)
    assert all(b & (b - 1) == 0 for b in bits), "fault codes are single bits"
    states = [v for k, v in vars(_rt).items() if k.startswith("STATE_")]
    assert sorted(faults.STATES) == sorted(states)
    causes = [v for k, v in vars(_rt).items() if k.startswith("CAN_") and k != "CAN_ENCODER_BITS"]
    assert sorted(faults.CAN_CAUSES) == sorted(causes)


def test_the_twin_uses_the_c_codes():
    for name in ("STATE_RUNNING", "STATE_STOPPING", "STATE_FAULT", "STATE_ENGAGING",
                 "FAULT_NONFINITE", "FAULT_POSITION", "FAULT_VELOCITY", "FAULT_COMMAND",
                 "FAULT_TRACKING", "FAULT_ESTOP", "FAULT_DRIVER"):
        assert getattr(reference, name) == getattr(_rt, name), name
    assert reference.MAX_JOINTS == _rt.MAX_JOINTS
    assert reference.TINY == _rt.TINY


def test_the_model_codes_are_the_c_enums():
    assert model.VELOCITY_CODES == {"exact": _rt.VEL_EXACT, "difference": _rt.VEL_DIFFERENCE,
                                    "filtered": _rt.VEL_FILTERED}
    assert model.ACTUATION_CODES == {"immediate": _rt.ACT_IMMEDIATE,
                                     "next_sample": _rt.ACT_NEXT_SAMPLE}


def test_the_architecture_codes_of_the_twin_are_the_c_enum():
    """The twin keeps its own copy (it must run without the C); the config's choices are
    exactly the codes the loop spec knows."""
    assert (reference.ARCH_POSITION_POSITION, reference.ARCH_FORCE_POSITION,
            reference.ARCH_FOUR_CHANNEL) == (_rt.ARCH_POSITION_POSITION,
                                             _rt.ARCH_FORCE_POSITION, _rt.ARCH_FOUR_CHANNEL)
    assert len(set(model.ARCHITECTURE_CODES.values())) == 3


def test_the_wire_scales_and_the_sync_counter_agree():
    assert protocol.COMMAND_UV_PER_UNIT == _rt.WIRE_COMMAND_STEPS_PER_V
    assert protocol.INT32_MAX == _rt.WIRE_COMMAND_MAX_STEPS
    assert protocol.FORCE_MV_PER_UNIT == _rt.WIRE_FORCE_STEPS_PER_N
    assert protocol.INT16_MAX == _rt.WIRE_FORCE_MAX_STEPS
    assert protocol.ENCODER_WIRE_BITS == _rt.CAN_ENCODER_BITS
    k = np.arange(0, 3 * _rt.SYNC_COUNTER_MAX + 5)
    assert [protocol.sync_counter(int(x)) for x in k] == list(k % _rt.SYNC_COUNTER_MAX + 1)
    # the twin's rounding is the C one, value by value, at the edges of both ranges
    for u in (0.0, 1e-7, 4.9999995e-7, 5e-7, -5e-7, 1.2345675, 2147.483647, 2147.5, -1e9):
        assert reference.wire_command(u) == _rt_wire(u, _rt.WIRE_COMMAND_STEPS_PER_V,
                                                     _rt.WIRE_COMMAND_MAX_STEPS)
        assert protocol.quantize_command(u) / 1e6 == pytest.approx(
            reference.wire_command(u), abs=1e-12)


def _rt_wire(x, steps, max_steps):
    """The C rounding (plant.c, wire_round) as the C side states it: round half to even, then
    saturate; computed here from the exported scales, not from the twin's code."""
    n = float(np.rint(x * steps))
    return max(-max_steps, min(max_steps, n)) / steps


def test_config_limits_fit_what_the_c_core_takes():
    assert config.MAX_TOTAL_DELAY <= _rt.MAX_DELAY
    assert config.MAX_TRACKING_TIME / config.MIN_PERIOD <= _rt.MAX_COUNT_PERIODS
    # the schema's own bounds for joints, substeps and register bits are the C ones
    with pytest.raises(config.ConfigError):
        config.load("paper-simulation", [f"joints={_rt.MAX_JOINTS + 1}"])
    assert config.load("paper-simulation", [f"joints={_rt.MAX_JOINTS}"]).joints == _rt.MAX_JOINTS
    with pytest.raises(config.ConfigError):
        config.load("paper-simulation", [f"environment.substeps={_rt.MAX_SUBSTEPS + 1}"])
    for bits, ok in ((_rt.MIN_REGISTER_BITS, True), (_rt.MAX_REGISTER_BITS, True),
                     (_rt.MIN_REGISTER_BITS - 1, False), (_rt.MAX_REGISTER_BITS + 1, False)):
        sets = [f"sensors.encoder.register_bits={bits}"]
        if ok:
            assert config.load("paper-experiment", sets).sensors.encoder.register_bits == bits
        else:
            with pytest.raises(config.ConfigError):
                config.load("paper-experiment", sets)


def test_the_loop_refuses_what_is_outside_the_c_ranges():
    spec = model.loop_spec(config.load("paper-simulation"))
    for key, bad in (("d1", _rt.MAX_DELAY + 1), ("n_joints", _rt.MAX_JOINTS + 1),
                     ("register_bits", _rt.MAX_REGISTER_BITS + 1), ("period", float("nan")),
                     ("velocity", 3), ("tracking_periods", 0)):
        with pytest.raises(ValueError, match=key):
            _rt.Loop({**spec, key: bad})
    _rt.Loop(spec)   # and the spec itself is taken


def test_the_stub_names_every_export_and_nothing_else():
    import ast
    from pathlib import Path

    tree = ast.parse((Path(_rt.__file__).parent / "_rt.pyi").read_text())
    named = {n.target.id for n in tree.body if isinstance(n, ast.AnnAssign)}
    named |= {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    exported = {k for k in vars(_rt) if not k.startswith("__")}
    assert named == exported
    for cls in ("Loop", "RealTime", "Plant"):
        node = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls)
        methods = {n.name for n in node.body if isinstance(n, ast.FunctionDef)} - {"__init__"}
        attrs = {n.target.id for n in node.body if isinstance(n, ast.AnnAssign)}
        public = {m for m in dir(getattr(_rt, cls)) if not m.startswith("__")}
        assert methods | attrs == public, cls


def test_every_bus_driver_takes_a_config_that_validates():
    """The config's `driver` choices are the bus registry's names (config/schema.py takes
    them from there); each must also be a config that validates, with what a run of it locks
    and how long its drives hold a command known before anything opens."""
    from bilateral import bus

    for name, drv in bus.DRIVERS.items():
        assert drv.name == name
        # the experiment preset has the sensors a drive reports; a bus needs next_sample
        cfg = config.load("paper-experiment", [f"driver={name}"] + (
            ["controller.actuation=next_sample"] if drv.real_bus else []))
        # what a run locks and how long its drives hold a command, without opening anything
        assert (drv.channel(cfg) is None) == (not drv.real_bus)
        assert drv.watchdog(cfg) >= 0.0
