"""The real-time clock's ordinary tick (of a move, or holding), compiled: one numba call
per tick (both layouts).

On the real-time clock the Python tick (:meth:`target.loop.Loop._tick_body`) costs
~2 µs when its code and data are in the CPU's caches, but the loop sleeps ~0.8 ms
of every period while other processes run, and a tick that starts with cold caches
took 25-40 µs of TET (median, on the shared 2-core VM): it touches a few hundred
Python objects (the loop, the move, the safety layer, the steppers, the driver and
its sensors, the plant) spread over the heap. :func:`rt_tick` does the ordinary
tick of a move on a few contiguous arrays instead: the safety checks, shaper,
controller, clamp, the sim kernel's step and the sample written into the ring,
with :func:`target.loop_fast.run_batch` for one tick, so the arithmetic is the
same as the Python tick's in the same order (IEEE, no fastmath) and the samples
are bit-identical (tested against the Python tick, ``tests/target/test_loop_rt.py``).
The profile's reference stays Python (``position_at``, one call).

The stage holding still is ordinary too (ACTIVE, no move, not recording: the
reference is ``hold_m``, no shaper, no accelerometer check, the sample not
recorded; ``loop_fast.P_HOLD``), so an idle target's ticks run compiled as well.
Measured on the shared 2-core VM (load 8-13), two idle stacks side by side
(``spin_us: 0``, split layout) over the same 10 s windows, against the code
that held in Python: the loop process 6.6 against 8.6 % of a core (median of 8
windows, ratio 0.77, range 0.68-0.97; the bare 1 kHz wait alone costs ~4 %), and
a holding tick's TET (``bench_loop``, ``LSCTL_BENCH_LOOP_PHASE=hold``) p50 4-6
against 16-22 µs, p99 26-40 against 63-176 µs.

While a move is ordinary (ACTIVE, not stopping, no open-loop step, recording, the
simulated stage's driver enabled), or the stage holds, the loop keeps the tick's
state in these arrays (:meth:`RtFast.enter`, after a tick); it is written back to
the Python objects (:meth:`RtFast.exit`) before anything else looks at or changes
it: a command, a move's start, a deploy, a stop, a trip, a host's presence, and
before any tick that is not ordinary (the kernel returns 0 and changes nothing;
the Python tick then runs it: trips, the end of the move, the watchdog's deadline,
the end of a run's recording) or after a tick whose sim kernel raised a flag.
``LSCTL_LOOP_FAST=0`` turns it off, as the virtual clock's batch.

The kernel is called through its compiled entry point for the argument types
fixed at :meth:`RtFast.__init__` (~0.4 µs less per call than numba's dispatcher,
which types every argument again, a structured array slowly).
"""

from __future__ import annotations

import struct
from typing import Any

import numba
import numpy as np

from common.wire import SAMPLE_DTYPE
from target import loop_fast
from target.drivers.sim import SimDriver
from target.loop_fast import (
    N_PARAMS,
    N_STATE,
    S_ACCEL,
    S_ACCEL_PREV,
    S_ACCEL_SAME,
    S_BASE,
    S_BASE_TRUE,
    S_KFLAGS,
    S_OUT,
    S_PREV_BASE,
    S_REF_RAW,
    S_SAT,
    S_SHEAD,
    S_TIP,
    S_U,
    S_UNSAT,
    S_VELOCITY,
)
from target.sim_plant import SimPlant

__all__ = ["RtFast", "rt_tick"]

_run_batch = loop_fast.run_batch

# ki (int64): the layout of f and the integer state
K_START_TICK = 0  # the move's first tick (seq)
K_MASK = 1  # ring slots - 1
K_CB = 2  # offset in f of the controller's numerator
K_NB = 3
K_CA = 4  # denominator (padded to >= 1)
K_NA = 5
K_CZ = 6  # controller state
K_NZ = 7
K_TA = 8  # shaper tap amplitudes (padded to >= 1)
K_NT = 9
K_SB = 10  # shaper history buffer (padded to >= 1)
K_SIZE = 11
K_OUT = 12  # 9 outputs of the tick (run_batch's out_f row)
K_REFS = 13  # 1: the tick's raw reference
K_FLAGS_OUT = 14  # run_batch's out_flags (1)
N_K = 15  # the shaper's tap delays follow
_TET_OFFSET = SAMPLE_DTYPE.fields["tet_us"][1]
_NOISE = loop_fast.sim_kernel.NOISE
_NOISE_I = loop_fast.sim_kernel.NOISE_I
_PLANT_HEAD = loop_fast.sim_kernel.NOISE


