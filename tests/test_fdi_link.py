"""What the ground sees of the onboard fault detector, and how it asks for each fault kind.

INJECT_FAILURE's failure types map onto the fault kinds; CVPP_STATUS carries the detector's
state as MAVLink 2 extension fields; with ``detect`` an injection changes only the plant, and the
vehicle's own STATUSTEXTs (``FDI: ...``) and CVPP_STATUS report what its detector found.
"""

import math

import pytest

from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import FdiState
from cvpp_sitl.link import telemetry
from cvpp_sitl.link.command_decode import Refused, decode_fault
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.runtime import RunConfig, Runtime

GCS = Packer(255, 190)


@pytest.mark.parametrize("ftype, angle, kind, out_angle", [
    (mav.FAILURE_TYPE_STUCK, 0.0, "jam", None),
    (mav.FAILURE_TYPE_STUCK, 0.12, "jam-at", 0.12),
    (mav.FAILURE_TYPE_WRONG, 0.0, "runaway", None),
    (mav.FAILURE_TYPE_WRONG, -0.2, "runaway", -0.2),
    (mav.FAILURE_TYPE_INTERMITTENT, 0.1, "intermittent", None),
])
def test_failure_types_map_onto_fault_kinds(ftype, angle, kind, out_angle):
    req = decode_fault((mav.FAILURE_UNIT_SYSTEM_SERVO, ftype, 2, angle), 0.3142)
    assert req.stuck and req.prop == 2 and req.kind == kind and req.angle_rad == out_angle


def test_other_failure_types_stay_unsupported():
    for ftype in (mav.FAILURE_TYPE_OFF, mav.FAILURE_TYPE_GARBAGE, mav.FAILURE_TYPE_SLOW,
                  mav.FAILURE_TYPE_DELAYED):
        with pytest.raises(Refused, match="not supported"):
            decode_fault((mav.FAILURE_UNIT_SYSTEM_SERVO, ftype, 1, 0.0), 0.3142)


def test_fdi_state_mirrors_the_dialect_enum():
    entries = {e.name.removeprefix("CVPP_FDI_STATE_"): v
               for v, e in mav.enums["CVPP_FDI_STATE"].items() if not e.name.endswith("ENUM_END")}
    assert entries == {s.name: s.value for s in FdiState}


def test_cvpp_status_carries_the_detector_as_extension_fields():
    snap = VehicleSnapshot(now_us=12_345_000, stuck_prop=3, stuck_angle_rad=0.2,
                           fault_law_active=True, fdi_state=FdiState.ISOLATED, fdi_prop=3,
                           fdi_angle_rad=0.2004, fdi_detect_us=10_000_000)
    msg = telemetry._cvpp_status(snap)
    back = parse_datagram(Packer(1, 1).pack(msg))[0][0]
    assert (back.fdi_state, back.fdi_prop, back.fdi_detect_time_boot_ms) == (2, 3, 10_000)
    assert back.fdi_angle_rad == pytest.approx(0.2004, abs=1e-6)
    assert back.stuck_prop == 3  # the onboard belief, not the plant
    healthy = telemetry._cvpp_status(VehicleSnapshot(now_us=0, fdi_state=FdiState.HEALTHY))
    h = parse_datagram(Packer(1, 1).pack(healthy))[0][0]
    assert h.fdi_state == 0 and h.fdi_detect_time_boot_ms == 0 and math.isnan(h.fdi_angle_rad)


def _texts(sent):
    return [m.text for _l, d in sent for m in (mav.MAVLink(None).parse_buffer(d) or [])
            if m.get_type() == "STATUSTEXT"]


def _msgs(sent, kind):
    return [m for _l, d in sent for m in (mav.MAVLink(None).parse_buffer(d) or [])
            if m.get_type() == kind]


