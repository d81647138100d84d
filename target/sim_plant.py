"""The simulated stage's physics: the flexible two-mass plant as the lab's stage behaved.

Float/numpy code with no clocks or I/O, so the same model serves the
``sim`` driver, the remote I/O node and offline batch simulation. The per-tick
arithmetic (substeps, friction, sensors) is :func:`target.sim_kernel.advance`,
compiled with numba (``advance.py_func``, the same source uncompiled, is the
reference); this module discretises the plant, keeps its state in the kernel's
float64 buffer and copies the outputs to attributes once per tick.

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
from common.lab_defaults import table2_plant_file
from common.schemas import PlantFile, SimParams
from target import sim_kernel as _k

__all__ = [
    "FAULT_KINDS",
    "SimPlant",
    "TipMass",
    "continuous_matrices",
    "default_plant",
]

#: Sensor faults :meth:`SimPlant.inject_fault` accepts.
FAULT_KINDS = ("encoder-glitch", "accel-stuck", "nan", "over-speed", "clear")

_advance = _k.advance


def default_plant() -> PlantFile:
    """The embedded default plant: Table 2's model plus the simulated stage's physics.

    The same content as ``examples/sim-stage.yaml``.
    """
    return table2_plant_file(
        "sim-stage", "Table 2 of the seed; the simulated stage of docs/simulated-stage.md"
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
        # the kernel's buffer: constants, state, noise block (layout: target.sim_kernel)
        self._b = np.zeros(_k.BUFFER_SIZE)
        self._discretise()
        self._refill_noise()  # the first block, for the first sample (reset's)
        self.reset()

    # ------------------------------------------------------------------ configuration

    def _discretise(self) -> None:
        self._b[: _k.N_CONSTS] = self._consts_for(self.tip_mass_kg)

    def _consts_for(self, tip_mass_kg: float) -> tuple:
        """The kernel's constants with tip mass ``tip_mass_kg`` [kg]; reads no state.

        In the order of :data:`target.sim_kernel.N_CONSTS` (``PHI`` ... ``DT``).
        """
        A, B = continuous_matrices(
            self.m_b, tip_mass_kg, self.b_b, self.b_t, self.k_t, self._support
        )
        phi, gamma = _zoh(A, B, self.dt_s / self.sim.substeps)
        consts = (
            *(float(v) for v in phi.ravel()),
            *(float(v) for v in gamma.ravel()),
            self.k_t,
            self.b_t,
            self._f_s,
            self._f_c,
            self._v_s,
            self._c_q,
            float(self.sim.substeps),
            self.k_m * self._u_max,
            1.0 / self._v_nl if self._v_nl else 0.0,
            self.k_m,
            self._u_max,
            tip_mass_kg,
            self._res,
            float(self._max_counts),
            self._v_enc,
            self._inv_cal,
            self._range_v,
            0.0 if self._hp_alpha is None else 1.0,
            0.0 if self._hp_alpha is None else self._hp_alpha,
            self.dt_s,
        )
        assert len(consts) == _k.N_CONSTS
        return consts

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
        self._b[: _k.N_CONSTS] = prepared.consts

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
        b = self._b
        b[_k.X : _k.X + 6] = (
            0.0,
            0.0,
            float(base_m),
            0.0,
            float(base_m) + float(tip_offset_m),
            0.0,
        )
        b[_k.STUCK] = 1.0 if self._f_s > 0.0 else 0.0
        b[_k.STUCK_AT] = float(base_m)
        b[_k.T_S] = 0.0
        b[_k.U_APPLIED] = 0.0
        b[_k.LAST_COUNTS] = math.floor(base_m / self._res)
        b[_k.LOST_COUNTS] = 0.0
        b[_k.GLITCH_COUNTS] = 0.0
        b[_k.NAN] = 0.0
        b[_k.ACCEL_STUCK] = 0.0
        b[_k.FORCE_OVERSPEED] = 0.0
        b[_k.HP_IN] = 0.0
        b[_k.HP_OUT] = 0.0
        b[_k.ACCEL_V] = 0.0
        b[_k.OK] = 1.0
        self.ok = True
        self.reason = ""
        self._sample(_k.MODE_SAMPLE)

    def displace_tip(self, tip_offset_m: float) -> None:
        """Hold the base where it is, at rest, and displace the tip by ``tip_offset_m`` [m]."""
        b = self._b
        xf, vf, yb = (float(v) for v in b[_k.X : _k.X + 3])
        b[_k.X : _k.X + 6] = (xf, vf, yb, vf, yb + float(tip_offset_m), vf)
        b[_k.STUCK] = 1.0 if self._f_s > 0.0 else 0.0
        b[_k.STUCK_AT] = yb - xf
        self._sample(_k.MODE_SAMPLE)

    @property
    def _x(self) -> tuple[float, ...]:
        """The state (x_f, v_f, y_b, v_b, y_t, v_t) [m, m/s] (tests set it to replay a step)."""
        return tuple(self._b[_k.X : _k.X + 6].tolist())

    @_x.setter
    def _x(self, state: tuple[float, ...]) -> None:
        self._b[_k.X : _k.X + 6] = state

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
        b = self._b
        if kind == "encoder-glitch":
            b[_k.GLITCH_COUNTS] += int(counts)
        elif kind == "accel-stuck":
            b[_k.ACCEL_STUCK] = 1.0
        elif kind == "nan":
            b[_k.NAN] = 1.0
        elif kind == "over-speed":
            b[_k.FORCE_OVERSPEED] = 1.0
            b[_k.OK] = 0.0
            self.ok = False
            self.reason = "encoder over-speed"
        elif kind == "clear":
            b[_k.FORCE_OVERSPEED] = 0.0
            b[_k.GLITCH_COUNTS] = 0.0
            b[_k.NAN] = 0.0
            b[_k.ACCEL_STUCK] = 0.0
            b[_k.OK] = 1.0
            self.ok = True
            self.reason = ""
        else:
            raise ValidationError(
                f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}", field="kind"
            )
        self._sample(_k.MODE_RESAMPLE)

    # ------------------------------------------------------------------ the tick

    def step(self, u_v: float) -> None:
        """Apply ``u_v`` [V] (saturated at ±limit) for one period, then sample the sensors."""
        (
            self.base_m,
            self.accel_v,
            self.tip_m,
            self.base_true_m,
            self.tip_accel_m_s2,
            self.base_velocity_m_s,
            self.u_applied_v,
            self.t_s,
            flags,
        ) = _advance(self._b, u_v, 2)  # 2: _k.MODE_PERIOD (a global load less per tick)
        if flags:
            self._on_flags(flags)

    def _sample(self, mode: int) -> None:
        """Sample the sensors without integrating (``mode``: a ``sim_kernel.MODE_*``).

        The same unpacking as :meth:`step`, which repeats it to keep a call off the tick.
        """
        (
            self.base_m,
            self.accel_v,
            self.tip_m,
            self.base_true_m,
            self.tip_accel_m_s2,
            self.base_velocity_m_s,
            self.u_applied_v,
            self.t_s,
            flags,
        ) = _advance(self._b, 0.0, mode)
        if flags:
            self._on_flags(flags)

    def _on_flags(self, flags: float) -> None:
        """The kernel's rare events: the over-speed bit changed, the noise block ran out."""
        bits = int(flags)
        if bits & _k.FLAG_FAULT:
            self.ok = False
            self.reason = "encoder over-speed"
        elif bits & _k.FLAG_CLEAR:
            self.ok = True
            self.reason = ""
        if bits & _k.FLAG_REFILL:
            self._refill_noise()

    def _refill_noise(self) -> None:
        """The next block of bias + noise [V]: numpy once per 4096 ticks, never per tick."""
        block = self._rng.standard_normal(_k.NOISE_BLOCK) * self._noise_v + self._bias_v
        self._b[_k.NOISE :] = block
        self._b[_k.NOISE_I] = 0.0
