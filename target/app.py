"""``python -m target``: run one stage (argument parsing kept apart from a typed ``main``).

::

    python -m target [--driver sim] [--config target.yaml] [--stage-id ID]
                     [--zenoh tcp/127.0.0.1:7447] [--connect ENDPOINT]
                     [--data-dir DIR] [--rate-hz 1000] [--virtual-clock] [--plant F]

Start-up: open the driver (INACTIVE), recover runs a crash left incomplete,
open the Zenoh service, close the loop (ACTIVE) with the default deployment,
then tick until SIGINT/SIGTERM. One line ``lsctl-target ready {json}`` on
stdout tells a parent process the target is serving.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from common.errors import LsctlError
from target.config import TargetConfig, load_config

__all__ = ["main", "parse_args", "run"]


def parse_args(argv: list[str] | None = None) -> TargetConfig:
    """Command-line flags → :class:`TargetConfig` (flags override the config file)."""
    p = argparse.ArgumentParser(prog="python -m target", description="Run one lsctl stage.")
    p.add_argument("--driver", help="driver name (default sim)")
    p.add_argument("--config", type=Path, help="target YAML file (kind: target)")
    p.add_argument("--stage-id", dest="stage_id", help="stage id (default stage1)")
    p.add_argument("--zenoh", dest="listen", help="listen endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", help="endpoint to connect to (repeatable)")
    p.add_argument("--data-dir", dest="data_dir", type=Path, help="where runs are written")
    p.add_argument("--rate-hz", dest="rate_hz", type=float, help="loop rate [Hz] (default 1000)")
    p.add_argument(
        "--virtual-clock",
        dest="virtual_clock",
        action="store_const",
        const=True,
        help="tick as fast as the CPU allows during moves (simulation)",
    )
    p.add_argument("--plant", type=Path, help="plant YAML for the simulated stage and the model")
    p.add_argument(
        "--loop-process",
        dest="loop_process",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="run the loop in a process of its own (shared memory with this one)",
    )
    p.add_argument(
        "--zenoh-config",
        dest="zenoh_config",
        type=Path,
        help="Zenoh JSON5 config to start from (TLS, access control)",
    )
    args = p.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if k != "config"}
    env_split = os.environ.get("LSCTL_LOOP_PROCESS")
    if overrides.get("loop_process") is None and env_split in ("0", "1"):
        # as a flag given on the command line (a test matrix runs every target split)
        overrides["loop_process"] = env_split == "1"
    return load_config(args.config, overrides)


def _load_plant(path: Path | None):
    if path is None:
        return None
    from common.schemas import load_document

    return load_document(Path(path).read_text(), "plant")


def _recording(
    run_dir: Path, fsync: bool, own_process: bool, virtual_clock: bool
) -> tuple[Any, Any, list[str]]:
    """Recorder, run index and the runs recovered at start-up (None if not installed)."""
    try:
        from target.runfiles.recorder import Recorder
        from target.runfiles.store import RunIndex
    except ImportError:
        return None, None, []
    from target.runfiles.chunks import DEFAULT_ZSTD_LEVEL
    from target.runfiles.recorder import VIRTUAL_CLOCK_ZSTD_LEVEL
    from target.runfiles.recorder_proc import RecorderProcess, lock_run_dir

    # Wait for whoever still writes here (the recorder process of a killed target
    # closing its last run), then recover what a crash left.
    lock = lock_run_dir(run_dir)
    index = RunIndex(run_dir)
    recovered = index.recover_incomplete()
    # The virtual clock's runs: compression is most of the recorder's CPU time there.
    level = VIRTUAL_CLOCK_ZSTD_LEVEL if virtual_clock else DEFAULT_ZSTD_LEVEL
    if own_process:
        lock.close()  # the recorder process takes it
        rec = RecorderProcess(run_dir, fsync=fsync, report_thread=virtual_clock, zstd_level=level)
        return rec, index, recovered
    return _LockedRecorder(Recorder(run_dir, fsync=fsync, zstd_level=level), lock), index, recovered


class _LockedRecorder:
    """An in-process Recorder that holds the run directory's lock until closed."""

    def __init__(self, recorder: Any, lock: Any) -> None:
        self._rec = recorder
        self._lock = lock

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rec, name)

    def close(self) -> None:
        self._rec.close()
        self._lock.close()


