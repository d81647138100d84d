"""Configuration of one target process: a YAML file, overridden by command-line flags.

Example ``target.yaml`` (every key optional; unknown keys are errors)::

    kind: target
    stage_id: stage1
    driver: sim
    driver_options: {}
    listen: tcp/127.0.0.1:7447
    connect: []
    data_dir: ./target-data
    rate_hz: 1000
    virtual_clock: false
    plant: examples/table2.yaml
    rt_priority: 80          # SCHED_FIFO when permitted; reported when not
    cpus: [1]
    switch_interval_us: 50   # GIL hand-over interval (Python's default is 5000)
    zenoh_config: /etc/lsctl/zenoh-target.json5   # TLS, access control (deploy/zenoh/)
    loop_process: true       # the loop in a process of its own (docs/target.md)
    loop_cpu: 1
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic import ValidationError as PydanticValidationError

from common.errors import ValidationError
from common.pydantic_errors import validation_error
from common.wire import validate_stage_id

__all__ = ["Cia402Options", "TargetConfig", "load_config", "validate_cia402_options"]


class TargetConfig(BaseModel):
    """Everything a target process needs to start."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["target"] = "target"
    schema_version: Annotated[int, Field(ge=1, le=1)] = 1
    stage_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")] = "stage1"
    driver: str = "sim"
    driver_options: dict[str, Any] = Field(default_factory=dict)
    listen: str = "tcp/127.0.0.1:7447"
    connect: list[str] = Field(default_factory=list)
    data_dir: Path = Path("target-data")
    rate_hz: Annotated[float, Field(gt=0, le=20000, allow_inf_nan=False)] = 1000.0
    virtual_clock: bool = False
    plant: Path | None = None  # plant YAML for the simulated stage and the deployed model
    spin_us: Annotated[float, Field(ge=0, le=5000)] = 200.0
    # SCHED_FIFO of the loop thread (tried on real time, reported in status when not
    # permitted; null: do not ask) and of the process's other threads (the lowest RT
    # priority is enough to keep ordinary processes from preempting a GIL holder).
    rt_priority: Annotated[int, Field(ge=1, le=99)] | None = 80
    rt_helper_priority: Annotated[int, Field(ge=1, le=99)] | None = 1
    cpus: list[int] | None = None
    encoder_max_speed_m_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.25
    telemetry_batch: Annotated[int, Field(ge=1, le=1000)] = 50
    # The same with a virtual clock, which ticks 100-200x faster than real time: 1000
    # samples (1 s simulated) per message and recorder write, not 50 (8 % of the loop).
    telemetry_batch_virtual: Annotated[int, Field(ge=1, le=10000)] = 1000
    telemetry_period_s: Annotated[float, Field(gt=0, le=1)] = 0.02
    status_period_s: Annotated[float, Field(gt=0, le=10)] = 0.1
    post_fault_record_s: Annotated[float, Field(ge=0, le=10)] = 0.5
    lease_ms: Annotated[int, Field(ge=100, le=60000)] = 1000
    # fsync run files at each flush (survives a power cut, not only a crash of the
    # process); null: on real time, not on the virtual clock (a simulation).
    record_fsync: bool | None = None
    # Run the recorder in a child process (its per-sample Python work then does not
    # compete with the loop for the GIL); false: a thread of the target.
    recorder_process: bool = True
    # How often another Python thread must hand the GIL back [µs]: the default 5 ms
    # would make the loop wait that long behind the publisher or the recorder.
    switch_interval_us: Annotated[float, Field(ge=10, le=5000)] = 50.0
    # A Zenoh JSON5 config file the session starts from (TLS certificates, access
    # control); mode, scouting, endpoints and lease above are set over it.
    zenoh_config: Path | None = None
    # Run the loop in a process of its own (target.loop_proc), meeting this service
    # process in shared memory (target.shm): no other Python thread shares its GIL.
    # The default; false (the fallback): the loop is the main thread of this process.
    # Left unset on a CPU other than x86-64 (the shared memory relies on its store
    # order) the target runs as one process.
    loop_process: bool = True
    # The CPU the loop process pins itself to (default: ``cpus``, else unpinned).
    loop_cpu: Annotated[int, Field(ge=0)] | None = None
    # Loop process: how long without the service's heartbeat before a move in
    # progress is stopped and faults host_lost [s] (an idle stage holds).
    host_lost_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    # Loop process: how long it holds the stage with no service attached before it
    # shuts down (amplifier disabled, driver closed) [s].
    loop_orphan_s: Annotated[float, Field(gt=0, le=86400)] = 30.0
    # Loop process: samples its shared-memory ring holds (a power of two).
    loop_ring_slots: Annotated[int, Field(ge=1024, le=1 << 22)] = 1 << 17


