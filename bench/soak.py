"""Soak: a real-time simulated stage and the host for a long time, moving every few seconds.

``python -m bench.soak --minutes 30`` (not part of ``make test``, not run by
``python -m bench``): starts a sim target on its real-time 1 kHz clock and the
host on loopback (``host.stack.LocalStack``), consumes the live telemetry stream
(SSE, ``GET /telemetry/stream``) in a thread the whole time, and sends a move
through the REST API every ``--period-s`` seconds (0.1 m ramps at 1 m/s, back
and forth, 0.4 s dwell), waiting for each to end. Reported (and written to
``bench/results/soak.json``):

- RSS of the target and of the host process at the start (after a warm-up of
  150 s: the loop's sample ring fills in 131 s) and at the end [MB], and the growth;
- the target's timing statistics (overruns, lateness p99) at the start and end;
- telemetry lost: the target's own ``telemetry.lost`` counter (samples it could
  not publish), the host's count of samples missing in what it received
  (``GET /health`` ``telemetry_lost``), and gaps in the SSE stream's ``seq`` beyond
  its 20 ms decimation (the stream is reopened every 5 s with ``Last-Event-ID``, so
  the chain goes on; duplicates and host-reported ``event: gap`` counted too);
- moves sent / done / failed (a move whose state is not ``done``);
- runs recorded (distinct run ids of the moves) vs transferred (``run_stored``
  on the move and listed in ``GET /runs`` with a SHA-256).

Targets (issue 6): RSS growth ≤ 20 MB each, 0 samples lost, 0 moves failed, every
run transferred.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

__all__ = ["main", "run_soak"]

RESULTS = Path(__file__).resolve().parent / "results" / "soak.json"
RSS_LIMIT_MB = 20.0
#: RSS is taken as the start after this long [s]: the loop's sample ring (2**17
#: samples of Python floats, target/loop.py) fills in 131 s at 1 kHz, and the
#: target's RSS grows by design until it has (~25 MB), then stays flat.
WARMUP_S = 150.0


def _rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` [MB] (``VmRSS`` of ``/proc/<pid>/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class _TelemetryWatch:
    """Consume the SSE stream; count points and gaps of ``seq`` beyond the decimation.

    The stream is reopened every 5 s (and after an error) with ``Last-Event-ID``, so
    the ``seq`` chain goes on across connections: a resume that lost or repeated a
    point shows as a gap or a duplicate. Gaps the host reported (``event: gap``) are
    counted apart.
    """

    def __init__(self, client, target: str) -> None:
        self.client = client
        self.target = target
        self.points = 0
        self.events = 0
        self.gaps = 0
        self.lost_est = 0
        self.duplicates = 0
        self.gap_events = 0
        self.reported_lost = 0
        self.connections = 0
        self.errors: list[str] = []
        self.last_seq: int | None = None
        self.last_id: str | None = None
        self.step = 20  # samples per SSE point at 1 kHz (one per 20 ms of target time)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="soak-sse", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.connections += 1
            try:
                for event in self.client.telemetry(
                    self.target, timeout_s=5.0, last_event_id=self.last_id
                ):
                    self.events += 1
                    self.last_id = event.get("id") or self.last_id
                    gap = event.get("gap")
                    if gap:
                        self.gap_events += 1
                        self.reported_lost += int(gap["lost_points"])
                    for p in event.get("points", []):
                        self._point(int(p["seq"]))
                    if self._stop.is_set():
                        return
            except Exception as err:  # a stream error is counted, then resumed
                self.errors.append(f"{type(err).__name__}: {err}")
                time.sleep(0.5)

    def _point(self, seq: int) -> None:
        self.points += 1
        last = self.last_seq
        if last is not None and seq <= last:
            self.duplicates += 1
            return
        self.last_seq = seq
        if last is None:
            return
        delta = seq - last
        if delta > 1.5 * self.step:
            self.gaps += 1
            self.lost_est += round(delta / self.step) - 1


def run_soak(minutes: float, period_s: float = 5.0, data_dir: Path | None = None) -> dict:
    """Run the soak for ``minutes`` [min]; return the result dict (also written to JSON)."""
    from host.http_client import HostClient
    from host.stack import LocalStack, StackConfig

    token = secrets.token_urlsafe(16)
    tmp = None
    if data_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="lsctl-soak-")
        data_dir = Path(tmp.name)
    stack = LocalStack(StackConfig(data_dir=data_dir, token=token, virtual_clock=False))
    stack.start(timeout_s=60.0)
    pids = {name: p.pid for name, p in stack._procs.items()}
    moves: list[dict] = []
    rss_trace: list[dict] = []
    try:
        with HostClient(stack.base_url, token, timeout_s=30.0) as c:
            stage = stack.config.stage_id
            watch = _TelemetryWatch(HostClient(stack.base_url, token), stage)
            watch.start()
            home = c.status()["position_m"]
            t_start = time.monotonic()
            t_end = t_start + minutes * 60.0
            start_snapshot: dict | None = None
            i = 0
            while time.monotonic() < t_end:
                t_next = time.monotonic() + period_s
                goal = home + (0.1 if i % 2 == 0 else 0.0)
                try:
                    rec = c.move(goal, velocity_m_s=1.0, dwell_s=0.4, tag=f"soak-{i}")
                except Exception as err:  # a refused move is a failed move
                    rec = {"state": "error", "reason": f"{type(err).__name__}: {err}"}
                moves.append(rec)
                i += 1
                if start_snapshot is None and time.monotonic() - t_start >= WARMUP_S:
                    start_snapshot = _snapshot(c, pids, time.monotonic())
                if i % 12 == 0:
                    rss_trace.append(
                        {"move": i, **{k: round(_rss_mb(v), 2) for k, v in pids.items()}}
                    )
                    st = c.status()
                    print(
                        f"soak: {i} moves, {sum(m.get('state') != 'done' for m in moves)} "
                        f"not done, overruns {st['timing']['overruns']}, "
                        f"rss target {_rss_mb(pids['target']):.1f} MB "
                        f"host {_rss_mb(pids['host']):.1f} MB",
                        flush=True,
                    )
                time.sleep(max(0.0, t_next - time.monotonic()))
            time.sleep(2.0)  # the last SSE points and the last transfer
            end_snapshot = _snapshot(c, pids, time.monotonic())
            watch.stop()
            stored = {r["run_id"]: r for r in c.runs_list()}
            host_lost = c.health().get("telemetry_lost", {})
            result = _result(minutes, period_s, moves, start_snapshot, end_snapshot, watch, stored)
            result["rss_trace_mb"] = rss_trace
            # Samples the host saw missing in the telemetry it received from Zenoh (seq
            # gaps before decimation); SSE gaps beyond these are the stream's queue.
            result["telemetry_host_input_lost"] = host_lost
    finally:
        for name in ("host", "target"):
            stack.kill(name, signal.SIGKILL)
        stack.stop()
        if tmp is not None:
            tmp.cleanup()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    return result


def _snapshot(c, pids: dict[str, int], t_s: float) -> dict:
    st = c.status()
    return {
        "t_s": t_s,
        "rss_mb": {name: _rss_mb(pid) for name, pid in pids.items()},
        "timing": st["timing"],
        "telemetry": st.get("telemetry", {}),
    }


def _result(minutes, period_s, moves, start, end, watch, stored) -> dict:
    start = start or end
    run_ids = [m["run_id"] for m in moves if m.get("run_id")]
    transferred = [r for r in run_ids if r in stored and stored[r].get("sha256")]
    failed = [m for m in moves if m.get("state") != "done"]
    growth = {k: end["rss_mb"][k] - start["rss_mb"][k] for k in end["rss_mb"]}
    tel_lost = int(end["telemetry"].get("lost", 0))
    res = {
        "minutes": minutes,
        "period_s": period_s,
        "wall_s": end["t_s"] - start["t_s"],
        "moves_sent": len(moves),
        "moves_done": len(moves) - len(failed),
        "moves_failed": len(failed),
        "failed_reasons": sorted({str(m.get("reason")) for m in failed})[:10],
        "not_stored": [
            {"run_id": m.get("run_id"), "run_error": m.get("run_error")}
            for m in moves
            if m.get("run_id") and not m.get("run_stored")
        ][:20],
        "runs_recorded": len(set(run_ids)),
        "runs_transferred": len(set(transferred)),
        "rss_mb_start": start["rss_mb"],
        "rss_mb_end": end["rss_mb"],
        "rss_growth_mb": growth,
        "overruns_start": start["timing"]["overruns"],
        "overruns_end": end["timing"]["overruns"],
        "ticks_end": end["timing"]["ticks"],
        "lateness_us_end": end["timing"]["lateness_us"],
        "tet_us_end": end["timing"]["tet_us"],
        "telemetry_target_lost": tel_lost,
        "telemetry_target_published": end["telemetry"].get("published"),
        "sse_points": watch.points,
        "sse_gaps": watch.gaps,
        "sse_points_lost_est": watch.lost_est,
        "sse_duplicates": watch.duplicates,
        "sse_gap_events": watch.gap_events,
        "sse_points_reported_lost": watch.reported_lost,
        "sse_connections": watch.connections,
        "sse_errors": watch.errors[:5],
    }
    res["pass"] = bool(
        max(growth.values()) <= RSS_LIMIT_MB
        and tel_lost == 0
        and watch.lost_est == 0
        and watch.duplicates == 0
        and not failed
        and res["runs_transferred"] == res["runs_recorded"]
    )
    res["summary"] = (
        f"{minutes:g} min, {len(moves)} moves ({len(failed)} failed), runs "
        f"{res['runs_transferred']}/{res['runs_recorded']} transferred, RSS growth target "
        f"{growth.get('target', 0):+.1f} MB host {growth.get('host', 0):+.1f} MB, overruns "
        f"{res['overruns_start']}->{res['overruns_end']}, telemetry lost {tel_lost} "
        f"(SSE gaps {watch.gaps}), pass={res['pass']}"
    )
    return res


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m bench.soak [--minutes 30] [--period-s 5]``."""
    p = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--period-s", type=float, default=5.0, help="seconds between move starts")
    p.add_argument("--data-dir", type=Path, default=None, help="keep the stack's files here")
    args = p.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    res = run_soak(args.minutes, args.period_s, args.data_dir)
    print(res["summary"])
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
