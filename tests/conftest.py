"""Shared fixtures of the test suite.

Test runs start no background builds of the kernels (``cvpp-sitl run`` would, on a machine
without a matching build: cvpp_sitl/apps/kernels.py); the tests that need the build ask for
:func:`kernels_built`, which makes it once per session (or finds a matching one).
"""

import os

import pytest

os.environ.setdefault("CVPP_SITL_AOT_BUILD", "0")


@pytest.fixture(scope="session")
def kernels_built():
    """The directory of the kernels built ahead of time for these sources (built now if none
    matches: ~30-50 s of the session, once)."""
    from cvpp_sitl.apps.kernels import ensure_built

    lines: list[str] = []
    where = ensure_built(say=lines.append)
    assert where is not None, "\n".join(lines)
    return where
