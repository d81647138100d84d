"""Fleet scaling: N real-time simulated targets through one router to one host.

For N = 1, 4, 16, 32 a fresh site starts on loopback (``host.fleet.LocalFleet``):
``python -m host.router`` (router mode), N ``python -m target`` on the **real
clock at 1 kHz** (each publishes 1000 samples/s of telemetry in 50-sample
batches and status at 10 Hz), Zenoh clients of the router with no listen
endpoint of their own, and one ``python -m host``, also a client. For
``DURATION_S`` the bench polls ``GET /status?target=`` round robin (the host
asks the target through the router: status latency) and then reads:

- host CPU (and router, targets): ``/proc/<pid>/stat`` user+system time over the
  window, in % of one core;
- status latency p50/p99 [ms] over the HTTP → host → router → target round trip;
- telemetry samples lost: sequence gaps the host saw (``GET /health``
  ``telemetry_lost``) over the samples the targets produced in the window; and
  the targets' own overruns (ticks skipped because the process woke too late —
  samples never produced, the sign of a saturated CPU).

The in-run baseline is N = 1: every ratio is against it. The targets do not
ask for SCHED_FIFO (``rt_priority: null``: 32 FIFO processes would starve this
shared machine) and do not spin before deadlines (``spin_us: 0``): a simulated
fleet on one box sleeps to each deadline.
"""

from __future__ import annotations

import os
import secrets
import tempfile
import time
from pathlib import Path

import httpx

from bench.measure import percentile
from common.errors import LsctlTimeoutError

__all__ = ["run"]

NS = (1, 4, 16, 32)
DURATION_S = 10.0
POLL_S = 0.01  # one GET /status per 10 ms, round robin over the targets
HTTP_TIMEOUT_S = 5.0
TARGET_YAML = "kind: target\nrt_priority: null\nrt_helper_priority: null\nspin_us: 0\n"
_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far [s]."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) * _TICK_S


def _cpu(fleet) -> dict[str, float]:
    return {name: _cpu_s(p.pid) for name, p in fleet.procs.items()}


def _get(client: httpx.Client, path: str, **params: str) -> httpx.Response | None:
    """A GET, or None when the host did not answer within the client's timeout."""
    try:
        return client.get(path, params=params)
    except httpx.HTTPError:
        return None


def _statuses(client: httpx.Client, stages: list[str]) -> dict[str, dict]:
    out = {}
    for s in stages:
        reply = _get(client, "/status", target=s)
        if reply is not None and reply.status_code == 200:  # offline: no status to add
            out[s] = reply.json()
    return out


def _lost(client: httpx.Client) -> dict[str, int] | None:
    reply = _get(client, "/health")
    return reply.json().get("telemetry_lost", {}) if reply is not None else None


def _produced(statuses: dict[str, dict]) -> tuple[int, int]:
    """Samples produced (seq) and overruns, summed over the targets."""
    seq = sum(int((st.get("telemetry") or {}).get("published", 0)) for st in statuses.values())
    over = sum(int((st.get("timing") or {}).get("overruns", 0)) for st in statuses.values())
    return seq, over