@numba.njit(cache=True)
def rt_tick(f, ki, plant, ring, ref_raw, seq, tick, late_us, flags_in, dry):  # pragma: no cover
    """One ordinary tick into ring slot ``seq & mask``; 0 if it is not ordinary.

    ``f``/``ki``: parameters, state, steppers and scratch (offsets in ``ki``, see the
    ``K_*`` constants); ``plant``: the sim kernel's buffer; ``ring``: the sample ring
    as :data:`SAMPLE_DTYPE` records. Returns 1 (done), 2 (done, and the sim kernel
    raised a flag: leave the compiled path before the next tick) or 0 (nothing
    changed: the Python tick runs this one). ``tet_us`` is left 0 for the caller.
    ``dry`` non-zero: change nothing, only read what the tick will read (the state,
    the steppers, the plant's buffer, the ring slot) and return -1: called before the
    deadline, it brings all of that (and this call's own path) into the CPU's caches.
    """
    if dry:
        acc = 0.0
        for j in range(f.size):
            acc += f[j]
        for j in range(_PLANT_HEAD):  # the plant's constants and state, not its noise
            acc += plant[j]
        j = _NOISE + int(plant[_NOISE_I])  # the next noise sample
        if j < plant.size:
            acc += plant[j]
        acc += ring[seq & ki[K_MASK]].t_s + ki[K_NT]
        return -1 if acc == acc or acc != acc else -2
    p = f[:N_PARAMS]
    st = f[N_PARAMS : N_PARAMS + N_STATE]
    cb = f[ki[K_CB] : ki[K_CB] + ki[K_NB]]
    ca = f[ki[K_CA] : ki[K_CA] + ki[K_NA]]
    cz = f[ki[K_CZ] : ki[K_CZ] + ki[K_NZ]]
    taps_a = f[ki[K_TA] : ki[K_TA] + ki[K_NT]]
    sbuf = f[ki[K_SB] : ki[K_SB] + ki[K_SIZE]]
    o = ki[K_OUT]
    out_f = f[o : o + 9].reshape((1, 9))
    refs = f[ki[K_REFS] : ki[K_REFS] + 1]
    refs[0] = ref_raw
    out_flags = ki[K_FLAGS_OUT : K_FLAGS_OUT + 1]
    taps_k = ki[N_K : N_K + ki[K_NT]]
    done = _run_batch(1, seq, tick, ki[K_START_TICK], refs, p, st, taps_k, taps_a, sbuf,
                      cb, ca, cz, plant, out_f, out_flags)  # fmt: skip
    if done == 0:
        return 0
    r = ring[seq & ki[K_MASK]]
    r.seq = seq
    r.t_s = out_f[0, 0]
    r.ref_raw_m = out_f[0, 1]
    r.ref_m = out_f[0, 2]
    r.base_m = out_f[0, 3]
    r.accel_v = out_f[0, 4]
    r.u_v = out_f[0, 5]
    r.err_m = out_f[0, 6]
    r.tet_us = 0.0
    r.late_us = late_us
    r.flags = out_flags[0] | flags_in
    r.tip_m = out_f[0, 7]
    r.base_true_m = out_f[0, 8]
    return 2 if st[S_KFLAGS] != 0.0 else 1


