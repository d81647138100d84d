"""The seed's eq. (3), written out by hand in the tests as an independent reference.

The flexible two-mass stage: states ``[y_b, v_b, y_t, v_t]``, input the amplifier
command [V], outputs base and tip position [m]; parameters as Table 2's keys
(``m_b``, ``m_t`` [kg], ``b_b``, ``b_t`` [N·s/m], ``k_t`` [N/m], ``k_m`` [N/V]).
It is kept apart from ``common.models`` on purpose: the tests compare that code
(and the simulated stage) with this transcription of the paper.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["eq3"]


def eq3(p: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C, D)`` of eq. (3), continuous time, for the parameters ``p``."""
    mb, mt, bb, bt, kt, km = (p[k] for k in ("m_b", "m_t", "b_b", "b_t", "k_t", "k_m"))
    A = np.array(
        [
            [0, 1, 0, 0],
            [-kt / mb, -(bt + bb) / mb, kt / mb, bt / mb],
            [0, 0, 0, 1],
            [kt / mt, bt / mt, -kt / mt, -bt / mt],
        ]
    )
    B = np.array([[0], [km / mb], [0], [0]])
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    return A, B, C, np.zeros((2, 1))