def cmd_long(command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(1, 1, command, 0, *p)


def test_with_detect_an_injection_changes_only_the_plant_until_the_detector_finds_it():
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0,
                           params={"SYS_FAILURE_EN": 1, "SIM_NOISE_SNR": 20.0,
                                   "SIM_SENSORS": 1}))
    sent = []
    rt._send = lambda out: sent.extend(out)

    def feed(msg):
        rt.feed(GCS.pack(msg), link_id=0)

    feed(cmd_long(mav.MAV_CMD_DO_SET_MODE, 1, 4))  # GUIDED
    while not rt.vehicle.est.aligned:  # the estimator converges before the vehicle arms
        rt.step()
    feed(cmd_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    for _ in range(600):  # spin-up and the pre-flight sweep
        rt.step()
    assert "FDI: pre-flight servo sweep passed" in _texts(sent)
    feed(cmd_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0))
    while rt.vehicle.plant.state[2] < 4.8:
        rt.step()
    for _ in range(250):
        rt.step()
    sent.clear()
    feed(cmd_long(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SYSTEM_SERVO,
                  mav.FAILURE_TYPE_STUCK, 2, 0.25))
    v = rt.vehicle
    assert v.plant.fault.prop == 2 and v.ctl.fault is None  # nothing onboard knows yet
    assert rt.params.get("SIM_STUCK_KIND") == 0 and rt.params.get("SIM_STUCK_PROP") == 2
    assert any(t.startswith("SIM: injected jam-at on propeller 2") for t in _texts(sent))
    for _ in range(250):
        rt.step()
    texts = _texts(sent)
    assert any(t.startswith("FDI: fault detected") for t in texts)
    assert any(t.startswith("FDI: propeller 2 pitch stuck at 0.2") for t in texts)
    assert any(t.startswith("FDI: stuck law on,") and t.endswith("s after 1st residual")
               for t in texts)
    assert all(len(t) <= 50 for t in texts if t.startswith("FDI"))  # one STATUSTEXT each
    st = _msgs(sent, "CVPP_STATUS")[-1]
    assert (st.fdi_state, st.fdi_prop, st.stuck_prop) == (2, 2, 2)
    assert st.fdi_angle_rad == pytest.approx(0.25, abs=0.01)
    assert st.flags & 2  # the stuck law is in force
    assert v.ctl.fault.prop == 2 and abs(v.ctl.fault.angle_rad - 0.25) <= 0.01


def test_fdi_mode_oracle_and_the_kind_parameter():
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0,
                           params={"FDI_MODE": 1, "SIM_STUCK_KIND": 2, "SIM_STUCK_ANGLE": -0.1,
                                   "SIM_STUCK_PROP": 3}))
    v = rt.vehicle
    assert v.options.fault_knowledge == "oracle" and v.fdi is None
    assert v.plant.fault.kind == "runaway" and v.plant.fault.angle_rad == -0.1
    assert v.ctl.fault.prop == 3  # told at once
    assert v.snapshot().fdi_state == FdiState.OFF


def test_run_options_fault_kind_and_knowledge():
    from cvpp_sitl.cli import UsageError, build_parser
    from cvpp_sitl.cli.run import build_runtime

    def runtime(*extra):
        args = build_parser().parse_args(["run", "--link", "udpin:127.0.0.1:0", "--log", "none",
                                          "--speedup", "0", *extra])
        return build_runtime(args)

    rt = runtime("--stuck-prop", "2", "--fault-kind", "runaway", "--fault-knowledge", "oracle")
    v = rt.vehicle
    assert v.options.fault_knowledge == "oracle" and rt.params.get("FDI_MODE") == 1
    assert v.plant.fault.kind == "runaway" and v.plant.fault.angle_rad == v.vehicle.pitch_limit_rad
    assert v.plant.state[14] == v.vehicle.pitch_limit_rad  # present from power-up: there already
    assert rt.params.get("SIM_STUCK_KIND") == 2
    rt = runtime("--stuck-prop", "4", "--fault-kind", "jam")
    assert rt.vehicle.options.fault_knowledge == "detect" and rt.vehicle.ctl.fault is None
    assert rt.vehicle.plant.fault.kind == "jam"
    with pytest.raises(UsageError, match="needs --stuck-angle"):
        runtime("--stuck-prop", "1")
    with pytest.raises(UsageError, match="where it is"):
        runtime("--stuck-prop", "1", "--fault-kind", "intermittent", "--stuck-angle", "0.1")
