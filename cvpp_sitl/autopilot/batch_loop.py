"""The batch closed loop fused into one compiled call per chunk of control periods (issue 14).

The Monte Carlo batch (``apps/montecarlo.py``) steps N vehicles: the world side (the plant's
physics, the paper's state sensors, the actuator sensors, the fault onsets) and the onboard side
(the estimator, the fault detector, the controller). Stepped from Python, every control period
costs ~15 kernel calls and numpy operations for all N, so at N = 1,000 the loop ran ~2,300
vehicle-seconds per second. :class:`FusedBatchLoop` runs the same loop as one numba call per
chunk of control periods: ``prange`` over blocks of vehicles, and for each block, period after
period, the very kernels the Python loop calls, on the block's rows:

1. world: the faults whose onset has come are injected (the plant's stuck input, exactly as
   :meth:`~cvpp_sitl.model.plant.BatchPlant.set_fault_at`); the state sensors
   (:func:`~cvpp_sitl.model.sensors.measure_kernel`) and the actuator sensors
   (:func:`~cvpp_sitl.model.sensors.actuator_kernel`) measure the true state with this
   period's unit normals;
2. onboard, on the measurements and their own state only: the estimator
   (:func:`~cvpp_sitl.control.estimator.filter_kernel`), the detector
   (:func:`~cvpp_sitl.control.fdi.fdi_kernel`) and its beliefs passed to the estimator and the
   law (what ``set_beliefs`` does), the detector's bookkeeping (first detection, isolation,
   false alarms), the controller (:func:`~cvpp_sitl.control.controller.control_kernel`) and
   the probe (:func:`~cvpp_sitl.control.fdi.probe_kernel`);
3. world: the commands go to the plant, which takes its physics steps
   (:func:`~cvpp_sitl.model.plant.step_lanes_kernel`, structure of arrays across the block's lanes).

The noise is not drawn in the kernel: the sensors' generators fill their blocks of unit normals
in numpy exactly as :meth:`StateSensors.sample` and :meth:`ActuatorSensors.sample` do (same
generator, same block, same order), and a chunk ends where a block does. Every vehicle's
arithmetic is the Python loop's, so the results are the same bit for bit
(``tests/test_batch_loop.py``); the one exception is a vehicle whose law goes back to healthy
(the controller's heading reset, ``math.atan2`` here and NumPy's ``arctan2`` there), which the
Monte Carlo never does (an isolation latches, the oracle never clears).

The onboard kernels get the measurement rows, their own state arrays and the commands; the
plant's state, inputs and faults go only to the world's kernels. What the fused loop does not
cover (wind, an intermittent fault, the ``auto`` ω0, per-vehicle noise streams) stays on the
Python loop: :func:`supported` says which.
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np

from cvpp_sitl._kernels import njit, numba
from cvpp_sitl.control.controller import O_PITCH, O_W0, S_YAW, control_kernel
from cvpp_sitl.control.estimator import filter_kernel
from cvpp_sitl.control.fdi import STATUS_ISOLATED, fdi_kernel, probe_kernel
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.sensors import M_RATES, M_VEL, actuator_kernel, measure_kernel

_M_RATE0 = M_RATES.start
_M_VZ = M_VEL.start + 2

#: vehicles per block: a block's rows stay in the cache over a chunk; the plant's inner loops
#: run over its lanes
BLOCK = pl.LANES


@njit(cache=True)
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True, parallel=True, nogil=True)
def closed_loop_kernel(
        periods, now0_us, div, dt_us, dt_s, dt_ctl_s, oracle, has_fdi, omega0_rad_s, asat,
        # world: plant, sensors, faults
        states, inputs, pparams, normals, sigma, act_normals, act_k, act_sig, act_feedback,
        onset_us, pending, fault_prop, fault_target, injected_angle,
        # onboard: estimator
        meas, fs, est_cmd, est_p, gains_t, gains_r, est_k0, est_last_us, est_stuck, est_c,
        est_out, euler,
        # onboard: detector and its bookkeeping
        act_meas, fdi_cmd, fdi_state, fdi_out, fdi_params, fdi_last_us, detected, isolated,
        false_alarms, was,
        # onboard: controller
        pos_ref, vel_ref, yaw_ref, armed, hold, ref_mode, lean_ref, thrust_ref, ctl_state,
        ctl_cfg, kh, kf, alloc, ctl_stuck, ctl_c, ctl_c_basis, ctl_w0_target, ctl_w0_trim,
        ctl_last_us, ctl_out, ctl_x):
    """``periods`` control periods of every vehicle from ``now0_us`` (see the module docstring).

    The arrays are those of the Python objects (plant, sensors, estimator, detector,
    controller), updated in place; ``normals`` (periods, N, 12) and ``act_normals`` (periods, N,
    5) are this chunk's unit normals; ``*_last_us`` the objects' last update times (−1: none yet,
    the nominal period then). Returns nothing: after it the objects' clocks are advanced by the
    caller (:meth:`FusedBatchLoop.run`).
    """
    n_total = states.shape[0]
    block = pl.LANES
    n_blocks = (n_total + block - 1) // block
    g_t = gains_t.shape[0]
    g_r = gains_r.shape[0]
    period_us = div * dt_us
    for b in numba.prange(n_blocks):
        b0 = b * block
        b1 = min(b0 + block, n_total)
        m = b1 - b0
        st = states[b0:b1]
        u = inputs[b0:b1]
        pp = pparams[b0:b1]
        z_meas = meas[b0:b1]
        z_act = act_meas[b0:b1]
        e_out = est_out[b0:b1]
        c_out = ctl_out[b0:b1]
        f_out = fdi_out[b0:b1]
        pitch = np.empty((m, 4))
        amp = np.empty(m)
        # the block's plant in structure of arrays (model/plant.py, step_lanes_kernel): lanes
        # beyond the block's m vehicles copy its first vehicle (stepped, never read)
        L = pl.LANES
        sa = np.empty(pl.NX * L)
        sb = np.empty(pl.NX * L)
        uin = np.empty(pl.NU * L)
        par = np.empty(pl.NP * L)
        decay = np.empty(L)
        free_air = True
        for j in range(L):
            jj = j if j < m else 0
            for q in range(pl.NP):
                par[q * L + j] = pp[jj, q]
            for q in range(pl.NX):
                sa[q * L + j] = st[jj, q]
            if pp[jj, pl.P_GROUND] > 0.0:
                free_air = False
        pl.lane_decay(par, dt_s, decay)
        truth = sa.reshape((pl.NX, L)).T[:m]  # (m, NX) view: what the sensors measure
        work = np.empty(pl.NWORK)
        nxt = np.empty(pl.NX)
        if not free_air:  # the ground on: the scalar step, vehicle by vehicle, on st
            truth = st
        e_last = est_last_us
        c_last = ctl_last_us
        f_last = fdi_last_us
        for k in range(periods):
            now = now0_us + k * period_us
            # -- world: fault onsets (BatchPlant.set_fault_at), then the sensors
            inputs_moved = k == 0  # beyond the commands, which move every period
            for j in range(m):
                n = b0 + j
                if pending[n] and onset_us[n] <= now:
                    pending[n] = False
                    inputs_moved = True
                    i = fault_prop[n] - 1
                    tgt = fault_target[n]
                    angle = truth[j, 13 + i] if tgt != tgt else tgt  # a jam: where it is now
                    injected_angle[n] = angle
                    u[j, pl.U_STUCK_TARGET] = tgt
                    u[j, pl.U_STUCK] = float(i)
                    if oracle:  # the paper's setting: the onboard side is told at once
                        est_stuck[n] = i
                        est_c[n] = angle
                        ctl_stuck[n] = i
                        ctl_c[n] = angle
                        ctl_c_basis[n] = angle
                        ctl_w0_target[n] = omega0_rad_s
                        for q in range(3):
                            ctl_w0_trim[n, q] = 0.0
            measure_kernel(truth, normals[k, b0:b1], sigma, z_meas)
            # -- onboard: estimator (Estimator.update)
            dt_e = dt_ctl_s if e_last < 0 else min(max((now - e_last) * 1e-6, 0.0), 0.1)
            e_last = now
            ke = est_k0 + k
            filter_kernel(z_meas, fs[b0:b1], est_cmd[b0:b1], est_p,
                          gains_t[min(ke, g_t - 1)], gains_r[min(ke, g_r - 1)],
                          est_stuck[b0:b1], est_c[b0:b1], dt_e, e_out, euler[b0:b1])
            if has_fdi:
                actuator_kernel(truth, act_normals[k, b0:b1], act_k, act_sig, act_feedback, z_act)
                dt_f = (dt_ctl_s if f_last < 0
                        else min(max((now - f_last) * 1e-6, 1e-6), 0.1))
                f_last = now
                fdi_kernel(z_meas[:, _M_RATE0:_M_RATE0 + 3], z_meas[:, _M_VZ], e_out, z_act,
                           fdi_cmd[b0:b1], fdi_state[b0:b1], f_out, fdi_params, now, dt_f)
                for j in range(m):
                    n = b0 + j
                    o = f_out[j]
                    status = o.status
                    prop = o.prop if status == STATUS_ISOLATED else 0
                    c_hat = o.c_hat_rad
                    # BatchController.set_beliefs (a fixed ω0: the target does not move)
                    stuck = prop - 1
                    if stuck != ctl_stuck[n]:
                        if stuck < 0:  # back to healthy: hold the heading it has now
                            ctl_stuck[n] = -1
                            ctl_c[n] = 0.0
                            ctl_state[n, S_YAW] = 2.0 * math.atan2(e_out[j, 9], e_out[j, 6])
                        else:
                            ctl_stuck[n] = stuck
                            ctl_c[n] = c_hat
                        ctl_c_basis[n] = ctl_c[n]
                        ctl_w0_target[n] = omega0_rad_s
                        for q in range(3):
                            ctl_w0_trim[n, q] = 0.0
                    if stuck >= 0:
                        ctl_c[n] = _clip(c_hat, -asat, asat)
                    # Estimator.set_beliefs
                    est_stuck[n] = stuck
                    est_c[n] = c_hat if stuck >= 0 else 0.0
                    # the detector's bookkeeping (the Monte Carlo's, per vehicle)
                    injected = not pending[n]
                    if status != 0 and was[n] == 0:
                        if not injected:
                            false_alarms[n] += 1
                        elif detected[n] < 0:
                            detected[n] = now
                    if status == STATUS_ISOLATED and isolated[n] < 0 and injected:
                        isolated[n] = now
                    was[n] = status
            # -- onboard: the law (BatchController.update), the probe, the commands
            dt_c = dt_ctl_s if c_last < 0 else min(max((now - c_last) * 1e-6, 0.0), 0.1)
            c_last = now
            control_kernel(e_out, pos_ref[b0:b1], vel_ref[b0:b1], yaw_ref[b0:b1], armed[b0:b1],
                           hold[b0:b1], ref_mode[b0:b1], lean_ref[b0:b1], thrust_ref[b0:b1],
                           ctl_state[b0:b1], ctl_cfg, kh, kf, alloc, ctl_stuck[b0:b1],
                           ctl_c[b0:b1], ctl_w0_target[b0:b1], ctl_w0_trim[b0:b1], dt_c, c_out,
                           ctl_x[b0:b1])
            for j in range(m):
                for i in range(4):
                    pitch[j, i] = c_out[j, O_PITCH + i]
            if has_fdi:
                for j in range(m):
                    amp[j] = f_out[j].probe_rad
                probe_kernel(pitch, amp, asat)
            for j in range(m):
                n = b0 + j
                for i in range(4):
                    if has_fdi:
                        fdi_cmd[n, i] = pitch[j, i]
                    est_cmd[n, i] = pitch[j, i]
                    u[j, i] = pitch[j, i]
                u[j, pl.U_OMEGA0_CMD] = c_out[j, O_W0]
            # -- world: the plant's physics steps over the period
            if free_air:
                for q in range(pl.NU if inputs_moved else pl.U_OMEGA0_CMD + 1):
                    for j in range(L):
                        uin[q * L + j] = u[j if j < m else 0, q]
                for step in range(div):
                    if step % 2 == 0:
                        pl.step_lanes_kernel(sa, uin, par, decay, dt_s, sb)
                    else:
                        pl.step_lanes_kernel(sb, uin, par, decay, dt_s, sa)
                if div % 2 == 1:
                    sa[:] = sb
            else:
                for j in range(m):
                    for _ in range(div):
                        pl.step_kernel(st[j], u[j], pp[j], dt_s, nxt, work)
                        st[j, :] = nxt
        if free_air:
            for j in range(m):
                for q in range(pl.NX):
                    st[j, q] = sa[q * L + j]

def threads() -> int:
    """Threads of the fused loop: ``$CVPP_SITL_THREADS`` if set, else every core numba has.

    Unlike the plant's per-step parallel kernel (:func:`~cvpp_sitl.model.plant.batch_threads`,
    default 1: a parallel region of well under a millisecond per physics step waits for any
    descheduled thread), one call here is one parallel region per chunk of up to 256 control
    periods, ~0.1 s of work at N = 1,000, and the blocks are handed out one at a time, so a
    thread the machine takes away for a while delays the chunk by about one block, not by
    its whole share.
    """
    try:
        n = int(os.environ.get("CVPP_SITL_THREADS", "0"))
    except ValueError:
        n = 0
    return max(1, min(n, numba.config.NUMBA_NUM_THREADS)) if n > 0 else \
        numba.config.NUMBA_NUM_THREADS


def supported(plant, sensors, ctl, wind, act_sensors=None) -> str | None:
    """Why the fused loop cannot run this batch (None: it can)."""
    if wind is not None:
        return "wind (the wind model steps in Python between physics steps)"
    if plant._intermittent or any(f is not None and f.kind == "intermittent"
                                  for f in plant.faults):
        return "an intermittent fault"
    if isinstance(ctl.omega0_mode, str):
        return "the auto omega0 (its target is recomputed by analysis.py at each belief)"
    if sensors.rngs is not None or (act_sensors is not None and act_sensors.rngs is not None):
        return "per-vehicle noise streams"
    return None


class FusedBatchLoop:
    """The Monte Carlo's closed loop for N vehicles, one compiled call per chunk of periods.

    Built from the objects the Python loop steps (they keep their meaning: after :meth:`run`
    the plant's states and clock, the estimator's, detector's and controller's state and
    outputs are where the Python loop would have left them). ``faults`` per vehicle (FaultSpec,
    onset [µs]) with ``pending`` (N,) the ones not injected yet; ``bookkeeping`` the detector's
    (detected, isolated, false_alarms, was) arrays, updated in place.
    """

    def __init__(self, plant, sensors, est, ctl, *, faults, onset_us, pending, knowledge,
                 fdi=None, act_sensors=None, bookkeeping=None):
        self.plant, self.sensors, self.est, self.ctl = plant, sensors, est, ctl
        self.fdi, self.act = fdi, act_sensors
        self.oracle = knowledge == "oracle"
        n = plant.states.shape[0]
        self.n = n
        self.faults = faults
        self.onset_us = np.asarray(onset_us, dtype=np.int64)
        self.pending = pending
        self._prop = np.array([f.prop for f, _ in faults], dtype=np.int64)
        target = np.empty(n)
        for i, (f, _) in enumerate(faults):
            f.check_angle(plant.vehicle)  # what BatchPlant.set_fault_at checks at the onset
            if f.kind == "jam":
                target[i] = math.nan
            elif f.kind == "runaway" and f.angle_rad is None:
                target[i] = plant.vehicle.pitch_limit_rad  # hard-over (plant._resolve)
            else:
                target[i] = f.angle_rad
        self._target = target
        self.injected_angle = np.full(n, math.nan)
        self._pending_before = pending.copy()
        self._spare: dict = {}  # a second buffer of normals per sensor (see _prefetch)
        self.threads = threads()  # of the kernel (numba's threads; see threads())
        self._zeros5 = np.zeros((1, n, 5))
        if bookkeeping is None:
            bookkeeping = (np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64),
                           np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))
        self.detected, self.isolated, self.false_alarms, self.was = bookkeeping
        self._target_pos = np.zeros((n, 3))
        self._zero3 = np.zeros((n, 3))
        self._yaw = np.full(n, math.nan)
        self._armed = np.ones(n, dtype=np.bool_)

    @staticmethod
    def _normals(sensor, periods: int, attr_k: str, noise_on: bool):
        """The next ``periods`` samples of the sensor's unit normals, drawn as its ``sample``
        does (a new block of ``sensor._block`` samples from its generator when one is used
        up)."""
        k = getattr(sensor, attr_k)
        if k >= sensor._block:
            if noise_on:
                sensor.rng.standard_normal(out=sensor._normals)
            k = 0
        periods = min(periods, sensor._block - k)
        setattr(sensor, attr_k, k + periods)
        return sensor._normals[k:k + periods], periods

    def _prefetch(self, sensors: list) -> list:
        """Draw each sensor's next block of normals into a spare buffer on a thread of its own
        while the kernel runs (numpy's fill releases the GIL, and so does the kernel): the same
        generator, the same block, the same order as ``sample``, only earlier. Returns the
        threads with their buffers, for :meth:`_swap`."""
        out = []
        for sensor, attr_k in sensors:
            spare = self._spare.get(id(sensor))
            if spare is None:
                spare = self._spare[id(sensor)] = np.empty_like(sensor._normals)
            t = threading.Thread(target=sensor.rng.standard_normal, kwargs={"out": spare})
            t.start()
            out.append((sensor, attr_k, t, spare))
        return out

    def draw_first_blocks(self) -> None:
        """Draw the state and actuator sensors' first blocks of normals side by side (the
        actuators' on a thread), before the first period (run by the Python loop) would draw
        them one after the other: the same generators and blocks, so the same numbers."""
        act = self.act
        if not (self.sensors._k >= self.sensors._block and self.sensors.noise.enabled
                and act is not None and act.noise_on and act._i >= act._block):
            return
        t = threading.Thread(target=act.rng.standard_normal, kwargs={"out": act._normals})
        t.start()
        self.sensors.rng.standard_normal(out=self.sensors._normals)
        t.join()
        self.sensors._k = 0
        act._i = 0

    def _swap(self, fetched: list) -> None:
        for sensor, attr_k, t, spare in fetched:
            t.join()
            self._spare[id(sensor)] = sensor._normals
            sensor._normals = spare
            setattr(sensor, attr_k, 0)  # a fresh block, none of it used

    def run(self, periods: int) -> int:
        """Up to ``periods`` control periods (a chunk ends where a block of normals does);
        returns how many ran."""
        plant, est, ctl, fdi, act = self.plant, self.est, self.ctl, self.fdi, self.act
        k_s = self.sensors._k if self.sensors._k < self.sensors._block else 0
        todo = min(periods, self.sensors._block - k_s)
        if act is not None:
            k_a = act._i if act._i < act._block else 0
            todo = min(todo, act._block - k_a)
        normals, todo = self._normals(self.sensors, todo, "_k", self.sensors.noise.enabled)
        if act is not None:
            act_normals, _ = self._normals(act, todo, "_i", act.noise_on)
        else:
            act_normals = self._zeros5
        # the next blocks, drawn while this chunk runs when it ends a block and more will run
        ahead = []
        if todo < periods and self.sensors._k >= self.sensors._block:
            if self.sensors.noise.enabled:
                ahead.append((self.sensors, "_k"))
            if act is not None and act.noise_on and act._i >= act._block:
                ahead.append((act, "_i"))
        if ctl._reset_yaw_pending:
            raise RuntimeError("the controller's pending heading reset belongs to the Python "
                               "loop's first update")
        div = plant.sim.control_divider
        has_fdi = fdi is not None
        fdi_args = ((act.meas, fdi._cmd, fdi.state, fdi.out, fdi._params, act._k, act._sig,
                     bool(act.params.servo_feedback))
                    if has_fdi else (np.zeros((self.n, 5)), np.zeros((self.n, 4)), None, None,
                                     None, np.zeros(3), np.zeros(2), False))
        act_meas, fdi_cmd, fdi_state, fdi_out, fdi_params, act_k, act_sig, act_fb = fdi_args
        if not has_fdi:  # typed placeholders (never read without the detector)
            from cvpp_sitl.control.fdi import OUT_DTYPE, PARAMS_DTYPE, STATE_DTYPE

            fdi_state = np.zeros(self.n, dtype=STATE_DTYPE)
            fdi_out = np.zeros(self.n, dtype=OUT_DTYPE)
            fdi_params = np.zeros(1, dtype=PARAMS_DTYPE)
        g = ctl.gains
        fetched = self._prefetch(ahead)
        # (set here, at every call: BatchPlant.step, which the first period runs, sets its own)
        numba.set_num_threads(self.threads)
        chunksize = numba.set_parallel_chunksize(1)  # blocks handed out one at a time
        try:
            closed_loop_kernel(
                todo, plant.now_us, div, plant.dt_us, plant.dt_s, est.dt_s, self.oracle, has_fdi,
                float(ctl.omega0_mode), plant.vehicle.pitch_limit_rad,
                plant.states, plant.inputs, plant.params, normals, self.sensors._sigma, act_normals,
                act_k, act_sig, act_fb, self.onset_us, self.pending, self._prop, self._target,
                self.injected_angle,
                self.sensors.meas, est._fs, est._cmd, est._p, est._gains_translation,
                est._gains_rotation, est._k, -1 if est._last_us is None else est._last_us,
                est._stuck, est._c, est.est, est.euler,
                act_meas, fdi_cmd, fdi_state, fdi_out, fdi_params,
                -1 if not has_fdi or fdi._last_us is None else fdi._last_us,
                self.detected, self.isolated, self.false_alarms, self.was,
                self._target_pos, self._zero3, self._yaw, self._armed, ctl._no_hold, ctl._ref_mode,
                ctl._lean_ref, ctl._thrust_ref, ctl.state, ctl._cfg, g.k_healthy, g.k_fault,
                ctl._alloc, ctl._stuck, ctl._c, ctl._c_basis, ctl._w0_target, ctl._w0_trim,
                -1 if ctl._last_us is None else ctl._last_us, ctl.out, ctl._x)
        finally:
            numba.set_parallel_chunksize(chunksize)
        self._swap(fetched)
        # the objects' clocks and counters, as the Python loop leaves them
        last = plant.now_us + (todo - 1) * div * plant.dt_us
        est._last_us = last
        est._k += todo
        ctl._last_us = last
        if has_fdi:
            fdi._last_us = last
        plant.now_us += todo * div * plant.dt_us
        # the plant's record of the faults injected in this chunk (angles resolved)
        for i in np.flatnonzero(self._pending_before & ~self.pending):
            from dataclasses import replace

            f = self.faults[i][0]
            plant.faults[i] = replace(f, angle_rad=float(self.injected_angle[i]))
        self._pending_before[:] = self.pending
        return todo
