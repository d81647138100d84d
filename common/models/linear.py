"""Linear state-space models of the plant: continuous (eqs. 1 and 3) and ZOH-discrete."""

from __future__ import annotations

from dataclasses import astuple, dataclass

import numpy as np

from common.checks import positive
from common.errors import ValidationError
from common.models.params import FlexibleParams, MassDamperParams, PlantParams

__all__ = ["StateSpaceModel", "continuous_ss", "discretize", "plant_discrete"]


@dataclass(frozen=True, eq=False)
class StateSpaceModel:
    """x' = A x + B u, y = C x + D u (continuous) or x[k+1] = A x[k] + B u[k] (discrete).

    Parameters
    ----------
    A, B, C, D : numpy.ndarray
        Matrices of shapes (n, n), (n, m), (p, n), (p, m).
    dt_s : float or None
        Sample period [s]; ``None`` for a continuous-time model.
    states, inputs, outputs : tuple of str
        Names of the states, inputs and outputs (SI unit in each name).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt_s: float | None = None
    states: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = self.A.shape[0]
        if self.A.shape != (n, n) or self.B.shape[0] != n or self.C.shape[1] != n:
            raise ValidationError(
                f"inconsistent state-space shapes A {self.A.shape}, B {self.B.shape}, "
                f"C {self.C.shape}, D {self.D.shape}"
            )
        if self.D.shape != (self.C.shape[0], self.B.shape[1]):
            raise ValidationError(f"D has shape {self.D.shape}, expected (p, m)")

    @property
    def order(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def is_discrete(self) -> bool:
        """True for a sampled model (``dt_s`` set)."""
        return self.dt_s is not None

    @property
    def sample_rate_hz(self) -> float | None:
        """1 / ``dt_s`` [Hz], or ``None`` when continuous."""
        return None if self.dt_s is None else 1.0 / self.dt_s

    def poles(self) -> np.ndarray:
        """Eigenvalues of A (s-plane [1/s] if continuous, z-plane if discrete)."""
        return np.linalg.eigvals(self.A).astype(complex)


def continuous_ss(params: PlantParams) -> StateSpaceModel:
    """Continuous-time state space of the seed's plant model, input u [V].

    Flexible two-mass (eq. 3): states [y_b, ẏ_b, y_t, ẏ_t], outputs [y_b, y_t] [m].
    Mass–damper (eq. 1, K_m / (M s² + b s)): states [y_b, ẏ_b], output [y_b] [m].

    Parameters
    ----------
    params : FlexibleParams or MassDamperParams

    Returns
    -------
    StateSpaceModel
        With ``dt_s = None``.
    """
    if isinstance(params, FlexibleParams):
        mb, mt, bb, bt, kt, km = astuple(params)  # field order m_b, m_t, b_b, b_t, k_t, k_m
        A = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [-kt / mb, -(bb + bt) / mb, kt / mb, bt / mb],
                [0.0, 0.0, 0.0, 1.0],
                [kt / mt, bt / mt, -kt / mt, -bt / mt],
            ]
        )
        B = np.array([[0.0], [km / mb], [0.0], [0.0]])
        C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        return StateSpaceModel(
            A,
            B,
            C,
            np.zeros((2, 1)),
            None,
            states=("base_m", "base_m_s", "tip_m", "tip_m_s"),
            inputs=("u_v",),
            outputs=("base_m", "tip_m"),
        )
    if isinstance(params, MassDamperParams):
        A = np.array([[0.0, 1.0], [0.0, -params.b / params.m]])
        B = np.array([[0.0], [params.k_m / params.m]])
        C = np.array([[1.0, 0.0]])
        return StateSpaceModel(
            A,
            B,
            C,
            np.zeros((1, 1)),
            None,
            states=("base_m", "base_m_s"),
            inputs=("u_v",),
            outputs=("base_m",),
        )
    raise ValidationError(f"unsupported parameter set {type(params).__name__}", field="params")


def _check_rate(sample_rate_hz: float) -> float:
    return positive("sample_rate_hz", sample_rate_hz)


def discretize(model: StateSpaceModel, dt_s: float) -> StateSpaceModel:
    """Zero-order-hold discretisation (MATLAB ``c2d(sys, Ts)``, as the appendix does).

    Parameters
    ----------
    model : StateSpaceModel
        A continuous model.
    dt_s : float
        Sample period [s], > 0.

    Returns
    -------
    StateSpaceModel
        The sampled model, same state/input/output names.
    """
    if model.is_discrete:
        raise ValidationError(f"model is already discrete (dt_s {model.dt_s})", field="dt_s")
    rate = 1.0 / positive("dt_s", dt_s)
    Ad, Bd = _zoh(np.asarray(model.A), np.asarray(model.B), 1.0 / rate)
    Cd, Dd = model.C, model.D
    return StateSpaceModel(
        np.asarray(Ad),
        np.asarray(Bd),
        np.asarray(Cd),
        np.asarray(Dd),
        1.0 / rate,
        states=model.states,
        inputs=model.inputs,
        outputs=model.outputs,
    )


def plant_discrete(params: PlantParams, sample_rate_hz: float) -> StateSpaceModel:
    """The plant of ``params`` ZOH-discretised at ``sample_rate_hz`` [Hz]."""
    return discretize(continuous_ss(params), 1.0 / _check_rate(sample_rate_hz))


def _zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold: ``scipy.signal.cont2discrete(..., "zoh")``'s A and B, step for step.

    The same ``expm`` of the same block matrix ``[[A, B], [0, 0]] dt``, so the same
    bits, without importing ``scipy.signal`` (about 1 s of CPU: the loop process
    checks the start-up deployment's stability with this and needs nothing else of it).
    """
    from scipy import linalg

    em_upper = np.hstack((a, b))
    em_lower = np.hstack((np.zeros((b.shape[1], a.shape[0])), np.zeros((b.shape[1], b.shape[1]))))
    ms = linalg.expm(dt_s * np.vstack((em_upper, em_lower)))[: a.shape[0], :]
    return ms[:, 0 : a.shape[1]], ms[:, a.shape[1] :]