def run(cfg: TargetConfig, stop: threading.Event | None = None) -> int:
    """Run a target until ``stop`` is set (or SIGINT/SIGTERM on the main thread).

    Returns
    -------
    int
        Process exit code: 0 after a clean shutdown.
    """
    stop = stop or threading.Event()
    if cfg.loop_process and _split_possible(cfg):
        return _run_split(cfg, stop)
    from target.clock import RealTimeClock, VirtualClock, apply_rt_policy, freeze_gc
    from target.deployment import default_active
    from target.drivers import get_driver
    from target.loop import Loop
    from target.sdnotify import Watchdog, notify
    from target.service import TargetService

    plant = _load_plant(cfg.plant)
    kwargs = dict(cfg.driver_options)
    if cfg.driver == "sim" and plant is not None:
        kwargs.setdefault("plant", plant)
    driver = get_driver(cfg.driver, **kwargs)
    period_s = 1.0 / cfg.rate_hz
    if cfg.virtual_clock:
        clock: Any = VirtualClock(period_s)
    else:
        clock = RealTimeClock(period_s, cfg.spin_us * 1e-6)
    run_dir = Path(cfg.data_dir) / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    driver.open(cfg.rate_hz)
    loop = Loop(
        driver,
        clock,
        default_active(cfg.rate_hz, plant),
        stage_id=cfg.stage_id,
        rate_hz=cfg.rate_hz,
        encoder_max_speed_m_s=cfg.encoder_max_speed_m_s,
        post_fault_record_s=cfg.post_fault_record_s,
    )
    fsync = cfg.record_fsync if cfg.record_fsync is not None else not cfg.virtual_clock
    recorder, index, recovered = _recording(run_dir, fsync, cfg.recorder_process, cfg.virtual_clock)
    info = {"recovered_runs": recovered, "driver": cfg.driver}
    service = TargetService(loop, cfg, recorder, index, info)
    # systemd WatchdogSec: pings while the loop's sample count advances (no-op outside systemd)
    watchdog = Watchdog(lambda: None if cfg.virtual_clock else loop.written)
    try:
        loop.configure()
        loop.activate()
        service.open()
        watchdog.start()
        # After every helper thread exists (they must not inherit the loop's priority).
        rt = {"sched_fifo": False, "notes": ["virtual clock"]}
        if not cfg.virtual_clock:
            rt = apply_rt_policy(cfg.rt_priority, cfg.cpus, cfg.rt_helper_priority)
            sys.setswitchinterval(cfg.switch_interval_us * 1e-6)
        service.info["rt"] = rt
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
        freeze_gc()
        ready = {"stage_id": cfg.stage_id, "listen": cfg.listen, "virtual_clock": cfg.virtual_clock}
        print("lsctl-target ready " + json.dumps(ready), flush=True)
        notify("READY=1\nSTATUS=serving " + cfg.stage_id)
        loop.run(stop)
    finally:
        notify("STOPPING=1")
        watchdog.stop()
        loop.shutdown()
        service.close()
        if recorder is not None:
            recorder.close()
    return 0


def _run_split(cfg: TargetConfig, stop: threading.Event) -> int:
    """:func:`run` with the loop in a process of its own (``loop_process: true``).

    This process keeps Zenoh, status, commands, telemetry and the recorder hand-off
    and meets the loop process (:mod:`target.loop_proc`) in shared memory. It attaches
    to a loop process already serving this stage and data directory (a restarted
    service), else starts one. SIGINT/SIGTERM end both; if this process is killed,
    the loop process holds the stage (and stops a move after ``host_lost_s``).
    """
    from target.shm_client import LoopClient

    serving = False

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()
        if not serving:  # still starting: unwind, and end the loop process started
            raise SystemExit(128 + signum)

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
    # The loop process starts first (imports, opens the driver, closes the loop) while
    # this process imports the rest of what it needs (Zenoh, the service, the models
    # its mirror of the deployment is validated with), the recorder waits for a killed
    # service's recorder to close its run and this process recovers what was left:
    # start-up is CPU-bound, and on a loaded machine two processes doing it at once get
    # twice the CPU time one gets.
    launched = LoopClient.launch(cfg)
    try:
        import common.models  # noqa: F401 - used by LoopClient's _rebuild_active: now
        from target.clock import apply_rt_policy, freeze_gc
        from target.sdnotify import Watchdog, notify
        from target.service import TargetService
    except BaseException:
        _end_unattached(launched)
        raise

    run_dir = Path(cfg.data_dir) / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    fsync = cfg.record_fsync if cfg.record_fsync is not None else not cfg.virtual_clock
    recorder = None
    loop = None
    service = None
    watchdog = None
    try:
        recorder, index, recovered = _recording(
            run_dir, fsync, cfg.recorder_process, cfg.virtual_clock
        )
        loop = LoopClient.connect(launched)
        info = {"recovered_runs": recovered, "driver": cfg.driver, "rt": loop.snap.get("rt")}
        service = TargetService(loop, cfg, recorder, index, info)
        watchdog = Watchdog(lambda: None if cfg.virtual_clock else loop.written)
        service.open()
        watchdog.start()
        if not cfg.virtual_clock and cfg.rt_helper_priority is not None:
            # Every thread here (Zenoh's, the publisher, the loop link) at the lowest RT
            # priority, as a single-process target's helpers: on a loaded machine an
            # ordinary process must not delay a command on its way to the loop process
            # (which runs far above them).
            service.info["service_rt"] = apply_rt_policy(
                cfg.rt_helper_priority, None, cfg.rt_helper_priority
            )
        serving = True
        freeze_gc()
        ready = {
            "stage_id": cfg.stage_id,
            "listen": cfg.listen,
            "virtual_clock": cfg.virtual_clock,
            "loop_pid": loop.pid,
            "attached": loop.proc is None,
        }
        print("lsctl-target ready " + json.dumps(ready), flush=True)
        notify("READY=1\nSTATUS=serving " + cfg.stage_id)
        loop.run(stop)
    finally:
        notify("STOPPING=1")
        if watchdog is not None:
            watchdog.stop()
        if loop is not None:
            loop.shutdown()
        else:
            _end_unattached(launched)
        if service is not None:
            service.close()
        if recorder is not None:
            recorder.close()
        if loop is not None:
            loop.close()
    return 0


def _split_possible(cfg: TargetConfig) -> bool:
    """``loop_process`` asked for (or the default) and this CPU can run it.

    The default on a CPU without x86-64 store order falls back to one process; asked
    for explicitly (config, flag, ``LSCTL_LOOP_PROCESS=1``) the loop process refuses
    to start there, naming the option.
    """
    import platform

    if "loop_process" in cfg.model_fields_set:
        return True
    return platform.machine().lower() in ("x86_64", "amd64")


def _end_unattached(launched: tuple) -> None:
    """A loop process this service started and never attached to must not linger."""
    proc = launched[3]
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m target``: parse, run, map errors to exit codes."""
    try:
        cfg = parse_args(argv)
        return run(cfg)
    except LsctlError as err:
        print(f"error: {err.message}", file=sys.stderr)
        return 2 if isinstance(err, ValueError) else 1
    except OSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
