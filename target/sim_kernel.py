"""The simulated stage's per-period arithmetic, compiled with numba.

:func:`advance` is the one source of the physics :class:`target.sim_plant.SimPlant`
runs each tick: the substeps of the discretised plant with its friction and
back-EMF cap, then the encoder and accelerometer. It is a plain Python function
decorated with ``numba.njit``; ``advance.py_func`` is the same code uncompiled,
the pure-Python reference the tests compare the compiled kernel against.

Everything the kernel reads or writes is in one float64 buffer (one array
argument: numba's dispatch costs ~0.05 us per array argument, and unboxing a
tuple of 50 floats costs more than the work), laid out by the index constants
below: the constants of the discretised plant, then the state, then one block
of accelerometer noise. The outputs come back as one tuple of floats.
No fastmath: IEEE semantics as in Python, term for term in the same order, so
compiled and uncompiled agree to the last bit (see tests/target/test_sim_kernel.py).
The compiled code is cached in ``__pycache__`` (``cache=True``); where that is
not writable numba uses ``NUMBA_CACHE_DIR`` or compiles at import (~1 s).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "BUFFER_SIZE",
    "MODE_PERIOD",
    "MODE_RESAMPLE",
    "MODE_SAMPLE",
    "NOISE_BLOCK",
    "N_CONSTS",
    "advance",
]

#: Noise samples [V] per block the plant's generator draws at once.
NOISE_BLOCK = 4096

# -- constants: the ZOH matrices of one substep (tip-mass dependent), then the rest
PHI = 0  # 36: state transition, row-major, states [x_f, v_f, y_b, v_b, y_t, v_t]
GAMMA = 36  # 6: input column (force F [N])
K_T = 42  # spring rate base-tip [N/m]
B_T = 43  # spring damping [N·s/m]
F_S = 44  # break-away force [N]
F_C = 45  # Coulomb force [N]
V_S = 46  # Stribeck velocity [m/s]
C_Q = 47  # quadratic viscous coefficient [N·s²/m²]
SUBSTEPS = 48  # integration substeps per period
F_FULL = 49  # K_m·u_max [N]: the back-EMF cap at rest
INV_V_NL = 50  # 1/no-load speed [s/m], 0 without the cap
K_M = 51  # motor constant [N/V]
U_MAX = 52  # amplifier limit [V]
M_T = 53  # tip mass [kg]
RES = 54  # encoder resolution [m]
MAX_COUNTS = 55  # counts the card can count per period
V_ENC = 56  # the card's speed limit [m/s]
INV_CAL = 57  # 1/accelerometer calibration [V·s²/m]
RANGE_V = 58  # accelerometer A/D range [V]
HP_ON = 59  # 1: first-order high-pass on the accelerometer
HP_ALPHA = 60  # its pole exp(−2π f_c dt)
DT = 61  # loop period [s]
#: Number of constants at the head of the buffer.
N_CONSTS = 62

# -- state
X = 62  # 6: x_f, v_f, y_b, v_b, y_t, v_t [m, m/s]
STUCK = 68  # 1: the base is stuck to the track
STUCK_AT = 69  # its position on the track while stuck [m]
LAST_COUNTS = 70  # encoder counts at the last sample
LOST_COUNTS = 71  # counts missed by the card above its speed limit
GLITCH_COUNTS = 72  # injected offset [counts]
NAN = 73  # 1: the encoder reads NaN (fault)
ACCEL_STUCK = 74  # 1: the accelerometer repeats its last value (fault)
FORCE_OVERSPEED = 75  # 1: the card's over-speed bit is injected
HP_IN = 76  # high-pass: last input [V]
HP_OUT = 77  # high-pass: last output [V]
ACCEL_V = 78  # last accelerometer reading [V]
OK = 79  # 1: sensors healthy (the card's over-speed bit clear)
NOISE_I = 80  # next noise sample's index in the block
T_S = 81  # simulated time since reset [s]
U_APPLIED = 82  # last command after saturation [V]
NOISE = 83  # NOISE_BLOCK: bias + noise [V]
#: Length of the plant's buffer.
BUFFER_SIZE = NOISE + NOISE_BLOCK

#: :func:`advance` modes: a loop period (integrate, then sample the sensors) ...
MODE_PERIOD = 2
#: ... the sensors as at the start of a period (after a reset or a tip displacement) ...
MODE_SAMPLE = 1
#: ... the encoder again within the same period (after a fault was injected).
MODE_RESAMPLE = 0

#: Bits of the returned ``flags``.
FLAG_FAULT = 1  # the over-speed bit was set this sample (ok went False)
FLAG_CLEAR = 2  # it cleared (ok went True)
FLAG_REFILL = 4  # the noise block is used up: draw the next one before the next sample

# compiled once at import for this one signature (a Python int u_v is converted,
# not compiled for anew)
_SIGNATURE = "UniTuple(float64, 9)(float64[::1], float64, int64)"


def _njit(func):
    """``numba.njit(cache=True)``; compiled in this process where no cache dir is writable."""
    try:
        return numba.njit(_SIGNATURE, cache=True)(func)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return numba.njit(_SIGNATURE)(func)


@_njit
def advance(b, u_v, mode):  # pragma: no cover - compiled; py_func runs in the tests
    """Advance the plant in buffer ``b`` by one period and/or sample its sensors.

    Parameters
    ----------
    b : ndarray of float64, shape (BUFFER_SIZE,)
        Constants, state and noise block (layout: this module's index constants);
        the state is updated in place.
    u_v : float
        Amplifier command [V] (saturated at ±u_max; NaN applies 0 V). Used in
        :data:`MODE_PERIOD` only.
    mode : int
        :data:`MODE_PERIOD`, :data:`MODE_SAMPLE` or :data:`MODE_RESAMPLE`.

    Returns
    -------
    tuple of 9 floats
        ``(base_m, accel_v, tip_m, base_true_m, tip_accel_m_s2, base_velocity_m_s,
        u_applied_v, t_s, flags)``: encoder [m] and accelerometer [V] readings,
        truth in track coordinates [m], tip acceleration [m/s²], base speed on the
        track [m/s], applied command [V], time [s], and the ``FLAG_*`` bits.
    """
    if b.size != BUFFER_SIZE:  # numba does not check indices
        raise ValueError("the plant buffer must hold BUFFER_SIZE floats")
    xf = b[X]
    vf = b[X + 1]
    yb = b[X + 2]
    vb = b[X + 3]
    yt = b[X + 4]
    vt = b[X + 5]
    k_t = b[K_T]
    b_t = b[B_T]
    f_s = b[F_S]
    if mode == MODE_PERIOD:
        u_max = b[U_MAX]
        u = u_max if u_v > u_max else (-u_max if u_v < -u_max else u_v)
        if u != u:  # NaN: the amplifier sees nothing
            u = 0.0
        b[U_APPLIED] = u
        f_cmd = b[K_M] * u
        f_c = b[F_C]
        v_s = b[V_S]
        c_q = b[C_Q]
        f_full = b[F_FULL]
        inv_v_nl = b[INV_V_NL]
        stuck = b[STUCK] != 0.0
        at = b[STUCK_AT]
        for _ in range(int(b[SUBSTEPS])):
            vr = vb - vf
            if f_cmd * vr > 0.0 and inv_v_nl > 0.0:
                # back-EMF eats the amplifier's headroom: less driving force at speed
                cap = f_full * (1.0 - (vr if vr > 0.0 else -vr) * inv_v_nl)
                cap = cap if cap > 0.0 else 0.0
                f_m = cap if f_cmd > cap else (-cap if f_cmd < -cap else f_cmd)
            else:
                f_m = f_cmd
            if stuck:
                # the track holds the base while the other forces on it stay below break-away
                f_ext = f_m + k_t * (yt - yb) + b_t * (vt - vb)
                if -f_s <= f_ext <= f_s:
                    f_fr = f_ext
                else:
                    stuck = False
                    f_fr = f_s if f_ext > 0.0 else -f_s
            elif vr != 0.0:
                r = vr / v_s
                mag = f_c + (f_s - f_c) * math.exp(-r * r)
                f_fr = (mag if vr > 0.0 else -mag) + c_q * vr * (vr if vr > 0.0 else -vr)
            else:
                f_fr = 0.0
            f = f_m - f_fr
            # the ZOH step, each row summed left to right as written
            n0 = (
                b[0] * xf + b[1] * vf + b[2] * yb + b[3] * vb + b[4] * yt + b[5] * vt
                + b[36] * f
            )  # fmt: skip
            n1 = (
                b[6] * xf + b[7] * vf + b[8] * yb + b[9] * vb + b[10] * yt + b[11] * vt
                + b[37] * f
            )  # fmt: skip
            n2 = (
                b[12] * xf + b[13] * vf + b[14] * yb + b[15] * vb + b[16] * yt + b[17] * vt
                + b[38] * f
            )  # fmt: skip
            n3 = (
                b[18] * xf + b[19] * vf + b[20] * yb + b[21] * vb + b[22] * yt + b[23] * vt
                + b[39] * f
            )  # fmt: skip
            n4 = (
                b[24] * xf + b[25] * vf + b[26] * yb + b[27] * vb + b[28] * yt + b[29] * vt
                + b[40] * f
            )  # fmt: skip
            n5 = (
                b[30] * xf + b[31] * vf + b[32] * yb + b[33] * vb + b[34] * yt + b[35] * vt
                + b[41] * f
            )  # fmt: skip
            xf, vf, yb, vb, yt, vt = n0, n1, n2, n3, n4, n5
            if stuck:
                yb = xf + at
                vb = vf
            elif f_s > 0.0 and (vb - vf) * vr <= 0.0:
                # the base speed crossed zero: it sticks unless the forces break it away
                f_ext = f_m + k_t * (yt - yb) + b_t * (vt - vb)
                if -f_s <= f_ext <= f_s:
                    stuck = True
                    at = yb - xf
                    vb = vf
        b[X] = xf
        b[X + 1] = vf
        b[X + 2] = yb
        b[X + 3] = vb
        b[X + 4] = yt
        b[X + 5] = vt
        b[STUCK] = 1.0 if stuck else 0.0
        b[STUCK_AT] = at
        b[T_S] += b[DT]

    # ---- sensors: truth, encoder, accelerometer
    rel = yb - xf
    vr = vb - vf
    tip = yt - xf
    a_t = (k_t * (yb - yt) + b_t * (vb - vt)) / b[M_T]
    flags = 0.0
    res = b[RES]
    # encoder: a counter card that misses counts above its speed limit
    counts = np.floor(rel / res)
    if mode != MODE_RESAMPLE:
        delta = counts - b[LAST_COUNTS]
        lim = b[MAX_COUNTS]
        if delta > lim or delta < -lim:
            b[LOST_COUNTS] += delta - (lim if delta > 0.0 else -lim)
        # the card's status bit: set while the limit is exceeded (or injected)
        v_enc = b[V_ENC]
        if vr > v_enc or vr < -v_enc or b[FORCE_OVERSPEED] != 0.0:
            if b[OK] != 0.0:
                b[OK] = 0.0
                flags += FLAG_FAULT
        elif b[OK] == 0.0:
            b[OK] = 1.0
            flags += FLAG_CLEAR
    b[LAST_COUNTS] = counts
    reading = (counts - b[LOST_COUNTS] + b[GLITCH_COUNTS]) * res
    base_m = math.nan if b[NAN] != 0.0 else reading
    # accelerometer: calibration, optional AC coupling, bias, noise, A/D range
    if mode != MODE_RESAMPLE and b[ACCEL_STUCK] == 0.0:
        s = a_t * b[INV_CAL]
        if b[HP_ON] != 0.0:
            hp_out = b[HP_ALPHA] * (b[HP_OUT] + s - b[HP_IN])
            b[HP_OUT] = hp_out
            b[HP_IN] = s
            s = hp_out
        i = int(b[NOISE_I])
        if not 0 <= i < NOISE_BLOCK:  # the caller missed a FLAG_REFILL: never read past the end
            i = 0
        s += b[NOISE + i]
        i += 1
        b[NOISE_I] = i
        if i == NOISE_BLOCK:
            flags += FLAG_REFILL
        r = b[RANGE_V]
        b[ACCEL_V] = r if s > r else (-r if s < -r else s)
    return (base_m, b[ACCEL_V], tip, rel, a_t, vr, b[U_APPLIED], b[T_S], flags)
