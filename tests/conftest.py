"""Shared fixtures.  ``impl`` runs a test against the C core and against its Python twin
(markupsafe's pattern).

Not every behavioural test checks both implementations.  These do:

- ``impl``: test_sensors.py (all but the two below), test_statics.py, and test_zoh.py's
  plant-in-the-loop test;
- both by their own means, comparing C and twin: test_conformance.py (whole runs, row for row),
  test_sensors.py's filter-corner (parametrised c/python) and noise-stream tests,
  test_engage.py's held-blend and refused-reset tests, test_abuse_input.py's delays-up-to-the-cap
  test, and test_cli.py's twin-trace test.

Every other test (engagement scenarios, real time, CAN, HIL, traces, inspect, stability) runs the
C core alone; test_conformance.py is what ties the twin to it.

Markers (registered in pyproject.toml): ``realtime`` runs the real-time loop, ``bus`` uses the
virtual CAN bus or an emulator, ``slow`` is left out of the fast run, ``python -m pytest -m "not
slow"``.
"""

import pytest

from bilateral import config


@pytest.fixture(params=["c", "python"])
def impl(request):
    return request.param


def make_config(base="paper-simulation", **over):
    """A preset with dotted-key overrides given as keyword arguments (dots as __)."""
    sets = [f"{k.replace('__', '.')}={v}" for k, v in over.items()]
    return config.load(base, sets)


def pytest_collection_modifyitems(items):
    # test_docs.py's runnable examples are one test over every `sh runnable` block in the docs,
    # so a block's markers follow what it runs, and stay right as the docs change
    for item in items:
        if getattr(item, "originalname", None) != "test_runnable_example":
            continue
        body = str(item.callspec.params.get("body", ""))
        if "bilateral run" in body:
            item.add_marker(pytest.mark.realtime)
        if "bilateral hil" in body or "bilateral.bus.can.hub" in body:
            item.add_marker(pytest.mark.bus)


def make_veth(prefix: str = "ec") -> tuple[str, str]:
    """A new veth pair (ours, theirs), both up; the caller deletes ``ours`` (`ip link del`)."""
    import subprocess
    import uuid

    name = f"{prefix}{uuid.uuid4().hex[:6]}"
    subprocess.run(["ip", "link", "add", name, "type", "veth", "peer", "name", name + "s"],
                   check=True)
    for n in (name, name + "s"):
        subprocess.run(["ip", "link", "set", n, "up"], check=True)
    return name, name + "s"


@pytest.fixture
def veth():
    """A veth pair (ours, theirs), both up, deleted afterwards; a test that takes it is marked
    with test_ethercat's ``needs_veth``, which skips it, saying why, where one cannot be made."""
    import subprocess

    pair = make_veth()
    yield pair
    subprocess.run(["ip", "link", "del", pair[0]], capture_output=True)
