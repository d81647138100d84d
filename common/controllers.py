"""Discrete controllers on base-position error: transfer functions, constructors, stepper.

A controller is u = C(z) e with e = ref − base [m] and u [V]; ``num`` and ``den``
are in descending powers of z. :class:`DiscreteTF` keeps them normalised (``den``
monic, ``num`` left-padded with zeros to the length of ``den``), so the same two
arrays are also the z⁻¹ coefficients that ``scipy.signal.lfilter`` takes.

The constructors discretise as follows (T = 1 / sample_rate_hz):

* :func:`pd` — backward difference, C(z) = kp + kd (z − 1)/(T z) = K (z − a)/z with
  K = kp + kd/T and a = (kd/T)/K. This is the seed's form, eq. (2):
  2750 (z − 0.95)/z is ``pd(137.5, 2.6125, 1000)``.
* :func:`pd_z` — the same form given directly by K and a.
* :func:`pid` — backward Euler on each term: kp + ki T z/(z − 1)
  + kd (z − 1)/((T + τ) z − τ), the last being kd s/(τ s + 1) with s → (z − 1)/(T z).
* :func:`lead_lag` — K (1 + s/ω_z)/(1 + s/ω_p) by matched pole–zero mapping,
  C(z) = K' (z − a)/(z − b), a = e^(−ω_z T), b = e^(−ω_p T) (b = 0 for an infinite
  pole), K' chosen so the DC gain is K. With ω_p = ∞ it is again the seed's form.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.checks import finite as _finite
from common.checks import positive
from common.errors import ValidationError
from common.schemas import ControllerFile

__all__ = ["ControllerStepper", "DiscreteTF", "lead_lag", "pd", "pd_z", "pid"]


def _check_rate(sample_rate_hz: float) -> float:
    return positive("sample_rate_hz", sample_rate_hz)


@dataclass(frozen=True)
class DiscreteTF:
    """A discrete SISO transfer function C(z) = num(z)/den(z), descending powers of z.

    Parameters
    ----------
    num, den : sequence of float
        Coefficients, descending powers of z. Stored normalised: leading zeros
        dropped, ``den[0] == 1``, ``num`` left-padded to ``len(den)``. Must be proper.
    sample_rate_hz : float
        Rate the controller was designed for [Hz].
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    sample_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        num = [_finite("num", x) for x in self.num]
        den = [_finite("den", x) for x in self.den]
        while len(num) > 1 and num[0] == 0.0:
            num.pop(0)
        while den and den[0] == 0.0:
            den.pop(0)
        if not num or not den:
            raise ValidationError("num and den must each have a non-zero coefficient", field="den")
        if len(num) > len(den):
            raise ValidationError(
                f"controller is improper: num has degree {len(num) - 1} > den degree "
                f"{len(den) - 1}",
                field="num",
            )
        lead = den[0]
        num = [0.0] * (len(den) - len(num)) + [x / lead for x in num]
        den = [x / lead for x in den]
        object.__setattr__(self, "num", tuple(num))
        object.__setattr__(self, "den", tuple(den))
        object.__setattr__(self, "sample_rate_hz", _check_rate(self.sample_rate_hz))

    @property
    def dt_s(self) -> float:
        """Sample period [s]."""
        return 1.0 / self.sample_rate_hz

    @property
    def order(self) -> int:
        """Degree of the denominator (number of controller states)."""
        return len(self.den) - 1

    def poles(self) -> np.ndarray:
        """Roots of ``den`` (z-plane)."""
        return np.roots(self.den).astype(complex)

    def zeros(self) -> np.ndarray:
        """Roots of ``num`` (z-plane), leading zeros of the padding removed."""
        return np.roots(np.trim_zeros(np.array(self.num), "f")).astype(complex)

    def dc_gain(self) -> float:
        """C(1) [V/m]; ``inf`` for a controller with an integrator."""
        d = sum(self.den)
        n = sum(self.num)
        if d == 0.0:
            return math.copysign(math.inf, n) if n else math.nan
        return n / d

    def as_ss(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Controllable-canonical state space (A, B, C, D) of shapes (n,n), (n,1), (1,n), (1,1)."""
        n = self.order
        b = np.array(self.num)
        a = np.array(self.den)
        D = np.array([[b[0]]])
        if n == 0:
            return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), D
        A = np.zeros((n, n))
        A[0, :] = -a[1:]
        A[1:, :-1] = np.eye(n - 1)
        B = np.zeros((n, 1))
        B[0, 0] = 1.0
        C = (b[1:] - b[0] * a[1:]).reshape(1, n)
        return A, B, C, D

    @classmethod
    def from_file(cls, doc: ControllerFile) -> DiscreteTF:
        """The transfer function of a ``kind: controller`` document."""
        return cls(tuple(doc.num), tuple(doc.den), doc.sample_rate_hz)

    def to_file(
        self,
        name: str,
        *,
        output_limit_v: float = 10.0,
        anti_windup: bool = True,
        description: str = "",
    ) -> ControllerFile:
        """A ``kind: controller`` document holding this transfer function.

        Parameters
        ----------
        name : str
            File name field.
        output_limit_v : float
            Symmetric output saturation [V].
        anti_windup : bool
            Whether the stepper back-calculates its state when saturated.
        description : str
            Free text.
        """
        num = list(self.num)
        while len(num) > 1 and num[0] == 0.0:
            num.pop(0)
        return ControllerFile(
            name=name,
            sample_rate_hz=self.sample_rate_hz,
            num=num,
            den=list(self.den),
            output_limit_v=output_limit_v,
            anti_windup=anti_windup,
            description=description,
        )


# --------------------------------------------------------------------------- constructors


def _poly_add(p: Sequence[float], q: Sequence[float]) -> list[float]:
    n = max(len(p), len(q))
    p = [0.0] * (n - len(p)) + list(p)
    q = [0.0] * (n - len(q)) + list(q)
    return [x + y for x, y in zip(p, q, strict=True)]


def _tf_add(terms: list[tuple[list[float], list[float]]]) -> tuple[list[float], list[float]]:
    num, den = terms[0]
    for n2, d2 in terms[1:]:
        num = _poly_add(np.polymul(num, d2).tolist(), np.polymul(n2, den).tolist())
        den = np.polymul(den, d2).tolist()
    return num, den


def pd(kp_v_m: float, kd_v_s_m: float, sample_rate_hz: float) -> DiscreteTF:
    """PD controller, backward difference: C(z) = kp + kd (z − 1)/(T z) = K (z − a)/z.

    Parameters
    ----------
    kp_v_m : float
        Proportional gain [V/m].
    kd_v_s_m : float
        Derivative gain [V·s/m].
    sample_rate_hz : float
        Loop rate [Hz].

    Returns
    -------
    DiscreteTF
        ``num = [kp + kd/T, −kd/T]``, ``den = [1, 0]``. The seed's eq. (2),
        2750 (z − 0.95)/z, is ``pd(137.5, 2.6125, 1000)``.
    """
    rate = _check_rate(sample_rate_hz)
    kp = _finite("kp_v_m", kp_v_m)
    kd = _finite("kd_v_s_m", kd_v_s_m)
    return DiscreteTF((kp + kd * rate, -kd * rate), (1.0, 0.0), rate)


def pd_z(gain_v_m: float, zero: float, sample_rate_hz: float) -> DiscreteTF:
    """PD in the seed's z-domain form C(z) = K (z − a)/z.

    Parameters
    ----------
    gain_v_m : float
        K [V/m] (2750 in the seed).
    zero : float
        a, the z-plane zero (0.95 in the seed).
    sample_rate_hz : float
        Loop rate [Hz].
    """
    k = _finite("gain_v_m", gain_v_m)
    a = _finite("zero", zero)
    return DiscreteTF((k, -k * a), (1.0, 0.0), _check_rate(sample_rate_hz))


def pid(
    kp_v_m: float,
    ki_v_m_s: float,
    kd_v_s_m: float,
    sample_rate_hz: float,
    *,
    tau_d_s: float = 0.0,
) -> DiscreteTF:
    """PID controller, backward Euler on each term.

    C(z) = kp + ki T z/(z − 1) + kd (z − 1)/((T + τ) z − τ).

    Parameters
    ----------
    kp_v_m : float
        Proportional gain [V/m].
    ki_v_m_s : float
        Integral gain [V/(m·s)]; 0 drops the integrator.
    kd_v_s_m : float
        Derivative gain [V·s/m]; 0 drops the derivative.
    sample_rate_hz : float
        Loop rate [Hz].
    tau_d_s : float
        Time constant of the derivative's first-order filter [s] (0: none).
    """
    rate = _check_rate(sample_rate_hz)
    t = 1.0 / rate
    kp = _finite("kp_v_m", kp_v_m)
    ki = _finite("ki_v_m_s", ki_v_m_s)
    kd = _finite("kd_v_s_m", kd_v_s_m)
    tau = _finite("tau_d_s", tau_d_s)
    if tau < 0:
        raise ValidationError(f"tau_d_s {tau} must be >= 0", field="tau_d_s")
    terms: list[tuple[list[float], list[float]]] = [([kp], [1.0])]
    if ki != 0.0:
        terms.append(([ki * t, 0.0], [1.0, -1.0]))
    if kd != 0.0:
        terms.append(([kd, -kd], [t + tau, -tau]))
    num, den = _tf_add(terms)
    return DiscreteTF(tuple(num), tuple(den), rate)


def lead_lag(gain_v_m: float, zero_hz: float, pole_hz: float, sample_rate_hz: float) -> DiscreteTF:
    """Lead (zero_hz < pole_hz) or lag compensator, matched pole–zero discretisation.

    C(s) = K (1 + s/ω_z)/(1 + s/ω_p) becomes C(z) = K' (z − a)/(z − b) with
    a = exp(−ω_z T), b = exp(−ω_p T) and K' = K (1 − b)/(1 − a), so C(1) = K.

    Parameters
    ----------
    gain_v_m : float
        DC gain K [V/m].
    zero_hz : float
        Zero frequency ω_z / 2π [Hz], > 0.
    pole_hz : float
        Pole frequency ω_p / 2π [Hz], > 0; ``math.inf`` puts the z-pole at 0, the
        seed's form K' (z − a)/z (eq. 2 is ``lead_lag(137.5, 8.1636, inf, 1000)``).
    sample_rate_hz : float
        Loop rate [Hz].
    """
    rate = _check_rate(sample_rate_hz)
    k = _finite("gain_v_m", gain_v_m)
    zero_hz = positive("zero_hz", zero_hz)
    pole_hz = float(pole_hz)
    if not pole_hz > 0 or math.isnan(pole_hz):
        raise ValidationError(f"pole_hz {pole_hz} must be > 0 (inf allowed)", field="pole_hz")
    a = math.exp(-2.0 * math.pi * zero_hz / rate)
    b = 0.0 if math.isinf(pole_hz) else math.exp(-2.0 * math.pi * pole_hz / rate)
    k_z = k * (1.0 - b) / (1.0 - a)
    return DiscreteTF((k_z, -k_z * a), (1.0, -b), rate)


# --------------------------------------------------------------------------- stepper


class ControllerStepper:
    """Runs a :class:`DiscreteTF` one sample at a time (direct form II transposed).

    The state is a preallocated list of floats; :meth:`step` allocates no
    containers and uses no numpy. Before saturation its output equals
    ``scipy.signal.lfilter(tf.num, tf.den, e)`` (same recursion, same order).

    Saturation and anti-windup: the output is clamped to ±``output_limit_v``.
    With ``anti_windup`` the recursion is fed the *clamped* output instead of the
    unclamped one, i.e. u[k] = Σ b_i e[k−i] − Σ a_i v[k−i] with v = sat(u): the
    controller's state is back-calculated to be consistent with what the
    amplifier actually received (Åström & Wittenmark, *Computer-Controlled
    Systems*, anti-windup with observer polynomial z^n). For an integrator this
    stops the integral at the limit; for an FIR controller such as the seed's PD
    it changes nothing (there is no state to wind up). Without ``anti_windup`` the
    state evolves as if unsaturated.

    Parameters
    ----------
    tf : DiscreteTF or sequence of float
        The controller, or its ``num`` (then ``den`` is required).
    den : sequence of float, optional
        Denominator when ``tf`` is a numerator.
    output_limit_v : float
        Symmetric output limit [V], > 0 (``inf``: none).
    anti_windup : bool
        Back-calculate the state when saturated (see above).

    Attributes
    ----------
    saturated : bool
        Whether the last :meth:`step` clamped its output.
    last_unsat_v : float
        The last output before clamping [V].
    """

    __slots__ = (
        "_a",
        "_b",
        "_n",
        "_z",
        "anti_windup",
        "last_unsat_v",
        "output_limit_v",
        "saturated",
        "tf",
    )

    def __init__(
        self,
        tf: DiscreteTF | Sequence[float],
        den: Sequence[float] | None = None,
        *,
        output_limit_v: float = math.inf,
        anti_windup: bool = True,
    ) -> None:
        if isinstance(tf, DiscreteTF):
            if den is not None:
                raise ValidationError("give either a DiscreteTF or num and den, not both")
        else:
            if den is None:
                raise ValidationError("den is required when tf is a numerator", field="den")
            tf = DiscreteTF(tuple(tf), tuple(den))
        limit = float(output_limit_v)
        if not limit > 0:
            raise ValidationError(
                f"output_limit_v {output_limit_v} must be > 0", field="output_limit_v"
            )
        self.tf = tf
        self._b = [float(x) for x in tf.num]
        self._a = [float(x) for x in tf.den]
        self._n = len(self._a) - 1
        self._z = [0.0] * self._n
        self.output_limit_v = limit
        self.anti_windup = bool(anti_windup)
        self.saturated = False
        self.last_unsat_v = 0.0

    @classmethod
    def from_file(cls, doc: ControllerFile) -> ControllerStepper:
        """A stepper with the file's transfer function, limit and anti-windup flag."""
        return cls(
            DiscreteTF.from_file(doc),
            output_limit_v=doc.output_limit_v,
            anti_windup=doc.anti_windup,
        )

    def reset(self) -> None:
        """Zero the internal state (as before the first sample)."""
        z = self._z
        for i in range(self._n):
            z[i] = 0.0
        self.saturated = False
        self.last_unsat_v = 0.0

    def step(self, err_m: float) -> float:
        """One sample: position error [m] in, (saturated) output [V] out."""
        b = self._b
        z = self._z
        n = self._n
        y = b[0] * err_m + z[0] if n else b[0] * err_m
        lim = self.output_limit_v
        if y > lim:
            u = lim
            self.saturated = True
        elif y < -lim:
            u = -lim
            self.saturated = True
        else:
            u = y
            self.saturated = False
        self.last_unsat_v = y
        if n:
            a = self._a
            fb = u if self.anti_windup else y
            if n == 1:
                z[0] = b[1] * err_m - a[1] * fb
            else:
                for i in range(n - 1):
                    z[i] = z[i + 1] + b[i + 1] * err_m - a[i + 1] * fb
                z[n - 1] = b[n] * err_m - a[n] * fb
        return u
