"""The simulated stage's physics: the flexible two-mass plant as the lab's stage behaved.

Pure float/numpy code with no clocks or I/O, so the same model serves the
``sim`` driver, the remote I/O node and offline batch simulation.

States (ground frame, SI): frame ``x_f, v_f`` (support mode; identically 0 when
it is off), base ``y_b, v_b``, tip ``y_t, v_t``::

    m_f a_f = −k_f x_f − c_f v_f − F
    m_b a_b =  F − k_t (y_b − y_t) − b_t (v_b − v_t)
    m_t a_t =      k_t (y_b − y_t) + b_t (v_b − v_t)
    F = F_m − b_b·v_r − F_nl(v_r),   v_r = v_b − v_f (base speed on the track)
    F_m = K_m·sat(u), its driving part capped at K_m·u_max·(1 − |v_r|/v_nl) (back-EMF)

The linear part (everything but ``F_nl``) is discretised exactly (zero-order
hold, :func:`scipy.linalg.expm`) per substep; ``F_nl`` (Coulomb, Stribeck
stiction, quadratic viscous) is held over each substep, with stick–slip
handled by locking the base to the track. Without friction and support mode
this is eq. (3) of the seed, exactly. Sensors (encoder, accelerometer) are
sampled at the end of each period. See docs/simulated-stage.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from common.errors import ValidationError
from common.schemas import PlantFile, SimParams

__all__ = [
    "FAULT_KINDS",
    "UNLOADED_TIP_MASS_KG",
    "SimPlant",
    "TipMass",
    "continuous_matrices",
    "default_plant",
]

#: The weighed unloaded tip mass [kg] (the appendix pins m_t to [1.48, 1.49]).
UNLOADED_TIP_MASS_KG = 1.481

#: Sensor faults :meth:`SimPlant.inject_fault` accepts.
FAULT_KINDS = ("encoder-glitch", "accel-stuck", "nan", "over-speed", "clear")

_NOISE_BLOCK = 4096
_floor = math.floor


def default_plant() -> PlantFile:
    """The embedded default plant: Table 2's model plus the simulated stage's physics.

    The same content as ``examples/sim-stage.yaml``.
    """
    return PlantFile(
        name="sim-stage",
        model="flexible-two-mass",
        params={"m_b": 12.8, "m_t": 1.5, "b_b": 45.0, "k_t": 333.0, "b_t": 3.2, "k_m": 13.0},
        sim=SimParams(),
        description="Table 2 of the seed; the simulated stage of docs/simulated-stage.md",
    )


def continuous_matrices(
    m_b: float,
    m_t: float,
    b_b: float,
    b_t: float,
    k_t: float,
    support: tuple[float, float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear part of the stage as ẋ = A x + B F, states [x_f, v_f, y_b, v_b, y_t, v_t].

    Parameters
    ----------
    m_b, m_t : float
        Base and tip mass [kg].
    b_b, b_t : float
        Track viscous [N·s/m] and spring damping [N·s/m].
    k_t : float
        Spring rate base–tip [N/m].
    support : (mass_kg, stiffness_n_m, damping_n_s_m), optional
        The frame's mode; None keeps the frame fixed (its rows stay zero).

    Returns
    -------
    A : ndarray, shape (6, 6)
    B : ndarray, shape (6, 1)
        Input is the force F [N] between base and frame (motor minus nonlinear friction).
    """
    A = np.zeros((6, 6))
    B = np.zeros((6, 1))
    # base on the track: viscous b_b acts on the speed relative to the frame
    A[2, 3] = 1.0
    A[3, 1] = b_b / m_b
    A[3, 2] = -k_t / m_b
    A[3, 3] = -(b_b + b_t) / m_b
    A[3, 4] = k_t / m_b
    A[3, 5] = b_t / m_b
    A[4, 5] = 1.0
    A[5, 2] = k_t / m_t
    A[5, 3] = b_t / m_t
    A[5, 4] = -k_t / m_t
    A[5, 5] = -b_t / m_t
    B[3, 0] = 1.0 / m_b
    if support is not None:
        m_f, k_f, c_f = support
        A[0, 1] = 1.0
        A[1, 0] = -k_f / m_f
        A[1, 1] = -(c_f + b_b) / m_f
        A[1, 3] = b_b / m_f
        B[1, 0] = -1.0 / m_f
    else:
        A[3, 1] = 0.0
    return A, B


