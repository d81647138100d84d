"""Synthetic free responses with known frequency and damping (shared by pipeline tests).

The envelope follows the seed's observation (Figure 8 and the text after Table 3):
a faster decay while the base still moves (track friction), a slower one once it
stops (structural damping only).
"""

from __future__ import annotations

import numpy as np

FS_HZ = 1000.0


def free_response(
    rng: np.random.Generator,
    *,
    damped_freq_hz: float = 2.5,
    zeta_moving: float = 0.06,
    zeta_stopped: float = 0.0178,
    t_stop_s: float | None = 1.6,
    noise: float = 0.01,
    offset: float = 0.3,
    duration_s: float = 8.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, x, base_m): a unit-amplitude damped cosine at ``damped_freq_hz`` whose decay
    rate switches from ζ_moving to ζ_stopped at ``t_stop_s`` (None: ζ_stopped throughout),
    plus white noise of rms ``noise`` and an offset; base motion stops at the switch."""
    t = np.arange(0.0, duration_s, 1.0 / FS_HZ)
    wd = 2 * np.pi * damped_freq_hz

    def sigma(z: float) -> float:
        return z * wd / np.sqrt(1 - z**2)

    if t_stop_s is None:
        env = np.exp(-sigma(zeta_stopped) * t)
        base = np.zeros_like(t)
    else:
        s1, s2 = sigma(zeta_moving), sigma(zeta_stopped)
        env = np.where(t < t_stop_s, np.exp(-s1 * t), np.exp(-s1 * t_stop_s - s2 * (t - t_stop_s)))
        base = np.where(t < t_stop_s, 0.02 * np.exp(-s1 * t) * np.sin(wd * t + 1.0), 0.0)
    x = env * np.cos(wd * t) + offset + noise * rng.standard_normal(t.size)
    base = np.round((base + 1e-6 * rng.standard_normal(t.size)) / 1e-6) * 1e-6  # 1 µm encoder
    return t, x, base
