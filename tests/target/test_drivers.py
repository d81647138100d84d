"""The Driver contract (target/drivers/base.py), run against every back end.

``DriverContract`` holds the tests any driver must pass; ``TestSimDriver`` runs
them on the simulated stage, ``tests/target/test_zenoh_io.py`` on the remote
I/O driver, ``tests/target/test_cia402.py`` on the CiA 402 driver against the
drive emulator, and ``TestHardwareDriver`` on real hardware, only when
``LSCTL_HW_DRIVER`` names a registered driver (options as JSON in
``LSCTL_HW_OPTIONS``), as python-can's hardware tests do.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from common.errors import StateError, ValidationError
from common.lab_defaults import TABLE2_PARAMS
from common.schemas import PlantFile, SimParams
from target.drivers import DRIVERS, get_driver
from target.drivers.base import Driver, Sensors
from target.drivers.sim import SimDriver

_TABLE2 = dict(TABLE2_PARAMS)  # the seed lab report, Table 2


class DriverContract:
    """What every driver guarantees; subclasses provide :meth:`make`."""

    rate_hz = 1000.0
    #: does configure_run accept per-run knobs (simulated stages only)?
    simulated = True

    def make(self) -> Driver:
        raise NotImplementedError

    @pytest.fixture
    def drv(self):
        d = self.make()
        d.open(self.rate_hz)
        yield d
        d.close()

    def test_read_before_open_reports_not_open(self):
        d = self.make()
        try:
            s = d.read()
            assert isinstance(s, Sensors)
            assert not s.ok and s.reason == "driver not open"
            d.write(1.0)  # ignored, no exception
        finally:
            d.close()

    def test_read_returns_the_same_sensors_object(self, drv):
        s1 = drv.read()
        drv.write(0.0)
        s2 = drv.read()
        assert s1 is s2 is drv.sensors
        assert s2.ok, s2.reason
        assert math.isfinite(s2.base_m) and math.isfinite(s2.accel_v)

    def test_write_survives_non_finite_commands(self, drv):
        drv.enable()
        for u in (math.nan, math.inf, -math.inf):
            drv.write(u)
            assert drv.read().ok, drv.sensors.reason

    def test_enable_disable(self, drv):
        assert not drv.enabled
        drv.enable()
        assert drv.enabled
        drv.disable()
        assert not drv.enabled

    def test_close_is_idempotent_and_final(self):
        d = self.make()
        d.open(self.rate_hz)
        d.enable()
        d.close()
        d.close()
        assert not d.is_open and not d.enabled
        assert not d.read().ok
        with pytest.raises(StateError):
            d.open(self.rate_hz)

    def test_context_manager_closes(self):
        with self.make() as d:
            d.open(self.rate_hz)
            assert d.is_open
        assert not d.is_open

    def test_bad_rate_is_refused(self):
        with self.make() as d, pytest.raises(ValidationError, match="sample_rate_hz"):
            d.open(0.0)

    def test_configure_run(self, drv):
        if self.simulated:
            drv.configure_run(tip_mass_kg=1.77, tip_offset_m=0.01)
        else:
            with pytest.raises(ValidationError, match="tip_mass_kg"):
                drv.configure_run(tip_mass_kg=1.77)
        drv.configure_run()  # nothing asked: always fine


class TestSimDriver(DriverContract):
    def make(self) -> Driver:
        return get_driver("sim")

    def test_disabled_amplifier_applies_zero(self, drv):
        for _ in range(100):
            drv.write(10.0)
        assert drv.plant.u_applied_v == 0.0
        assert drv.read().base_true_m == 0.0
        drv.enable()
        for _ in range(100):
            drv.write(10.0)
        assert drv.plant.u_applied_v == 10.0
        assert drv.read().base_true_m > 0.0
        drv.disable()
        drv.write(10.0)
        assert drv.plant.u_applied_v == 0.0

    def test_truth_beside_sensors(self, drv):
        drv.enable()
        for _ in range(300):
            drv.write(5.0)
        s = drv.read()
        assert 0.0 <= s.base_true_m - s.base_m < 1e-6 + 1e-12  # 1 µm encoder
        assert s.tip_m != s.base_true_m

    def test_tip_offset_displaces_the_tip_at_rest(self, drv):
        drv.configure_run(tip_offset_m=0.02)
        s = drv.read()
        assert s.tip_m - s.base_true_m == pytest.approx(0.02, abs=1e-12)
        # the accelerometer sees the spring: a = -k_t x / m_t (true k_t, tip 1.481 kg)
        k_t = SimParams().true_params["k_t"]
        drv.write(0.0)
        a = (drv.read().accel_v - SimParams().accelerometer.bias_v) * 9.81
        assert a == pytest.approx(-k_t * 0.02 / 1.481, rel=0.05)  # 0.01 V noise

    def test_inject_faults(self, drv):
        drv.inject_fault("nan")
        assert math.isnan(drv.read().base_m)
        drv.inject_fault("clear")
        assert math.isfinite(drv.read().base_m)
        drv.inject_fault("encoder-glitch", counts=500)
        assert drv.read().base_m == pytest.approx(500e-6, abs=1e-9)
        with pytest.raises(ValidationError, match="accel-stuck"):
            drv.inject_fault("bogus")

    def test_over_speed_shows_in_sensors(self):
        from common.schemas import AmplifierParams, FrictionParams

        free = SimParams(
            friction=FrictionParams(coulomb_n=0, stiction_n=0, viscous_quadratic_n_s2_m2=0),
            amplifier=AmplifierParams(no_load_speed_m_s=None),  # an ideal force source
        )
        with SimDriver(PlantFile(name="f", params=_TABLE2, sim=free)) as drv:
            drv.open(1000.0)
            drv.enable()
            for _ in range(3000):
                drv.write(10.0)
                if not drv.read().ok:
                    break
            assert drv.sensors.reason == "encoder over-speed"
            assert drv.plant.base_velocity_m_s > 1.25  # the card's limit

    def test_default_stage_cannot_reach_the_encoder_limit_at_10_v(self, drv):
        # terminal speed where the force-speed line of the amplifier meets the friction:
        # K_m·10·(1 − v/v_nl) = F_c + b_b·v + c_q·v²  (the defaults: v = 1.109 m/s)
        sim = SimParams()
        k_m, v_nl = _TABLE2["k_m"], sim.amplifier.no_load_speed_m_s
        b_b, c_q, f_c = sim.true_params["b_b"], sim.friction.viscous_quadratic_n_s2_m2, 4.0
        b = b_b + k_m * 10.0 / v_nl
        v_term = (-b + math.sqrt(b * b + 4 * c_q * (k_m * 10.0 - f_c))) / (2 * c_q)
        drv.enable()
        for _ in range(3000):
            drv.write(10.0)
        assert drv.read().ok
        assert v_term < 1.25
        assert drv.plant.base_velocity_m_s == pytest.approx(v_term, rel=2e-3)
        drv.inject_fault("over-speed")
        assert drv.read().reason == "encoder over-speed"

    def test_plant_file_and_path(self, tmp_path):
        from target.sim_plant import default_plant

        text = (
            "kind: plant\nname: p\nparams: {m_b: 12.8, m_t: 1.5, b_b: 45, k_t: 333,"
            " b_t: 3.2, k_m: 13}\nsim: {tip_mass_kg: 2.31}\n"
        )
        path = tmp_path / "p.yaml"
        path.write_text(text)
        with SimDriver(path) as d:
            d.open(500.0)
            assert d.plant.tip_mass_kg == 2.31
            assert d.plant.dt_s == 0.002
        with pytest.raises(ValidationError, match="flexible-two-mass"):
            SimDriver(PlantFile(name="md", model="mass-damper", params={"m": 1, "b": 1, "k_m": 1}))
        assert SimDriver().plant_file == default_plant()

    def test_set_plant_keeps_position(self, drv):
        drv.enable()
        for _ in range(200):
            drv.write(4.0)
        x = drv.read().base_true_m
        drv.set_plant(
            PlantFile(name="q", params=drv.plant_file.params, sim=SimParams(support=None))
        )
        assert drv.read().base_true_m == pytest.approx(x, abs=1e-12)
        assert drv.plant.sim.support is None

    def test_unknown_kwargs_are_errors(self):
        with pytest.raises(TypeError):
            get_driver("sim", bogus=1)


_HW = os.environ.get("LSCTL_HW_DRIVER")


@pytest.mark.hardware
@pytest.mark.skipif(not _HW, reason="set LSCTL_HW_DRIVER to run against real hardware")
class TestHardwareDriver(DriverContract):
    simulated = False

    def make(self) -> Driver:
        return get_driver(_HW, **json.loads(os.environ.get("LSCTL_HW_OPTIONS", "{}")))


# --------------------------------------------------------------------------- registry


def test_registry_names():
    assert DRIVERS["sim"] == ("target.drivers.sim", "SimDriver")
    assert DRIVERS["zenoh-io"] == ("target.drivers.zenoh_io", "ZenohIODriver")
    # its contract run against the drive emulator: tests/target/test_cia402.py
    assert DRIVERS["cia402"] == ("target.drivers.cia402", "Cia402Driver")


def test_unknown_driver_lists_known_names():
    with pytest.raises(ValidationError, match="cia402, sim, zenoh-io") as info:
        get_driver("ethercat")
    assert info.value.field == "driver"


def test_registry_imports_lazily():
    code = (
        "import sys, target.drivers; "
        "print(int('zenoh' in sys.modules), int('target.drivers.sim' in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["0", "0"]