class Cia402Options(BaseModel):
    """``driver_options`` of the ``cia402`` driver (a CiA 402 drive on CANopen).

    Every key optional; unknown keys are errors. See docs/hardware.md.
    """

    model_config = ConfigDict(extra="forbid")

    node_id: Annotated[int, Field(ge=1, le=127, strict=True)] = 1
    # cst: cyclic synchronous torque (mode 10); csv: cyclic synchronous velocity (mode 9)
    mode: Literal["cst", "csv"] = "cst"
    # python-can bus: interface, channel, bitrate; bus_options are passed on as they are
    # (socketcand: host, port; tcp_tune defaults to true there)
    interface: Annotated[str, Field(min_length=1)] = "socketcan"
    channel: Annotated[str, Field(min_length=1)] = "can0"
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 1_000_000
    bus_options: dict[str, Any] = Field(default_factory=dict)
    # the drive's EDS (default: target/eds/lsctl-drive.eds, the emulator's)
    eds: Path | None = None
    # loop volts -> drive target: CST in per mille of the rated torque (0x6071) per V,
    # CSV in the drive's velocity units (0x60FF) per V
    target_per_v: Annotated[float, Field(allow_inf_nan=False)] = 300.0
    # |target| sent at most (drive units): CST per mille, CSV velocity units
    target_limit: Annotated[int, Field(ge=1, le=2**31 - 1)] = 3000
    # position actual value (0x6064) counts -> metres
    m_per_count: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1e-6
    # the tip accelerometer: the drive's analog input object, and its units -> volts
    accel_index: Annotated[int, Field(ge=0x1000, le=0xFFFF)] = 0x2205
    accel_subindex: Annotated[int, Field(ge=0, le=0xFF)] = 1
    accel_v_per_unit: Annotated[float, Field(allow_inf_nan=False)] = 0.001
    # which RPDO (controlword, target) and TPDO (statusword, 0x6064, accelerometer)
    rpdo: Annotated[int, Field(ge=1, le=4)] = 1
    tpdo: Annotated[int, Field(ge=1, le=4)] = 1
    # consecutive ticks without a TPDO before a sensor fault
    io_timeout_ticks: Annotated[int, Field(ge=1, le=100_000)] = 3
    # how long read() waits for a TPDO that has not arrived [s]
    tpdo_wait_s: Annotated[float, Field(gt=0, le=1)] = 0.0005
    # the drive's producer heartbeat [ms] (0: none) and the consumer's timeout [ms]
    heartbeat_ms: Annotated[int, Field(ge=0, le=65535)] = 50
    heartbeat_timeout_ms: Annotated[int, Field(ge=1, le=65535)] = 150
    sdo_timeout_s: Annotated[float, Field(gt=0, le=5)] = 0.3
    # after a quick stop, disable voltage when the drive has not switched on disabled
    # by itself within this long [s] (counted in loop periods)
    quick_stop_timeout_s: Annotated[float, Field(gt=0, le=10)] = 0.5

    @model_validator(mode="after")
    def _check(self) -> Cia402Options:
        if self.target_per_v == 0:
            raise ValueError("target_per_v = 0: the drive would never move")
        if self.accel_v_per_unit == 0:
            raise ValueError("accel_v_per_unit = 0: the accelerometer would read 0 V")
        if self.heartbeat_ms and self.heartbeat_timeout_ms <= self.heartbeat_ms:
            raise ValueError(
                f"heartbeat_timeout_ms = {self.heartbeat_timeout_ms} must exceed "
                f"heartbeat_ms = {self.heartbeat_ms}"
            )
        if self.interface == "socketcand":
            missing = [k for k in ("host", "port") if k not in self.bus_options]
            if missing:
                raise ValueError(
                    "bus_options needs " + " and ".join(missing) + " for interface socketcand"
                )
        return self


def validate_cia402_options(options: dict[str, Any]) -> Cia402Options:
    """The ``cia402`` driver's options, checked (no I/O).

    Raises
    ------
    ValidationError
        Unknown key or bad value; the message names each ``driver_options.<key>``
        and its bound, ``field`` the first.
    """
    try:
        return Cia402Options.model_validate(options)
    except PydanticValidationError as err:
        # a cross-field check has no location: its message starts with the field's name
        raise validation_error(
            err, "cia402 driver", prefix="driver_options.", with_input=True
        ) from err


def load_config(path: Path | None, overrides: dict[str, Any]) -> TargetConfig:
    """Read ``path`` (YAML) if given, apply ``overrides`` (flags given on the command line).

    Raises
    ------
    ValidationError
        The file is not valid YAML, has unknown keys, or a value is out of range.
    """
    data: dict[str, Any] = {}
    if path is not None:
        try:
            loaded = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as err:
            raise ValidationError(f"target config {path}: {err}", field="config") from err
        if loaded is not None and not isinstance(loaded, dict):
            raise ValidationError(f"target config {path} must be a mapping", field="config")
        data.update(loaded or {})
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        cfg = TargetConfig.model_validate(data)
    except PydanticValidationError as err:
        raise validation_error(err, "target config") from err
    validate_stage_id(cfg.stage_id)
    if cfg.driver == "cia402":  # refused here, before the driver touches the bus
        from target.drivers.cia402 import check_options

        check_options(cfg.driver_options)  # the options, then the EDS's objects
    return cfg
