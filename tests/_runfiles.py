"""Helpers shared by the recorder, recovery and loader tests: sample arrays and real runs."""

from __future__ import annotations

import contextlib
import os
import subprocess
from pathlib import Path

import numpy as np

from common.wire import FLAG_BITS, SAMPLE_DTYPE, SAMPLE_FIELDS

__all__ = [
    "METADATA",
    "bits",
    "closed_loop_samples",
    "make_samples",
    "record_run",
    "seed_metadata",
    "tmpfs",
]

METADATA = {
    "stage_id": "stage1",
    "move_id": "m1",
    "tag": "unit-test",
    "sample_rate_hz": "1000.0",
    "software_version": "0.1.0",
    "tip_mass_kg": "1.481",
    "plant": "kind: plant\nname: table2\n",
    "controller": "kind: controller\nname: seed-pd\nnum: [2750, -2612.5]\nden: [1, 0]\n",
    "shaper": "",
    "move": '{"position_m": 1.0, "profile": "ramp"}',
}


#: The repository's examples/ (the seed's Table 2 plant and PD, its shapers).
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def seed_metadata(run_id: str, *, tag: str, tip_mass_kg: float, shaper_yaml: str = "") -> dict:
    """A run's metadata as a target on the seed's stage writes it: examples/table2.yaml
    and examples/seed-pd.yaml, the move ``position_m`` 1.0 ``ramp``, ``move_id`` the
    run id's last part."""
    return {
        **METADATA,
        "move_id": run_id.rsplit("-", 1)[-1],
        "tag": tag,
        "tip_mass_kg": str(tip_mass_kg),
        "plant": (EXAMPLES / "table2.yaml").read_text(),
        "controller": (EXAMPLES / "seed-pd.yaml").read_text(),
        "shaper": shaper_yaml,
    }


def make_samples(n: int, *, start_seq: int = 0, rate_hz: float = 1000.0, seed: int = 0):
    """``n`` samples with distinct, awkward values: random floats over many decades,
    float32 timing fields, flag bits, and NaN ground truth every 7th sample."""
    rng = np.random.default_rng(seed)
    out = np.zeros(n, SAMPLE_DTYPE)
    out["seq"] = np.arange(start_seq, start_seq + n, dtype=np.uint64)
    out["t_s"] = out["seq"] / rate_hz
    for name in SAMPLE_FIELDS:
        if name in ("seq", "t_s", "flags"):
            continue
        scale = 10.0 ** rng.integers(-9, 3, n)
        out[name] = rng.standard_normal(n) * scale
    out["flags"] = rng.integers(0, 1 << 7, n) | FLAG_BITS["recording"]
    out["tip_m"][::7] = np.nan
    out["base_true_m"][3::7] = np.inf
    return out


def closed_loop_samples(
    sim, ref_raw_m, ref_m, *, rng, accel_noise_v: float, accel_offset_v: float = 0.0, t_s=None
) -> np.ndarray:
    """The samples a target records of a simulated closed-loop move.

    Parameters
    ----------
    sim : common.models.ClosedLoopResponse
        ``simulate_closed_loop`` of the move (``t_s``, ``base_m``, ``tip_m``, ``u_v``).
    ref_raw_m, ref_m : array_like
        The profile and the (shaped) reference the loop followed [m].
    rng : numpy.random.Generator
        Draws the accelerometer's noise.
    accel_noise_v, accel_offset_v : float
        The accelerometer's Gaussian noise (standard deviation) and offset [V].
    t_s : array_like, optional
        Sample times [s] (default ``sim.t_s``).

    Returns
    -------
    numpy.ndarray of SAMPLE_DTYPE
        The base quantised to the encoder's 1 µm, the true base and tip, the
        accelerometer at 1 V/g of the tip's acceleration (twice differentiated),
        ``u_v`` and the following error.
    """
    t = sim.t_s if t_s is None else t_s
    n = len(ref_m)
    out = np.zeros(n, SAMPLE_DTYPE)
    out["seq"] = np.arange(n)
    out["t_s"] = t
    out["ref_raw_m"] = ref_raw_m
    out["ref_m"] = ref_m
    out["base_m"] = np.round(sim.base_m / 1e-6) * 1e-6
    out["base_true_m"] = sim.base_m
    out["tip_m"] = sim.tip_m
    accel = np.gradient(np.gradient(sim.tip_m, t), t)
    out["accel_v"] = accel / 9.81 + accel_offset_v + accel_noise_v * rng.standard_normal(n)
    out["u_v"] = sim.u_v
    out["err_m"] = ref_m - out["base_m"]
    return out


def record_run(
    run_dir: Path,
    run_id: str,
    samples,
    *,
    batch: int = 50,
    events=(),
    metadata: dict | None = None,
    **finish,
):
    """Record ``samples`` as one run with a real Recorder; return the Recorder's status.

    ``metadata`` is the run's (default :data:`METADATA`); the file is
    ``run_dir / f"{run_id}.mcap"``.
    """
    from target.runfiles.recorder import Recorder

    with Recorder(run_dir, fsync=False) as rec:
        meta = METADATA if metadata is None else metadata
        rec.start_run(run_id, meta, time_origin_ns=1_700_000_000_000_000_000)
        for event in events:
            rec.event(event)
        for i in range(0, len(samples), batch):
            rec.write(samples[i : i + batch])
        rec.finish_run(**finish)
    return rec.status()


def bits(values) -> np.ndarray:
    """The raw bits of an array (so NaN payloads compare too)."""
    values = np.ascontiguousarray(values)
    return values.view(f"u{values.dtype.itemsize}")


@contextlib.contextmanager
def tmpfs(path: Path, options: str):
    """Mount a tmpfs at ``path`` (root only); yields False when mounting is not possible."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        yield False
        return
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
        capture_output=True,
        check=False,
    )
    if done.returncode != 0:
        yield False
        return
    try:
        yield True
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, check=False)
