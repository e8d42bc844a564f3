"""Issue 14: the control period's glue in compiled calls (autopilot/vehicle.py) gives what the
numpy code it replaces gives, bit for bit."""

from __future__ import annotations

import numpy as np

from cvpp_sitl.autopilot.vehicle import command_kernel
from cvpp_sitl.control.controller import O_PITCH, O_W0
from cvpp_sitl.control.fdi import probe_kernel
from cvpp_sitl.model import plant as pl


def test_command_kernel_is_the_numpy_sequence():
    rng = np.random.default_rng(2)
    limit = 0.3142
    for k in range(400):
        o = rng.normal(scale=0.3, size=(1, 16))
        amp = np.array([0.0 if k % 3 == 0 else rng.normal(scale=0.05)])
        probe, depleted = bool(k % 2), bool(k % 5 == 0)
        # the numpy sequence of SimVehicle.control_step before issue 14's kernel
        want_cmd = np.zeros((1, 4))
        want_cmd[0] = o[0, O_PITCH:O_PITCH + 4]
        if probe:
            probe_kernel(want_cmd, amp.copy(), limit)
        want_inputs = rng.normal(size=pl.NU)
        got_inputs = want_inputs.copy()
        want_inputs[pl.U_PITCH_CMD] = want_cmd[0]
        want_inputs[pl.U_OMEGA0_CMD] = 0.0 if depleted else o[0, O_W0]
        cmd, est_cmd, fdi_cmd = np.full((1, 4), 9.0), np.zeros((1, 4)), np.zeros((1, 4))
        command_kernel(o, cmd, probe, amp, limit, est_cmd, fdi_cmd, got_inputs, depleted)
        assert cmd.tobytes() == want_cmd.tobytes()
        assert est_cmd.tobytes() == want_cmd.tobytes() == fdi_cmd.tobytes()
        assert got_inputs.tobytes() == want_inputs.tobytes()