def _one(n: int, tmp: Path) -> dict:
    from host.fleet import FleetConfig, LocalFleet

    stages = [f"f{i:02d}" for i in range(n)]
    conf = tmp / f"target-{n}.yaml"
    conf.write_text(TARGET_YAML)
    fleet = LocalFleet(
        FleetConfig(
            tmp / f"n{n}",
            stages,
            virtual_clock=False,
            token=secrets.token_urlsafe(16),
            target_args=["--config", str(conf)],
        )
    )
    t_start = time.monotonic()
    all_online = True
    try:
        fleet.start(timeout_s=30.0 + 3.0 * n, stagger_s=0.5)
    except LsctlTimeoutError:
        # A saturated machine: some targets' status arrives later than the host's
        # offline_after_s. Measure anyway (that is the result), counting who is online.
        all_online = False
    except Exception as err:  # a process died: the site did not come up
        fleet.stop()
        return {"n_targets": n, "error": f"{type(err).__name__}: {str(err)[:300]}"}
    with fleet, httpx.Client(base_url=fleet.base_url, timeout=HTTP_TIMEOUT_S) as client:
        startup_s = time.monotonic() - t_start
        time.sleep(2.0)  # let start-up CPU (imports, JIT of nothing) settle
        st0 = _statuses(client, stages)
        lost0 = _lost(client)
        cpu0, w0 = _cpu(fleet), time.monotonic()
        lat_ms, errors, timeouts, i = [], 0, 0, 0
        online: list[int] = []
        next_count = w0
        while time.monotonic() - w0 < DURATION_S:
            if time.monotonic() >= next_count:  # how many the host shows online, 1 Hz
                seen = _get(client, "/targets")
                if seen is not None:
                    online.append(sum(1 for t in seen.json()["targets"] if t["online"]))
                next_count += 1.0
            t0 = time.perf_counter()
            reply = _get(client, "/status", target=stages[i % n])
            if reply is None:  # no answer within the timeout: counted at the timeout
                timeouts += 1
                lat_ms.append(HTTP_TIMEOUT_S * 1e3)
            elif reply.status_code == 200:
                lat_ms.append((time.perf_counter() - t0) * 1e3)
            else:
                errors += 1
            i += 1
            time.sleep(POLL_S)
        cpu1, w1 = _cpu(fleet), time.monotonic()
        lost1 = _lost(client)
        st1 = _statuses(client, stages)
    window_s = w1 - w0
    pct = {k: 100.0 * (cpu1[k] - cpu0[k]) / window_s for k in cpu0}
    both = set(st0) & set(st1)  # targets answering at both ends of the window
    seq0, over0 = _produced({k: st0[k] for k in both})
    seq1, over1 = _produced({k: st1[k] for k in both})
    produced = seq1 - seq0
    lost = (
        sum(lost1.values()) - sum(lost0.values())
        if lost0 is not None and lost1 is not None
        else None
    )
    late_p99 = (
        max(
            float(((st.get("timing") or {}).get("lateness_us") or {}).get("p99") or 0.0)
            for st in st1.values()
        )
        if st1
        else float("nan")
    )
    return {
        "n_targets": n,
        "all_online_at_start": all_online,
        "online_min": min(online) if online else 0,
        "online_mean": round(sum(online) / len(online), 1) if online else 0.0,
        "counted_targets": len(both),
        "startup_s": round(startup_s, 1),
        "window_s": round(window_s, 2),
        "host_cpu_pct": round(pct["host"], 1),
        "router_cpu_pct": round(pct["router"], 1),
        "targets_cpu_pct": round(sum(v for k, v in pct.items() if k.startswith("target-")), 1),
        "status_requests": len(lat_ms),
        "status_errors": errors,
        "status_timeouts": timeouts,
        "status_p50_ms": round(percentile(lat_ms, 50), 2),
        "status_p99_ms": round(percentile(lat_ms, 99), 2),
        "samples_expected": int(len(both) * 1000 * window_s),
        "samples_produced": produced,
        "samples_lost_at_host": lost,
        "lost_pct": round(100.0 * lost / produced, 3) if produced and lost is not None else None,
        "overruns": over1 - over0,
        "overrun_pct": round(100.0 * (over1 - over0) / (max(len(both), 1) * 1000 * window_s), 2),
        "lateness_p99_us_worst": round(late_p99, 1),
    }


def run() -> dict:
    """Measure every N; the table, ratios against N = 1, and a summary."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="lsctl-bench-fleet-") as tmp:
        for n in NS:
            try:
                rows.append(_one(n, Path(tmp)))
            except Exception as err:  # keep the other sizes' results
                rows.append({"n_targets": n, "error": f"{type(err).__name__}: {err}"[:300]})
    ok = [r for r in rows if "error" not in r]
    base = ok[0] if ok else None
    for r in ok:
        r["host_cpu_per_target_pct"] = round(r["host_cpu_pct"] / r["n_targets"], 2)
        r["host_cpu_ratio_vs_n1"] = round(r["host_cpu_pct"] / base["host_cpu_pct"], 2)
        r["status_p99_ratio_vs_n1"] = round(r["status_p99_ms"] / base["status_p99_ms"], 2)
    head = (
        f"{'N':>3} {'online':>6} {'host%':>6} {'router%':>8} {'targets%':>9} {'st p50':>7} "
        f"{'st p99':>7} {'lost':>7} {'lost%':>6} {'overrun%':>9} {'late p99':>9}"
    )
    lines = [
        "real clock 1 kHz per target, telemetry 50-sample batches, through one router "
        f"({os.cpu_count()} cores; CPU in % of one core; status in ms; lateness in µs)",
        head,
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['n_targets']:>3} did not come up: {r['error'][:120]}")
            continue
        lines.append(
            f"{r['n_targets']:>3} {r['online_min']:>6d} {r['host_cpu_pct']:>6.1f} "
            f"{r['router_cpu_pct']:>8.1f} "
            f"{r['targets_cpu_pct']:>9.1f} {r['status_p50_ms']:>7.2f} {r['status_p99_ms']:>7.2f} "
            f"{r['samples_lost_at_host'] if r['samples_lost_at_host'] is not None else -1:>7d} "
            f"{r['lost_pct'] or 0:>6.2f} "
            f"{r['overrun_pct']:>9.2f} {r['lateness_p99_us_worst']:>9.0f}"
        )
    return {
        "summary": "\n".join(lines),
        "clock": "real time, 1 kHz",
        "duration_s": DURATION_S,
        "rows": rows,
        "baseline": "n_targets=1 (ratios *_vs_n1)",
    }
