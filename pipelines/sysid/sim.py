"""Fast, exact linear simulation for system identification: a modal ``lsim``.

An identification objective simulates the model hundreds of times, so it must
cost well under a millisecond for 3500 samples. A single transfer function
through ``scipy.signal.lfilter`` is that fast, but at 1 kHz the closed-loop
poles crowd near z = 1 and the polynomial coefficients lose about six digits
(0.8 µm error on a 1 m ramp, comparable to the encoder's 1 µm quantum). The
modal form keeps full precision at the same speed: with A = V Λ V⁻¹ each mode
is a first-order recursion q_i[k+1] = λ_i q_i[k] + (V⁻¹B)_i u[k], which
``lfilter`` runs in C; y = Re(C V q) + D u. Conjugate pairs are run once.
A defective or badly conditioned A (repeated poles, e.g. a controller with
several poles at z = 0) falls back to the plain state recursion.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

__all__ = ["modal_lsim"]

_COND_MAX = 1e8
_IMAG_TOL = 1e-12


def _loop_lsim(A, B, C, D, u):
    x = np.zeros(A.shape[0])
    b = B[:, 0]
    y = np.empty((C.shape[0], u.size))
    for k, uk in enumerate(u):
        y[:, k] = C @ x + D[:, 0] * uk
        x = A @ x + b * uk
    return y


def modal_lsim(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, u: np.ndarray
) -> np.ndarray:
    """Response of a discrete single-input model from rest, x[0] = 0.

    Parameters
    ----------
    A, B, C, D : numpy.ndarray
        Discrete state space, shapes (n, n), (n, 1), (p, n), (p, 1).
    u : numpy.ndarray
        Input, one sample per tick (units of the model's input).

    Returns
    -------
    numpy.ndarray
        Outputs, shape (p, len(u)), units of the model's outputs.
    """
    u = np.asarray(u, dtype=float).ravel()
    lam, V = np.linalg.eig(A)
    if np.linalg.cond(V) > _COND_MAX:
        return _loop_lsim(A, B, C, D, u)
    b = np.linalg.solve(V, B[:, 0].astype(complex))
    c = C @ V
    y = np.outer(D[:, 0], u)
    for i, li in enumerate(lam):
        if li.imag < -_IMAG_TOL * max(1.0, abs(li)):
            continue  # its conjugate carries it
        pair = li.imag > _IMAG_TOL * max(1.0, abs(li))
        gain = c[:, i] * b[i]  # invariant to the eigenvector's scale and phase
        if pair:
            q = lfilter([0.0, 1.0], [1.0, -li], u.astype(complex))
            y += 2.0 * np.real(np.outer(gain, q))
        else:
            q = lfilter([0.0, 1.0], [1.0, -li.real], u)
            y += np.outer(gain.real, q)
    return y
