"""ParamStore: the parameter table, validation, change queue and persistence."""

from __future__ import annotations

import dataclasses
import math
import re

import pytest

from cvpp_sitl.autopilot.paramstore import (
    MAX_NAME_LEN,
    PARAM_TABLE,
    VEHICLE_PARAM_FIELDS,
    ParamDef,
    ParamError,
    ParamStore,
    ParamType,
    float32,
    vehicle_params,
)
from cvpp_sitl.model.params import VehicleParams

REQUIRED = {
    "SYSID_THISMAV",
    "SYS_FAILURE_EN",
    "ARMING_CHECK",
    "FS_GCS_ENABLE",
    "FS_GCS_TIMEOUT",
    "DISARM_DELAY",
    "WPNAV_SPEED",
    "WPNAV_SPEED_UP",
    "WPNAV_SPEED_DN",
    "LAND_SPEED",
    "RTL_ALT",
    "SIM_STUCK_PROP",
    "SIM_STUCK_ANGLE",
    "SIM_OMEGA0",
    "SIM_NOISE_SNR",
    "SIM_WIND_SPD",
    "SIM_WIND_DIR",
    "SIM_GUST_STD",
    "SIM_SPEEDUP",
    "SIM_SERVO_HZ",
    "SIM_GROUND",
    "VEH_MASS",
    "VEH_IXX",
    "VEH_IYY",
    "VEH_IZZ",
    "CTL_RATE_HZ",
}


def test_table_has_the_required_parameters_with_valid_names():
    names = [d.name for d in PARAM_TABLE]
    assert REQUIRED <= set(names)
    assert len(names) == len(set(names))
    assert all(len(n) <= MAX_NAME_LEN and n.isascii() and n == n.upper() for n in names)


def test_defaults_as_documented():
    s = ParamStore()
    assert s.get("SYS_FAILURE_EN") == 0 and s.definition("SYS_FAILURE_EN").type is ParamType.INT32
    assert s.get("ARMING_CHECK") == 1
    assert s.get("FS_GCS_ENABLE") == 0
    assert s.get("WPNAV_SPEED") == 200.0
    assert s.get("SIM_NOISE_SNR") == 0.0  # 0 = noise off
    assert s.definition("SIM_STUCK_ANGLE").max == pytest.approx(0.3142)
    assert s.definition("SIM_STUCK_ANGLE").min == pytest.approx(-0.3142)
    assert isinstance(s.get("SIM_STUCK_PROP"), int) and isinstance(s.get("VEH_MASS"), float)


def test_vehicle_defaults_come_from_table1_and_need_a_reboot():
    s = ParamStore()
    veh = VehicleParams()
    for name, field in VEHICLE_PARAM_FIELDS:
        assert s.get(name) == getattr(veh, field), name
        assert s.definition(name).reboot_required
        assert "reboot required" in s.definition(name).full_description()
    assert vehicle_params(s) == veh
    s.set("VEH_MASS", 1.5)
    assert vehicle_params(s).mass_kg == 1.5


def test_index_order_is_table_order():
    s = ParamStore()
    assert list(s) == [d.name for d in PARAM_TABLE]
    for i, d in enumerate(PARAM_TABLE):
        assert s.index_of(d.name) == i and s.definition(i) is d


@pytest.mark.parametrize(
    ("name", "value", "reason"),
    [
        ("SIM_STUCK_PROP", 5, "in [0, 4]"),
        ("SIM_STUCK_PROP", 1.5, "integer"),
        ("SIM_STUCK_ANGLE", 0.5, "in ["),
        ("SIM_STUCK_ANGLE", math.nan, "finite"),
        ("VEH_MASS", math.inf, "finite"),
        ("VEH_MASS", -1.0, "in ["),
        ("CTL_RATE_HZ", 300, "one of"),
        ("SYS_FAILURE_EN", True, "number"),
        ("SYS_FAILURE_EN", "1", "number"),
        ("NO_SUCH_PARAM", 1.0, "unknown"),
    ],
)
def test_refusals_name_the_reason_and_change_nothing(name, value, reason):
    s = ParamStore()
    before = s.as_dict()
    with pytest.raises(ParamError, match=re.escape(reason)):
        s.set(name, value)
    assert s.as_dict() == before
    assert s.drain_changes() == []
    assert isinstance(ParamError("x"), ValueError)


