"""A linear discrete plant advanced one sample at a time in plain floats (no numpy per tick)."""

from __future__ import annotations

from common.errors import ValidationError
from common.models.linear import StateSpaceModel, plant_discrete
from common.models.params import PlantParams

__all__ = ["PlantStepper"]


def _selector(row: list[float]) -> int | None:
    """Index i when ``row`` is the unit vector e_i, else None."""
    ones = [i for i, v in enumerate(row) if v == 1.0]
    if len(ones) == 1 and all(v == 0.0 for i, v in enumerate(row) if i != ones[0]):
        return ones[0]
    return None


class PlantStepper:
    """x[k+1] = A x[k] + B u[k], y[k] = C x[k] for a ZOH-discrete plant.

    Order of use in a tick: read :attr:`base_m` (y[k]), compute u[k], then
    :meth:`step` (u[k]) advances to x[k+1] and returns the new base position. The
    model is linear (no friction, saturation or quantisation: that is the
    simulated stage's job); it serves the benchmark and tests.

    Parameters
    ----------
    plant : FlexibleParams, MassDamperParams or StateSpaceModel
        Parameters (discretised here) or an already discrete single-input model
        with D = 0.
    sample_rate_hz : float, optional
        Loop rate [Hz]; required with parameters, ignored for a discrete model.

    Attributes
    ----------
    base_m : float
        First output (base position [m]) at the current state.
    tip_m : float
        Second output (tip position [m]); equals ``base_m`` for one-output plants.
    """

    __slots__ = (
        "_a", "_b", "_c_base", "_c_tip", "_coef4", "_i_base", "_i_tip", "_n", "_x",
        "base_m", "model", "tip_m",
    )  # fmt: skip

    def __init__(self, plant: PlantParams | StateSpaceModel, sample_rate_hz: float | None = None):
        if isinstance(plant, StateSpaceModel):
            model = plant
            if not model.is_discrete:
                raise ValidationError("PlantStepper needs a discrete model", field="plant")
        else:
            if sample_rate_hz is None:
                raise ValidationError("sample_rate_hz is required", field="sample_rate_hz")
            model = plant_discrete(plant, sample_rate_hz)
        if model.B.shape[1] != 1 or (model.D != 0).any():
            raise ValidationError("PlantStepper needs one input and D = 0", field="plant")
        self.model = model
        self._n = model.order
        self._a = [tuple(float(v) for v in row) for row in model.A]
        self._b = [float(v) for v in model.B[:, 0]]
        self._c_base = [float(v) for v in model.C[0]]
        tip_row = model.C[1] if model.C.shape[0] > 1 else model.C[0]
        self._c_tip = [float(v) for v in tip_row]
        # a 4-state plant steps through one flat tuple unpacked into locals (fastest in CPython)
        self._coef4 = (
            tuple(float(v) for v in model.A.ravel()) + tuple(self._b) if self._n == 4 else ()
        )
        # outputs that pick one state (eqs. 1 and 3 do) are read without a dot product
        self._i_base = _selector(self._c_base)
        self._i_tip = _selector(self._c_tip)
        self._x = [0.0] * self._n
        self.base_m = 0.0
        self.tip_m = 0.0

    @property
    def state(self) -> tuple[float, ...]:
        """The current state x[k] (a copy)."""
        return tuple(self._x)

    def reset(self, x0: tuple[float, ...] | list[float] | None = None) -> None:
        """Set the state to ``x0`` (default rest at 0) and update the outputs."""
        if x0 is None:
            x0 = [0.0] * self._n
        if len(x0) != self._n:
            raise ValidationError(f"x0 has {len(x0)} states, the plant {self._n}", field="x0")
        for i in range(self._n):
            self._x[i] = float(x0[i])
        self._outputs()

    def _outputs(self) -> None:
        x = self._x
        cb, ct = self._c_base, self._c_tip
        yb = 0.0
        yt = 0.0
        for i in range(self._n):
            yb += cb[i] * x[i]
            yt += ct[i] * x[i]
        self.base_m = yb
        self.tip_m = yt

    def step(self, u_v: float) -> float:
        """Advance one sample with input ``u_v`` [V]; return the new base position [m]."""
        x = self._x
        a = self._a
        b = self._b
        if self._n == 4:
            (a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23,
             a30, a31, a32, a33, b0, b1, b2, b3) = self._coef4  # fmt: skip
            x0, x1, x2, x3 = x
            x[0] = a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b0 * u_v
            x[1] = a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b1 * u_v
            x[2] = a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b2 * u_v
            x[3] = a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b3 * u_v
            ib, it = self._i_base, self._i_tip
            if ib is not None and it is not None:
                self.base_m = base = x[ib]
                self.tip_m = x[it]
                return base
            self._outputs()
            return self.base_m
        old = tuple(x)
        n = self._n
        for i in range(n):
            row = a[i]
            acc = b[i] * u_v
            for j in range(n):
                acc += row[j] * old[j]
            x[i] = acc
        self._outputs()
        return self.base_m