def _ordinary(loop: Any) -> bool:
    """Whether ``loop`` can tick compiled from now on (see the module docstring): an
    ordinary move, or holding (no move, not recording)."""
    mv = loop.move
    if mv is None:
        if loop.recording:
            return False  # a run's tail: the Python tick ends it (run_end)
    elif mv.stopping or mv.open_loop is not None or not loop.recording:
        return False
    if loop.lifecycle.state.value != "ACTIVE" or not loop.amp_enabled or loop.virtual:
        return False
    d = loop.driver
    # exactly the simulated stage: a subclass may read or write otherwise than the kernel
    if type(d) is not SimDriver or type(d.plant) is not SimPlant:
        return False
    plant = d.plant
    if not d._enabled or not d._is_open:
        return False
    if not getattr(plant, "ok", False) or not hasattr(plant, "_b"):
        return False  # the plant's own flag: the sensors object is the last tick's copy
    ctl = loop.active.controller
    if not hasattr(ctl, "_z"):
        return False
    return mv is None or not mv.shaped or hasattr(loop.active.shaper, "_pairs")


class RtFast:
    """The compiled path of one loop: its arrays, entered and left between ticks.

    Parameters
    ----------
    ring : numpy.ndarray
        The loop's sample ring as :data:`SAMPLE_DTYPE` records (writable).
    ring_buf : bytearray or memoryview
        The same memory as bytes (``tet_us`` is packed into it after the kernel).
    """

    def __init__(self, ring: np.ndarray, ring_buf: Any) -> None:
        self.ring = ring
        self.ring_buf = ring_buf
        self.pack_tet = struct.Struct("<f").pack_into
        self.tet_offset = _TET_OFFSET
        self.f = np.zeros(0)
        self.ki = np.zeros(0, dtype=np.int64)
        self.plant = np.zeros(0)
        self.step: Any = None
        self._fit(1, 1, 1, 1, 1)
        self.plant = np.zeros(loop_fast.sim_kernel.BUFFER_SIZE)
        self.step = _entry_point(
            (self.f, self.ki, self.plant, ring, 0.0, 0, 0, 0.0, 0, 0)
        )  # compiled (or loaded from numba's cache) now, not at the first move
        self.shaper: Any = None
        self.mv: Any = None  # the move ticking compiled; None: holding at hold_m
        self.hold_m = 0.0  # [m]
        self.primed_seq = -1  # the seq whose raw reference primed_ref [m] is
        self.primed_ref = 0.0

    def _fit(self, nb: int, na: int, nz: int, nt: int, size: int) -> None:
        """Size ``f`` and ``ki`` for the steppers (reallocated only when they grow; the
        types, and so the entry point, stay)."""
        cb = N_PARAMS + N_STATE
        ca = cb + nb
        cz = ca + na
        ta = cz + max(nz, 1)
        sb = ta + nt
        out = sb + size
        refs = out + 9
        total = refs + 1
        if self.f.size < total:
            self.f = np.zeros(total)
        if self.ki.size < N_K + nt:
            self.ki = np.zeros(N_K + nt, dtype=np.int64)
        ki = self.ki
        ki[K_CB], ki[K_NB], ki[K_CA], ki[K_NA] = cb, nb, ca, na
        ki[K_CZ], ki[K_NZ], ki[K_TA], ki[K_NT] = cz, nz, ta, nt
        ki[K_SB], ki[K_SIZE], ki[K_OUT], ki[K_REFS] = sb, size, out, refs
        #: Where in ``f`` the last tick's base reading [m] and output [V] are.
        self.i_base = out + 3
        self.i_u = N_PARAMS + S_U

    def enter(self, loop: Any) -> bool:
        """Copy ``loop``'s tick state into the arrays, if its move is ordinary (between
        ticks). Returns whether the next ticks run compiled."""
        if not _ordinary(loop):
            return False
        mv = loop.move  # None: holding at loop.hold_m
        active = loop.active
        ctl = active.controller
        shaper = active.shaper if mv is not None and mv.shaped else None
        safety = loop.safety
        plant = loop.driver.plant
        if plant._b.dtype != np.float64 or not plant._b.flags.c_contiguous:
            return False
        pairs = shaper._pairs if shaper is not None else ()
        nz = ctl._n
        size = len(shaper._buf) if shaper is not None else 1
        self._fit(len(ctl._b), max(len(ctl._a), 1), nz, max(len(pairs), 1), size)
        f, ki = self.f, self.ki
        f[:N_PARAMS] = 0.0
        loop_fast.fill_params(f[:N_PARAMS], loop.period_s, safety, ctl, mv, shaper is not None)
        st = f[N_PARAMS : N_PARAMS + N_STATE]
        st[:] = 0.0
        loop_fast.fill_safety_state(st, safety)
        st[S_BASE] = plant.base_m
        st[S_ACCEL] = plant.accel_v
        st[S_TIP] = plant.tip_m
        st[S_BASE_TRUE] = plant.base_true_m
        st[S_SAT] = 1.0 if ctl.saturated else 0.0
        st[S_UNSAT] = ctl.last_unsat_v
        st[S_U] = loop.u_v
        st[S_REF_RAW] = mv.prev_raw_m if mv is not None else loop.hold_m
        o = ki[K_CB]
        f[o : o + len(ctl._b)] = ctl._b
        o = ki[K_CA]
        f[o : o + ki[K_NA]] = ctl._a if ctl._a else [0.0]
        o = ki[K_CZ]
        f[o : o + nz] = ctl._z[:nz]
        if shaper is not None:
            o = ki[K_TA]
            f[o : o + len(pairs)] = [a for _, a in pairs]
            ki[N_K : N_K + len(pairs)] = [k for k, _ in pairs]
            o = ki[K_SB]
            f[o : o + size] = shaper._buf
            st[S_SHEAD] = shaper._head
        ki[K_START_TICK] = mv.start_tick if mv is not None else 0
        ki[K_MASK] = loop._mask
        self.plant = plant._b
        self.shaper = shaper
        self.mv = mv
        self.hold_m = loop.hold_m
        self.primed_seq = -1
        return True

    def exit(self, loop: Any) -> None:
        """Write the tick state back to ``loop``'s objects (before Python touches them)."""
        f, ki = self.f, self.ki
        st = f[N_PARAMS : N_PARAMS + N_STATE].tolist()
        safety = loop.safety
        safety._prev_base_m = st[S_PREV_BASE]
        safety.velocity_m_s = st[S_VELOCITY]
        safety._accel_prev = st[S_ACCEL_PREV]
        safety._accel_same = int(st[S_ACCEL_SAME])
        shaper = self.shaper
        if shaper is not None:
            o = int(ki[K_SB])
            shaper._buf[:] = f[o : o + int(ki[K_SIZE])].tolist()
            shaper._head = int(st[S_SHEAD])
        ctl = loop.active.controller
        nz = int(ki[K_NZ])
        o = int(ki[K_CZ])
        z = ctl._z
        for k, v in enumerate(f[o : o + nz].tolist()):
            z[k] = v
        ctl.saturated = bool(st[S_SAT])
        ctl.last_unsat_v = st[S_UNSAT]
        plant = loop.driver.plant
        plant.base_m = st[S_BASE]
        plant.accel_v = st[S_ACCEL]
        plant.tip_m = st[S_TIP]
        plant.base_true_m = st[S_BASE_TRUE]
        plant.tip_accel_m_s2 = st[S_OUT]
        plant.base_velocity_m_s = st[S_OUT + 1]
        plant.u_applied_v = st[S_OUT + 2]
        plant.t_s = st[S_OUT + 3]
        kflags = st[S_KFLAGS]
        if kflags:
            plant._on_flags(kflags)
            f[N_PARAMS + S_KFLAGS] = 0.0
        if self.mv is not None:
            self.mv.prev_raw_m = st[S_REF_RAW]
        loop.u_v = st[S_U]
        loop.driver.read()  # the sensors object as the Python tick leaves it
        self.shaper = None
        self.mv = None
        self.primed_seq = -1


def _entry_point(args: tuple) -> Any:
    """:func:`rt_tick`'s compiled entry point for ``args``' types (compiled now)."""
    sig = tuple(numba.typeof(a) for a in args)
    rt_tick.compile(sig)
    cres = rt_tick.overloads.get(sig)
    return cres.entry_point if cres is not None else rt_tick
