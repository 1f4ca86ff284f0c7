"""Shared fixtures.  ``impl`` runs a test against the C core and against its Python twin
(markupsafe's pattern), so every behavioural test checks both implementations."""

import pytest

from bilateral import config


@pytest.fixture(params=["c", "python"])
def impl(request):
    return request.param


def make_config(base="paper-simulation", **over):
    """A preset with dotted-key overrides given as keyword arguments (dots as __)."""
    sets = [f"{k.replace('__', '.')}={v}" for k, v in over.items()]
    return config.load(base, sets)
