"""Per-run knobs prepared off the loop: the loop's thread only swaps them in.

Reference: the old path (``configure_run(tip_mass_kg=...)``, which discretises on
the calling thread) run on a second, identical stage; the same samples bit for bit.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import pytest

from common.errors import ValidationError
from target.drivers import get_driver
from target.drivers.base import PreparedRun
from tests.target.conftest import RATE_HZ, load_example, loop_samples, plan_move, run_ticks


def test_applying_a_prepared_tip_mass_takes_well_under_the_discretisation():
    """< 200 us median (goal 50 us; generous for a loaded machine), vs ~ms to prepare."""
    drv = get_driver("sim")
    drv.open(RATE_HZ)
    try:
        prepared = [drv.prepare_run(tip_mass_kg=1.5 + 0.01 * k) for k in range(20)]
        apply_s, prepare_s = [], []
        for p in prepared:
            t0 = time.perf_counter()
            drv.configure_run(p)
            apply_s.append(time.perf_counter() - t0)
            assert drv.plant.tip_mass_kg == p.tip_mass_kg
        for k in range(5):
            t0 = time.perf_counter()
            drv.prepare_run(tip_mass_kg=2.0 + 0.01 * k)
            prepare_s.append(time.perf_counter() - t0)
        assert statistics.median(apply_s) < 200e-6
        assert statistics.median(apply_s) < statistics.median(prepare_s)
    finally:
        drv.close()


def test_prepared_and_direct_tip_mass_give_identical_stage_readings():
    stages = [get_driver("sim"), get_driver("sim")]
    for d in stages:
        d.open(RATE_HZ)
        d.enable()
    try:
        stages[0].configure_run(stages[0].prepare_run(tip_mass_kg=1.77, tip_offset_m=0.01))
        stages[1].plant.set_tip_mass(1.77)
        stages[1].plant.displace_tip(0.01)
        for k in range(500):
            got = []
            for d in stages:
                d.write(2.0 if k < 100 else 0.0)
                got.append(dataclasses.astuple(d.read()))
            assert got[0] == got[1]
    finally:
        for d in stages:
            d.close()


def test_prepare_validates_and_does_not_change_the_stage():
    drv = get_driver("sim")
    drv.open(RATE_HZ)
    try:
        before = drv.plant.tip_mass_kg
        with pytest.raises(ValidationError, match="tip_mass_kg"):
            drv.prepare_run(tip_mass_kg=-1.0)
        p = drv.prepare_run(tip_mass_kg=2.2)
        assert drv.plant.tip_mass_kg == before
        assert isinstance(p, PreparedRun) and p.tip_mass_kg == 2.2
        drv.set_plant(drv.plant_file)  # a new simulated plant: the prepared one is recomputed
        drv.configure_run(p)
        assert drv.plant.tip_mass_kg == 2.2
    finally:
        drv.close()


def test_move_with_prepared_tip_mass_records_the_same_samples(sim_loop):
    """What the service does (prepared in the handler) vs the loop preparing at start."""
    runs = []
    for prepare in (False, True):
        loop = sim_loop(shaper=load_example("pickplace.yaml"))
        ms = plan_move(loop, position_m=0.3, dwell_s=0.5, shaper="pickplace", tip_mass_kg=1.9)
        if prepare:
            ms = dataclasses.replace(ms, prepared_run=loop.driver.prepare_run(tip_mass_kg=1.9))
        loop.start_move(ms)
        run_ticks(loop)
        assert loop.driver.plant.tip_mass_kg == 1.9
        runs.append(loop_samples(loop))
    assert len(runs[0]) > 1000
    assert runs[0].tobytes() == runs[1].tobytes()
