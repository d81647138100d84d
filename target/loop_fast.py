"""The virtual clock's batch of ordinary move ticks, compiled with numba (loop process).

On the virtual clock the loop process spends ~4 µs of Python per tick, most of it
in the glue between the shaper, the controller, the safety checks and the sim
kernel. :func:`run_batch` runs up to a batch of *ordinary* ticks of a move in
one compiled call: the same arithmetic as :meth:`target.loop.Loop.tick` in the
same order (IEEE, no fastmath), so the samples are bit-identical (tested
against the in-process loop). It stops *before* any tick that is not ordinary
and leaves that tick to the Python loop, which then does everything a tick
does (trip, end of move, events):

- a sensor reading that is not finite, the driver's ``ok`` cleared, a measured
  speed over a limit, the base outside travel, a following error over its
  limit, a stuck accelerometer, a non-finite output (every safety check);
- the tick at which the move ends or the host's watchdog deadline falls;
- and after a tick whose sim kernel raised a flag (over-speed bit, the noise
  block used up), the batch ends so that Python handles the flag.

Nothing of the tick it stopped before is changed. Ordinary means: the virtual
clock, ACTIVE, a move in progress that is not stopping and not an open-loop
step, the simulated stage's driver enabled. Anything else: :func:`batch`
returns 0 and the Python tick runs.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numba
import numpy as np

from common.profiles import _Piecewise
from common.wire import FLAG_BITS, SAMPLE_DTYPE
from target import sim_kernel

__all__ = ["batch", "run_batch", "warm_up"]

_F_MOVING = FLAG_BITS["moving"]
_F_SHAPED = FLAG_BITS["shaped"]
_F_SAT = FLAG_BITS["saturated"]
_F_AMP = FLAG_BITS["amp_enabled"]
_F_REC = FLAG_BITS["recording"]
_advance = sim_kernel.advance

# state vector of run_batch (float64): index constants
S_PREV_BASE = 0  # safety: previous base [m]
S_VELOCITY = 1  # safety: last velocity estimate [m/s]
S_ACCEL_PREV = 2  # safety: last accelerometer reading [V]
S_ACCEL_SAME = 3  # safety: repeats of it
S_BASE = 4  # sensors at the start of the next tick: base [m]
S_ACCEL = 5  # accelerometer [V]
S_TIP = 6  # tip (truth) [m]
S_BASE_TRUE = 7  # base (truth) [m]
S_SHEAD = 8  # shaper head index
S_SAT = 9  # controller saturated (0/1)
S_UNSAT = 10  # controller's last unsaturated output [V]
S_U = 11  # last output [V]
S_REF_RAW = 12  # last raw reference [m]
S_KFLAGS = 13  # the sim kernel's flags of the last tick
S_OUT = 14  # 8: the sim kernel's other outputs of the last tick
N_STATE = 22

# parameters (float64)
P_PERIOD = 0
P_INV_PERIOD = 1
P_V_ENC = 2
P_V_MAX = 3
P_T_MIN = 4
P_T_MAX = 5
P_F_MAX = 6
P_ACCEL_SAME_MAX = 7  # -1: off
P_U_MAX = 8  # safety clamp [V]
P_CTL_LIM = 9  # controller output limit [V]
P_ANTI_WINDUP = 10
P_ARRIVE_S = 11
P_END_S = 12
P_HOST_DEADLINE_S = 13
P_SHAPED = 14
P_HOLD = 15  # 1: holding ticks (no move: no accelerometer check, not recorded)
N_PARAMS = 16


@numba.njit(cache=True)
def run_batch(n, seq0, tick0, start_tick, refs, p, st, taps_k, taps_a, sbuf, cb, ca, cz, plant,
              out_f, out_flags):  # fmt: skip  # pragma: no cover - compiled; tested end to end
    """Run up to ``n`` ordinary ticks; return how many ran (see the module docstring).

    ``refs[i]``: the raw reference of tick ``seq0 + i``; ``p``: parameters, ``st``:
    state (both by the index constants); ``sbuf``/``taps_*``: the shaper's history
    and taps; ``cb``/``ca``/``cz``: the controller's numerator, denominator and
    state; ``plant``: the sim kernel's buffer. Outputs per tick in ``out_f`` rows
    (t_s, ref_raw, ref, base, accel, u, err, tip, base_true) and ``out_flags``.
    """
    period = p[P_PERIOD]
    inv_period = p[P_INV_PERIOD]
    v_enc = p[P_V_ENC]
    v_max = p[P_V_MAX]
    t_min = p[P_T_MIN]
    t_max = p[P_T_MAX]
    f_max = p[P_F_MAX]
    same_max = int(p[P_ACCEL_SAME_MAX])
    u_max = p[P_U_MAX]
    lim = p[P_CTL_LIM]
    anti_windup = p[P_ANTI_WINDUP] != 0.0
    arrive_s = p[P_ARRIVE_S]
    end_s = p[P_END_S]
    host_deadline_s = p[P_HOST_DEADLINE_S]
    shaped = p[P_SHAPED] != 0.0
    hold = p[P_HOLD] != 0.0
    size = sbuf.size
    ntaps = taps_k.size
    nz = cz.size
    znew = np.empty(nz)
    done = 0
    for i in range(n):
        seq = seq0 + i
        t_s = (tick0 + i) * period
        base = st[S_BASE]
        accel = st[S_ACCEL]
        # --- checks that need no state change (Safety.check_sensors); else Python ticks
        if not (math.isfinite(base) and math.isfinite(accel)):
            break
        prev = st[S_PREV_BASE]
        if prev != prev:
            break
        v = (base - prev) * inv_period
        speed = v if v >= 0.0 else -v
        if speed > v_enc or speed > v_max:
            break
        if base < t_min or base > t_max:
            break
        if t_s >= host_deadline_s:
            break
        rel = (seq - start_tick) * period
        if rel >= end_s:
            break
        ref_raw = refs[i]
        flags = _F_MOVING if rel < arrive_s else 0
        # --- shaper (ShaperStepper.step), committed only if the tick is ordinary
        h = int(st[S_SHEAD]) + 1
        old = 0.0
        if shaped:
            if h == size:
                h = 0
            old = sbuf[h]
            sbuf[h] = ref_raw
            y = 0.0
            for j in range(ntaps):
                idx = h - taps_k[j]
                if idx < 0:
                    idx += size
                y = y + taps_a[j] * sbuf[idx]
            ref = y
            flags |= _F_SHAPED
        else:
            ref = ref_raw
        err = ref - base
        # --- controller (ControllerStepper.step)
        yc = cb[0] * err + cz[0] if nz else cb[0] * err
        if yc > lim:
            uc = lim
            sat = True
        elif yc < -lim:
            uc = -lim
            sat = True
        else:
            uc = yc
            sat = False
        if nz:
            fb = uc if anti_windup else yc
            if nz == 1:
                znew[0] = cb[1] * err - ca[1] * fb
            else:
                for k in range(nz - 1):
                    znew[k] = cz[k + 1] + cb[k + 1] * err - ca[k + 1] * fb
                znew[nz - 1] = cb[nz] * err - ca[nz] * fb
        # --- Safety.clamp, check_following, check_accel
        u = uc
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        if u != uc or sat:
            flags |= _F_SAT
        stuck = False
        same = int(st[S_ACCEL_SAME])
        if hold:
            pass  # Safety.check_accel runs during a move only
        elif accel != st[S_ACCEL_PREV]:
            same = 0
        else:
            same += 1
            stuck = same == same_max
        if err > f_max or err < -f_max or stuck or u != u:
            if shaped:
                sbuf[h] = old  # not this tick: Python runs it
            break
        # --- the tick is ordinary: commit
        st[S_PREV_BASE] = base
        st[S_VELOCITY] = v
        if not hold:
            st[S_ACCEL_PREV] = accel
            st[S_ACCEL_SAME] = same
        if shaped:
            st[S_SHEAD] = h
        for k in range(nz):
            cz[k] = znew[k]
        st[S_SAT] = 1.0 if sat else 0.0
        st[S_UNSAT] = yc
        st[S_U] = u
        st[S_REF_RAW] = ref_raw
        flags |= _F_AMP if hold else _F_AMP | _F_REC
        tip = st[S_TIP]
        base_true = st[S_BASE_TRUE]
        # Driver.write: the amplifier is enabled and u is finite here
        r = _advance(plant, u, 2)
        st[S_BASE] = r[0]
        st[S_ACCEL] = r[1]
        st[S_TIP] = r[2]
        st[S_BASE_TRUE] = r[3]
        st[S_OUT] = r[4]
        st[S_OUT + 1] = r[5]
        st[S_OUT + 2] = r[6]
        st[S_OUT + 3] = r[7]
        st[S_KFLAGS] = r[8]
        out_f[i, 0] = t_s
        out_f[i, 1] = ref_raw
        out_f[i, 2] = ref
        out_f[i, 3] = base
        out_f[i, 4] = accel
        out_f[i, 5] = u
        out_f[i, 6] = err
        out_f[i, 7] = tip
        out_f[i, 8] = base_true
        out_flags[i] = flags
        done = i + 1
        if r[8] != 0.0:
            break  # a kernel flag: Python handles it before the next tick
    return done


class _Buffers:
    """Per-loop scratch arrays (allocated once)."""

    def __init__(self, nmax: int) -> None:
        self.nmax = nmax
        self.p = np.zeros(N_PARAMS)
        self.st = np.zeros(N_STATE)
        self.refs = np.zeros(nmax)
        self.out_f = np.zeros((nmax, 9))
        self.out_flags = np.zeros(nmax, dtype=np.int64)
        self.rec = np.zeros(nmax, SAMPLE_DTYPE)
        self.shaper_key: Any = None
        self.taps_k = np.zeros(0, dtype=np.int64)
        self.taps_a = np.zeros(0)


def _ordinary(loop: Any) -> bool:
    mv = loop.move
    if mv is None or mv.stopping or mv.open_loop is not None or loop._overrun_flag:
        return False
    if not loop.recording:
        return False
    if loop.lifecycle.state.value != "ACTIVE" or not loop.amp_enabled or not loop.virtual:
        return False
    d = loop.driver
    plant = getattr(d, "plant", None)
    if plant is None or not getattr(d, "_enabled", False) or not getattr(d, "_is_open", False):
        return False
    ctl = loop.active.controller
    return hasattr(ctl, "_z") and hasattr(plant, "_b")


def _references(position_at: Any, k0: int, n: int, period_s: float, out: np.ndarray) -> None:
    """``out[i] = position_at((k0 + i) * period_s)`` for ``i < n``: the raw references.

    A piecewise profile's own (ramp, trapezoid, S-curve, hold) is evaluated for all
    ``n`` times at once (``_Piecewise._positions``: the same IEEE operations in the
    same order as ``position_at``, so the same values, tested); anything else (a
    chirp, a stop's hold) one call per tick.
    """
    prof = getattr(position_at, "__self__", None)
    if isinstance(prof, _Piecewise) and position_at.__func__ is _Piecewise.position_at:
        t_s = np.arange(k0, k0 + n, dtype=np.int64).astype(np.float64) * period_s
        out[:n] = prof._positions(t_s)
        return
    for i in range(n):
        out[i] = position_at((k0 + i) * period_s)


def fill_params(
    p: np.ndarray, period_s: float, safety: Any, ctl: Any, mv: Any, shaped: bool
) -> None:
    """The kernel's parameters (``P_*`` of ``p``) from the loop's period [s], its safety
    layer, the controller stepper and the move (for :func:`batch` and ``target.loop_rt``).

    ``mv`` None: holding ticks (``target.loop_rt``): no end, no watchdog deadline, never
    moving (``P_ARRIVE_S`` -inf), not shaped, no accelerometer check, not recorded."""
    p[P_PERIOD] = period_s
    p[P_INV_PERIOD] = safety.inv_period
    p[P_V_ENC] = safety._v_enc
    p[P_V_MAX] = safety._v_max
    p[P_T_MIN] = safety._t_min
    p[P_T_MAX] = safety._t_max
    p[P_F_MAX] = safety._f_max
    p[P_ACCEL_SAME_MAX] = safety._accel_same_max
    p[P_U_MAX] = safety._u_max
    p[P_CTL_LIM] = ctl.output_limit_v
    p[P_ANTI_WINDUP] = 1.0 if ctl.anti_windup else 0.0
    if mv is None:
        p[P_ARRIVE_S] = -math.inf
        p[P_END_S] = math.inf
        p[P_HOST_DEADLINE_S] = math.inf
        p[P_SHAPED] = 0.0
        p[P_HOLD] = 1.0
        return
    p[P_ARRIVE_S] = mv.arrive_s
    p[P_END_S] = mv.end_s
    p[P_HOST_DEADLINE_S] = mv.host_deadline_s
    p[P_SHAPED] = 1.0 if shaped else 0.0
    p[P_HOLD] = 0.0


def fill_safety_state(st: np.ndarray, safety: Any) -> None:
    """The safety layer's part of the kernel's state (``S_*`` of ``st``)."""
    st[S_PREV_BASE] = safety._prev_base_m
    st[S_VELOCITY] = safety.velocity_m_s
    st[S_ACCEL_PREV] = safety._accel_prev
    st[S_ACCEL_SAME] = safety._accel_same


def batch(loop: Any, nmax: int, records: np.ndarray) -> int:
    """Run up to ``nmax`` ordinary ticks of ``loop`` (a :class:`target.loop.Loop` on the
    virtual clock) into ``records`` (the ring as :data:`SAMPLE_DTYPE`); 0 if not ordinary.

    Everything the Python tick keeps is kept: the shaper's and controller's state,
    the safety's estimates, the plant's outputs, the loop's counters and statistics.
    """
    if nmax <= 0 or not _ordinary(loop):
        return 0
    t0 = time.perf_counter()
    buf: _Buffers | None = getattr(loop, "_fast_buffers", None)
    if buf is None or buf.nmax < nmax:
        buf = _Buffers(max(nmax, 1024))
        loop._fast_buffers = buf
    mv = loop.move
    active = loop.active
    ctl = active.controller
    shaper = active.shaper if mv.shaped else None
    safety = loop.safety
    plant = loop.driver.plant
    sensors = loop.driver.read()
    if not sensors.ok:
        return 0
    seq0 = loop.written
    clock = loop.clock
    period = loop.period_s
    # the raw references of the batch
    refs = buf.refs
    start_tick = mv.start_tick
    _references(mv.position_at, seq0 - start_tick, nmax, period, refs)
    p = buf.p
    fill_params(p, period, safety, ctl, mv, shaper is not None)
    st = buf.st
    fill_safety_state(st, safety)
    st[S_BASE] = sensors.base_m
    st[S_ACCEL] = sensors.accel_v
    st[S_TIP] = sensors.tip_m
    st[S_BASE_TRUE] = sensors.base_true_m
    if shaper is not None:
        if buf.shaper_key is not shaper:
            buf.taps_k = np.array([k for k, _ in shaper._pairs], dtype=np.int64)
            buf.taps_a = np.array([a for _, a in shaper._pairs], dtype=np.float64)
            buf.shaper_key = shaper
        sbuf = np.array(shaper._buf, dtype=np.float64)
        st[S_SHEAD] = shaper._head
        taps_k, taps_a = buf.taps_k, buf.taps_a
    else:
        sbuf = np.zeros(1)
        st[S_SHEAD] = 0
        taps_k, taps_a = buf.taps_k[:0], buf.taps_a[:0]
    cb = np.array(ctl._b, dtype=np.float64)
    ca = np.array(ctl._a, dtype=np.float64) if ctl._n else np.zeros(1)
    cz = np.array(ctl._z[: ctl._n], dtype=np.float64)
    st[S_KFLAGS] = 0.0
    done = run_batch(nmax, seq0, clock.tick + 1, start_tick, refs, p, st, taps_k, taps_a,
                     sbuf, cb, ca, cz, plant._b, buf.out_f, buf.out_flags)  # fmt: skip
    if done == 0:
        return 0
    # --- write back what the Python tick keeps
    safety._prev_base_m = float(st[S_PREV_BASE])
    safety.velocity_m_s = float(st[S_VELOCITY])
    safety._accel_prev = float(st[S_ACCEL_PREV])
    safety._accel_same = int(st[S_ACCEL_SAME])
    if shaper is not None:
        shaper._buf[:] = sbuf.tolist()
        shaper._head = int(st[S_SHEAD])
    z = ctl._z
    for k, v in enumerate(cz.tolist()):
        z[k] = v
    ctl.saturated = bool(st[S_SAT])
    ctl.last_unsat_v = float(st[S_UNSAT])
    plant.base_m = float(st[S_BASE])
    plant.accel_v = float(st[S_ACCEL])
    plant.tip_m = float(st[S_TIP])
    plant.base_true_m = float(st[S_BASE_TRUE])
    plant.tip_accel_m_s2 = float(st[S_OUT])
    plant.base_velocity_m_s = float(st[S_OUT + 1])
    plant.u_applied_v = float(st[S_OUT + 2])
    plant.t_s = float(st[S_OUT + 3])
    kflags = float(st[S_KFLAGS])
    if kflags:
        plant._on_flags(kflags)
    out = buf.out_f
    rec = buf.rec[:done]
    rec["seq"] = np.arange(seq0, seq0 + done, dtype=np.uint64)
    for j, name in enumerate(("t_s", "ref_raw_m", "ref_m", "base_m", "accel_v", "u_v", "err_m",
                              "tip_m", "base_true_m")):  # fmt: skip
        rec[name] = out[:done, j]
    rec["tet_us"] = 0.0
    rec["late_us"] = 0.0
    rec["flags"] = buf.out_flags[:done]
    n_slots = len(records)
    i = seq0 % n_slots
    first = min(done, n_slots - i)
    records[i : i + first] = rec[:first]
    if first < done:
        records[: done - first] = rec[first:]
    last = done - 1
    loop.t_s = float(out[last, 0])
    loop.base_m = float(out[last, 3])
    loop.u_v = float(st[S_U])
    mv.prev_raw_m = float(st[S_REF_RAW])
    clock.tick += done
    loop.written = seq0 + done
    loop._sample_seq = seq0 + last
    # statistics as the Python tick keeps them: every tick counted, the TET of every
    # 16th (here the batch's mean per tick)
    stats = loop.stats
    timed = (seq0 + done + 15) // 16 - (seq0 + 15) // 16  # seqs of the batch that are 0 mod 16
    stats.ticks += done - timed
    if timed:
        tet_us = (time.perf_counter() - t0) / done * 1e6
        for _ in range(timed):
            stats.add_tet(tet_us)
    return done


def warm_up() -> None:
    """Compile (or load from numba's cache) :func:`run_batch` before the first move."""
    buf = _Buffers(1)
    z = np.zeros(1)
    run_batch(0, 0, 0, 0, buf.refs, buf.p, buf.st, np.zeros(1, dtype=np.int64), z, z.copy(),
              z.copy(), z.copy(), z.copy(), np.zeros(sim_kernel.BUFFER_SIZE), buf.out_f,
              buf.out_flags)  # fmt: skip
