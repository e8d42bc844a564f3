"""pytest plugin of cvpp-sitl: the ``sitl_vehicle`` fixture (see :mod:`cvpp_sitl.testing`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from . import SitlVehicle, sitl


@pytest.fixture
def sitl_vehicle(tmp_path: Path) -> Iterator[SitlVehicle]:
    """An in-process vehicle at speedup 20 on a free loopback port, logging to ``tmp_path``."""
    with sitl(speedup=20.0, log_path=tmp_path / "flight.mcap") as vehicle:
        yield vehicle