def test_set_queues_changes_once_and_only_on_change():
    s = ParamStore()
    assert s.set("SIM_STUCK_PROP", 2.0) is True  # a C-cast float is fine for INT32
    assert s.get("SIM_STUCK_PROP") == 2 and isinstance(s.get("SIM_STUCK_PROP"), int)
    assert s.set("SIM_STUCK_PROP", 2) is False
    s.set("WPNAV_SPEED", 500.0)
    assert s.drain_changes() == [("SIM_STUCK_PROP", 2), ("WPNAV_SPEED", 500.0)]
    assert s.drain_changes() == []


def test_float32_echo_keeps_the_exact_value():
    s = ParamStore()
    exact = s.get("VEH_K2")
    assert s.set("VEH_K2", s.wire_value("VEH_K2")) is False  # what a GCS reads and writes back
    assert s.get("VEH_K2") == exact


def test_float32_rounding_at_a_bound_is_accepted():
    s = ParamStore()
    lim = s.definition("SIM_STUCK_ANGLE").max
    above = float32(lim)
    if above <= lim:  # make sure we test a value just above the bound
        above = math.nextafter(lim, 1.0)
    assert float32(above) == float32(lim)
    s.set("SIM_STUCK_ANGLE", above)
    assert s.get("SIM_STUCK_ANGLE") == lim


def test_wire_value_is_a_c_cast():
    s = ParamStore()
    s.set("SYSID_THISMAV", 42)
    assert s.wire_value("SYSID_THISMAV") == 42.0


def test_overrides_validated_without_notifications():
    s = ParamStore(overrides={"SIM_STUCK_PROP": 3})
    assert s.get("SIM_STUCK_PROP") == 3 and s.drain_changes() == []
    with pytest.raises(ParamError):
        ParamStore(overrides={"SIM_STUCK_PROP": 9})
    with pytest.raises(ParamError):
        ParamStore(overrides={"TYPO": 1})


def test_reset_defaults():
    s = ParamStore()
    s.set("WPNAV_SPEED", 300.0)
    s.drain_changes()
    assert s.reset_defaults() == ["WPNAV_SPEED"]
    assert s.get("WPNAV_SPEED") == 200.0 and s.drain_changes() == [("WPNAV_SPEED", 200.0)]


def test_save_and_load_round_trip(tmp_path):
    s = ParamStore()
    s.set("SIM_STUCK_PROP", 3)
    s.set("SIM_STUCK_ANGLE", 0.1234567890123)
    s.set("VEH_K2", 2.5e-8)
    path = tmp_path / "params.parm"
    s.save(path)
    text = path.read_text()
    assert "SIM_STUCK_PROP 3\n" in text and text.startswith("#")
    t = ParamStore()
    changed = t.load(path)
    assert set(changed) == {"SIM_STUCK_PROP", "SIM_STUCK_ANGLE", "VEH_K2"}
    assert t.as_dict() == s.as_dict()  # exact doubles survive the text file
    s.save(path, only_changed=True)
    assert len(ParamStore.read_file(path)) == 3
    assert not (tmp_path / "params.parm.tmp").exists()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("NOT_A_PARAM 1\n", "unknown parameter"),
        ("SIM_STUCK_PROP 9\n", "in \\[0, 4\\]"),
        ("SIM_STUCK_PROP\n", "NAME VALUE"),
        ("SIM_STUCK_PROP abc\n", "not a number"),
    ],
)
def test_load_refuses_bad_files_and_applies_nothing(tmp_path, content, message):
    path = tmp_path / "bad.parm"
    path.write_text("WPNAV_SPEED,350\n" + content)
    s = ParamStore()
    with pytest.raises(ValueError, match=message):
        s.load(path)
    assert s.get("WPNAV_SPEED") == 200.0


def test_load_accepts_comments_commas_and_lower_case(tmp_path):
    path = tmp_path / "p.parm"
    path.write_text("# comment\n\nwpnav_speed, 350  # trailing\nSIM_STUCK_PROP\t2\n")
    s = ParamStore()
    s.load(path)
    assert s.get("WPNAV_SPEED") == 350.0 and s.get("SIM_STUCK_PROP") == 2


def test_param_def_validation():
    with pytest.raises(ValueError, match="1..16"):
        ParamDef("A_VERY_LONG_NAME_X", ParamType.REAL32, 0, 0, 1, "", "")
    with pytest.raises(ValueError, match="outside"):
        ParamDef("X", ParamType.REAL32, 2, 0, 1, "", "")
    with pytest.raises(ValueError, match="int32"):
        ParamDef("X", ParamType.INT32, 0.5, 0, 1, "", "")
    d = PARAM_TABLE[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.default = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="duplicate"):
        ParamStore(table=(d, d))