def _zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation (Van Loan's augmented exponential)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt_s)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class TipMass:
    """A tip mass [kg] with the plant's per-tick constants discretised for it."""

    tip_mass_kg: float
    consts: tuple = field(repr=False)
    plant: SimPlant | None = field(default=None, repr=False, compare=False)  # computed for


class SimPlant:
    """One simulated stage, advanced one loop period per :meth:`step`.

    Parameters
    ----------
    plant : PlantFile, optional
        A ``flexible-two-mass`` plant; its ``sim`` section (defaults when absent)
        holds the non-ideal physics. Default: :func:`default_plant`.
    sample_rate_hz : float
        Loop rate [Hz]; one :meth:`step` integrates 1/rate seconds.

    Attributes (outputs after the last :meth:`step`, or :meth:`reset`)
    ----------
    base_m : float
        Encoder reading [m] (quantised; NaN under a ``nan`` fault).
    accel_v : float
        Accelerometer reading [V].
    tip_m, base_true_m : float
        Ground truth [m], in track coordinates (relative to the frame).
    tip_accel_m_s2 : float
        Ground truth tip acceleration [m/s²] (inertial), what the accelerometer senses.
    base_velocity_m_s : float
        Ground truth base speed on the track [m/s].
    u_applied_v : float
        The amplifier command after saturation [V] of the last step (at speed
        the force may be less than K_m·u: ``amplifier.no_load_speed_m_s``).
    ok, reason : bool, str
        Sensor health: ``"encoder over-speed"`` while the base is faster than the
        card's limit (the counts it missed stay missed until :meth:`reset`).
    t_s : float
        Simulated time since :meth:`reset` [s].
    """

    def __init__(self, plant: PlantFile | None = None, sample_rate_hz: float = 1000.0) -> None:
        plant = default_plant() if plant is None else plant
        if plant.model != "flexible-two-mass":
            raise ValidationError(
                f"the simulated stage needs model 'flexible-two-mass', got {plant.model!r}",
                field="model",
            )
        rate = float(sample_rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValidationError(
                f"sample_rate_hz = {sample_rate_hz} must be a positive number",
                field="sample_rate_hz",
            )
        self.plant = plant
        self.sim = plant.sim if plant.sim is not None else SimParams()
        self.sample_rate_hz = rate
        self.dt_s = 1.0 / rate
        true = {**plant.params, **self.sim.true_params}
        self.m_b = true["m_b"]
        self.b_b = true["b_b"]
        self.b_t = true["b_t"]
        self.k_t = true["k_t"]
        self.k_m = true["k_m"]
        self.tip_mass_kg = self.sim.tip_mass_kg or plant.params["m_t"]
        sup = self.sim.support
        if sup is not None:
            w = 2.0 * math.pi * sup.freq_hz
            self._support = (sup.mass_kg, sup.mass_kg * w * w, 2.0 * sup.zeta * sup.mass_kg * w)
        else:
            self._support = None
        fr = self.sim.friction
        self._f_c = fr.coulomb_n
        self._f_s = max(fr.stiction_n, fr.coulomb_n)  # break-away force
        self._v_s = fr.stribeck_velocity_m_s
        self._c_q = fr.viscous_quadratic_n_s2_m2
        self._u_max = self.sim.amplifier.limit_v
        self._v_nl = self.sim.amplifier.no_load_speed_m_s
        enc = self.sim.encoder
        self._res = enc.resolution_m
        self._v_enc = enc.max_speed_m_s
        self._max_counts = max(1, int(enc.max_speed_m_s * self.dt_s / enc.resolution_m))
        acc = self.sim.accelerometer
        self._inv_cal = 1.0 / acc.calibration_m_s2_per_v
        self._bias_v = acc.bias_v
        self._noise_v = acc.noise_v_rms
        self._range_v = acc.range_v
        self._hp_alpha = (
            math.exp(-2.0 * math.pi * acc.highpass_hz * self.dt_s) if acc.highpass_hz else None
        )
        self._rng = np.random.default_rng(self.sim.noise_seed)
        self._noise: list[float] = []
        self._noise_i = _NOISE_BLOCK  # the first sample draws the first block
        self._discretise()
        self.reset()

    # ------------------------------------------------------------------ configuration

    def _discretise(self) -> None:
        self._consts = self._consts_for(self.tip_mass_kg)

    def _consts_for(self, tip_mass_kg: float) -> tuple:
        """The per-tick constants with tip mass ``tip_mass_kg`` [kg]; reads no state."""
        A, B = continuous_matrices(
            self.m_b, tip_mass_kg, self.b_b, self.b_t, self.k_t, self._support
        )
        phi, gamma = _zoh(A, B, self.dt_s / self.sim.substeps)
        # one tuple, unpacked once per tick into locals (attribute loads are slow)
        return (
            *(float(v) for v in phi.ravel()),
            *(float(v) for v in gamma.ravel()),
            self.k_t,
            self.b_t,
            self._f_s,
            self._f_c,
            self._v_s,
            self._c_q,
            self.sim.substeps,
            self.k_m * self._u_max,
            1.0 / self._v_nl if self._v_nl else 0.0,
        )

    def prepare_tip_mass(self, tip_mass_kg: float) -> TipMass:
        """Discretise the plant with tip mass ``tip_mass_kg`` [kg], for :meth:`apply_tip_mass`.

        Pure (reads only the plant's fixed parameters): call it on any thread, e.g.
        the command handler, so the loop's thread only swaps the result in.

        Raises
        ------
        ValidationError
            ``tip_mass_kg`` is not a positive finite number.
        """
        m = float(tip_mass_kg)
        if not (math.isfinite(m) and m > 0):
            raise ValidationError(f"tip_mass_kg = {tip_mass_kg} must be > 0", field="tip_mass_kg")
        return TipMass(tip_mass_kg=m, consts=self._consts_for(m), plant=self)

    def apply_tip_mass(self, prepared: TipMass) -> None:
        """Swap in a tip mass from :meth:`prepare_tip_mass` (O(1)); the state is kept.

        One prepared for another plant object is recomputed for this one.
        """
        if prepared.plant is not self:
            prepared = self.prepare_tip_mass(prepared.tip_mass_kg)
        self.tip_mass_kg = prepared.tip_mass_kg
        self._consts = prepared.consts

    def set_tip_mass(self, tip_mass_kg: float) -> None:
        """Change the true tip mass [kg] (a load picked up); the state is kept.

        Raises
        ------
        ValidationError
            ``tip_mass_kg`` is not a positive finite number.
        """
        self.apply_tip_mass(self.prepare_tip_mass(tip_mass_kg))

    def reset(self, *, base_m: float = 0.0, tip_offset_m: float = 0.0) -> None:
        """Put the stage at rest at ``base_m`` [m] with the tip displaced by ``tip_offset_m`` [m].

        Clears faults, the encoder's lost counts and the time. The encoder reads
        ``base_m`` (its counter is homed there). The noise sequence continues.
        """
        self._x = (0.0, 0.0, float(base_m), 0.0, float(base_m) + float(tip_offset_m), 0.0)
        self._stuck = self._f_s > 0.0
        self._stuck_at = float(base_m)
        self.t_s = 0.0
        self.u_applied_v = 0.0
        self._last_counts = math.floor(base_m / self._res)
        self._lost_counts = 0
        self._glitch_counts = 0
        self._nan = False
        self._accel_stuck = False
        self._force_overspeed = False
        self._hp_in = 0.0
        self._hp_out = 0.0
        self.ok = True
        self.reason = ""
        self.accel_v = 0.0
        self._measure()

    def displace_tip(self, tip_offset_m: float) -> None:
        """Hold the base where it is, at rest, and displace the tip by ``tip_offset_m`` [m]."""
        xf, vf, yb = self._x[:3]
        self._x = (xf, vf, yb, vf, yb + float(tip_offset_m), vf)
        self._stuck = self._f_s > 0.0
        self._stuck_at = yb - xf
        self._measure()

    def inject_fault(self, kind: str, *, counts: int = 1000) -> None:
        """Inject a sensor fault (reliability tests).

        Parameters
        ----------
        kind : {"encoder-glitch", "accel-stuck", "nan", "over-speed", "clear"}
            ``encoder-glitch``: the count jumps by ``counts`` (and stays offset);
            ``accel-stuck``: the accelerometer repeats its last value;
            ``nan``: the encoder reads NaN; ``over-speed``: the card latches its
            over-speed fault as if the limit had been exceeded (the default
            stage's friction caps the open-loop speed at 10 V near 1.15 m/s,
            so a real over-speed needs a lighter-friction plant); ``clear``:
            all injected faults cleared (counts lost to over-speed stay lost).
        counts : int
            Size of the ``encoder-glitch`` jump [counts of ``resolution_m``].

        Raises
        ------
        ValidationError
            Unknown ``kind``.
        """
        if kind == "encoder-glitch":
            self._glitch_counts += int(counts)
        elif kind == "accel-stuck":
            self._accel_stuck = True
        elif kind == "nan":
            self._nan = True
        elif kind == "over-speed":
            self._force_overspeed = True
            self.ok = False
            self.reason = "encoder over-speed"
        elif kind == "clear":
            self._force_overspeed = False
            self._glitch_counts = 0
            self._nan = False
            self._accel_stuck = False
            self.ok = True
            self.reason = ""
        else:
            raise ValidationError(
                f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}", field="kind"
            )
        self._measure(advance=False)

    # ------------------------------------------------------------------ the tick

    def step(self, u_v: float) -> None:
        """Apply ``u_v`` [V] (saturated at ±limit) for one period, then sample the sensors."""
        u_max = self._u_max
        u = u_max if u_v > u_max else (-u_max if u_v < -u_max else u_v)
        if u != u:  # NaN: the amplifier sees nothing
            u = 0.0
        self.u_applied_v = u
        f_m = self.k_m * u
        (
            p00, p01, p02, p03, p04, p05,
            p10, p11, p12, p13, p14, p15,
            p20, p21, p22, p23, p24, p25,
            p30, p31, p32, p33, p34, p35,
            p40, p41, p42, p43, p44, p45,
            p50, p51, p52, p53, p54, p55,
            g0, g1, g2, g3, g4, g5,
            k_t, b_t, f_s, f_c, v_s, c_q, substeps, f_full, inv_v_nl,
        ) = self._consts  # fmt: skip
        stuck = self._stuck
        at = self._stuck_at
        xf, vf, yb, vb, yt, vt = self._x
        f_cmd = f_m
        for _ in range(substeps):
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
            xf, vf, yb, vb, yt, vt = (
                p00 * xf + p01 * vf + p02 * yb + p03 * vb + p04 * yt + p05 * vt + g0 * f,
                p10 * xf + p11 * vf + p12 * yb + p13 * vb + p14 * yt + p15 * vt + g1 * f,
                p20 * xf + p21 * vf + p22 * yb + p23 * vb + p24 * yt + p25 * vt + g2 * f,
                p30 * xf + p31 * vf + p32 * yb + p33 * vb + p34 * yt + p35 * vt + g3 * f,
                p40 * xf + p41 * vf + p42 * yb + p43 * vb + p44 * yt + p45 * vt + g4 * f,
                p50 * xf + p51 * vf + p52 * yb + p53 * vb + p54 * yt + p55 * vt + g5 * f,
            )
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
        self._x = (xf, vf, yb, vb, yt, vt)
        self._stuck = stuck
        self._stuck_at = at
        self.t_s += self.dt_s
        self._measure()

    def _measure(self, advance: bool = True) -> None:
        """Sample truth and sensors from the state (``advance``: a new period began)."""
        xf, vf, yb, vb, yt, vt = self._x
        rel = yb - xf
        vr = vb - vf
        self.base_true_m = rel
        self.tip_m = yt - xf
        self.base_velocity_m_s = vr
        a_t = (self.k_t * (yb - yt) + self.b_t * (vb - vt)) / self.tip_mass_kg
        self.tip_accel_m_s2 = a_t
        # encoder: a counter card that misses counts above its speed limit
        counts = _floor(rel / self._res)
        if advance:
            delta = counts - self._last_counts
            lim = self._max_counts
            if delta > lim or delta < -lim:
                self._lost_counts += delta - (lim if delta > 0 else -lim)
            # the card's status bit: set while the limit is exceeded (or injected)
            if vr > self._v_enc or vr < -self._v_enc or self._force_overspeed:
                self.ok = False
                self.reason = "encoder over-speed"
            elif not self.ok:
                self.ok = True
                self.reason = ""
        self._last_counts = counts
        reading = (counts - self._lost_counts + self._glitch_counts) * self._res
        self.base_m = math.nan if self._nan else reading
        # accelerometer: calibration, optional AC coupling, bias, noise, A/D range
        if self._accel_stuck or not advance:
            return
        s = a_t * self._inv_cal
        if self._hp_alpha is not None:
            self._hp_out = self._hp_alpha * (self._hp_out + s - self._hp_in)
            self._hp_in = s
            s = self._hp_out
        i = self._noise_i
        if i >= _NOISE_BLOCK:
            self._refill_noise()
            i = 0
        self._noise_i = i + 1
        s += self._noise[i]
        r = self._range_v
        self.accel_v = r if s > r else (-r if s < -r else s)

    def _refill_noise(self) -> None:
        """The next block of bias + noise [V]: numpy once per 4096 ticks, never per tick."""
        block = self._rng.standard_normal(_NOISE_BLOCK) * self._noise_v + self._bias_v
        self._noise = block.tolist()
