"""``vcmd bench``: what a tick costs, and how late real-time ticks run, beside the machine's own jitter.

Two parts, both on the config's own devices and axes:

* **Virtual time.** The real loop runs ``ticks`` ticks with a scan (so the
  estimator, PID and feedforward do real work). Each tick is timed whole,
  and the device ``read()`` inside it separately, so the cost *excluding
  the plant integration* (which a real bench does not pay: the board does
  it) is reported too. Each stage is then timed on its own, on the loop's
  live objects with this run's values, for the breakdown.
* **Real time.** The same loop at the configured rate for
  ``realtime_seconds``, reporting lateness percentiles and overruns and the
  scheduling that was granted; then a *bare* loop that only waits for the
  same deadlines, so the machine's own jitter stands beside vcmd's.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .clock import RealClock, make_clock
from .config import Config
from .controller import Controller, build_devices
from .kernel.tick import control_tick
from .realtime import SWITCH_INTERVAL_S, RealtimeSession
from .telemetry import Telemetry
from .telemetry_process import ProcessTelemetry
from .trajectory import parse_scan

DEFAULT_SCAN = "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"
#: the same work on a one-axis config, which has no Lissajous figure
DEFAULT_SCAN_ONE_AXIS = "sine:amplitude=1mm,frequency=5Hz"


def default_scan(config: Config) -> str:
    return DEFAULT_SCAN if len(config.axes) >= 2 else DEFAULT_SCAN_ONE_AXIS


def _pct(samples_s: np.ndarray) -> dict:
    us = np.asarray(samples_s) * 1e6
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(us.max()),
            "mean": float(us.mean())}


def _time_each(fn: Callable[[], object], n: int) -> np.ndarray:
    out = np.empty(n)
    clock = time.perf_counter
    for k in range(n):
        t0 = clock()
        fn()
        out[k] = clock() - t0
    return out


def _controller(config: Config, virtual: bool, writer_process: bool = False) -> tuple[Controller, dict, Telemetry]:
    devices = build_devices(config)
    rows = int(config.telemetry.ring_s / config.dt)
    telemetry = ProcessTelemetry(list(config.axes), rows) if writer_process \
        else Telemetry(list(config.axes), rows, lossless=virtual)
    controller = Controller(config, devices, telemetry)
    for dev in devices.values():
        dev.open()
    return controller, devices, telemetry


def _start(controller: Controller, spec: str) -> None:
    while not controller.at_rest() and controller.n < controller.settle_ticks + 100_000:
        controller.tick()
    controller.enable()
    controller.start_scan(parse_scan(spec, [a.name for a in controller.axes]))


def virtual_part(config: Config, ticks: int, spec: str | None = None, *, stages: bool = True,
                 samples: bool = False) -> dict:
    """Time ``ticks`` ticks of ``config``'s loop in virtual time; ``stages`` adds the breakdown,
    ``samples`` the per-tick costs [s] themselves (``tick_s``, ``tick_excluding_read_s``)."""
    spec = spec or default_scan(config)
    controller, devices, telemetry = _controller(config, virtual=True)
    telemetry.start()
    try:
        _start(controller, spec)
        device_list = list(devices.values())
        reads = {id(d): d.read_into for d in device_list}
        writes = {id(d): d.write for d in device_list}
        read_time = np.zeros(ticks)
        write_time = np.zeros(ticks)
        clock = time.perf_counter

        # time the device I/O from inside the tick without changing it: wrap it
        def timed_read(dev):
            inner = reads[id(dev)]

            def read_into(workspace, at):
                t0 = clock()
                inner(workspace, at)
                read_time[k] += clock() - t0
            return read_into

        def timed_write(dev):
            inner = writes[id(dev)]

            def write(amps):
                t0 = clock()
                inner(amps)
                write_time[k] += clock() - t0
            return write
        for dev in device_list:
            dev.read_into = timed_read(dev)
            dev.write = timed_write(dev)
        total = np.empty(ticks)
        for k in range(ticks):
            t0 = clock()
            controller.tick()
            total[k] = clock() - t0
        for dev in device_list:
            del dev.read_into, dev.write                # the class's own again
        # the wrappers cost a call, two clock reads and a store beyond what they time: not the
        # tick's, so taken off (measured now, in this run, on the same kind of wrapper)
        overhead = _wrapper_overhead(clock)
        total -= 2 * len(device_list) * overhead
        breakdown = _stages(controller, device_list, telemetry, min(ticks, 20_000)) if stages else {}
    finally:
        telemetry.stop()
        for dev in devices.values():
            dev.close()
    out = {"ticks": ticks, "axes": len(controller.axes), "scan": spec,
           "tick_cost_us": _pct(total), "tick_cost_excluding_read_us": _pct(total - read_time),
           "tick_cost_excluding_io_us": _pct(total - read_time - write_time),
           "read_us": _pct(read_time), "write_us": _pct(write_time), "stages_us": breakdown,
           "timing_wrapper_us": overhead * 1e6,
           "faults": [f.as_dict() for f in controller.faults]}
    if samples:
        out["tick_s"], out["tick_excluding_read_s"] = total, total - read_time
        out["tick_excluding_io_s"] = total - read_time - write_time
    return out


def _wrapper_overhead(clock, n: int = 20_000) -> float:
    """What one of virtual_part's timing wrappers adds to a tick beyond the time it records [s]:
    the median over ``n`` calls of a wrapper around a call that does nothing."""
    spent = np.zeros(1)

    def nothing(a, b):
        pass

    def wrapped(a, b):
        t0 = clock()
        nothing(a, b)
        spent[0] += clock() - t0
    out = np.empty(n)
    for j in range(n):
        spent[0] = 0.0
        t0 = clock()
        wrapped(None, 0)
        out[j] = clock() - t0 - spent[0]
    return max(0.0, float(np.median(out)))


def _stages(controller: Controller, devices: list, telemetry: Telemetry, n: int) -> dict:
    """Each part of a tick alone, on the live objects (p50, in us): the devices' I/O, the one
    compiled call that does every axis (vcmd.kernel.tick), and the ring's bookkeeping."""
    ws = controller.ws
    spare = np.zeros((1, telemetry.width))      # the kernel's row goes here, not into the ring
    t = controller.t

    def read():
        for dev, at, _ in controller._reads:
            dev.read_into(ws, at)

    def kernel():
        control_tick(ws, spare, 0, t)

    def ring():
        telemetry.reserve()
        telemetry.commit(0)

    def write():
        for dev, commands in controller._writes:
            dev.write(commands)

    parts = {"driver read": read, "control kernel (all axes)": kernel, "ring slot": ring, "driver write": write}
    return {name: float(np.median(_time_each(fn, n)) * 1e6) for name, fn in parts.items()}


def realtime_part(config: Config, seconds: float, spec: str | None = None, *,
                  switch_interval_s: float = SWITCH_INTERVAL_S, chunk_rows: int = 256,
                  record: str | None = None, writer_process: bool = True) -> dict:
    """``writer_process`` (vcmd's default in real time) moves the telemetry writer off the loop's
    interpreter lock; ``switch_interval_s`` and ``chunk_rows`` matter for a writer thread.
    benchmarks/bench_gil.py runs this all three ways.

    The loop runs in a :class:`vcmd.realtime.RealtimeSession`, as in ``vcmd run``: the same
    clock, scheduling, and overrun rule (a lost rate trips, and a long stall resyncs). The bare
    loop runs inside the same session on host deadlines, with the same resync, so the two
    are measured alike."""
    spec = spec or default_scan(config)
    dt = config.dt
    rt = config.loop.realtime
    n = max(1, int(round(seconds / dt)))
    controller, devices, telemetry = _controller(config, virtual=False, writer_process=writer_process)
    session = RealtimeSession(make_clock(False, dt, rt, devices.values()), realtime=rt,
                              max_consecutive_overruns=config.loop.max_consecutive_overruns,
                              switch_interval_s=switch_interval_s, controller=controller)
    bare_session = RealtimeSession(RealClock(dt, rt.spin_s),
                                   max_consecutive_overruns=config.loop.max_consecutive_overruns)
    try:
        with session:
            telemetry.writer_cpus = session.scheduling.other_cpus   # a thread writer ignores it
            telemetry.chunk_rows = chunk_rows
            telemetry.record_to(record)
            telemetry.start()
            _start(controller, spec)
            clock = session.clock
            late = np.empty(n)
            session.start()
            for k in range(n):
                late[k] = session.wait(k)
                controller.tick(clock.woke_at)     # as vcmd run does on host deadlines
            bare = np.empty(n)
            bare_session.start()
            for k in range(n):
                bare[k] = bare_session.wait(k)
    finally:
        telemetry.stop()
        for dev in devices.values():
            dev.close()
    return {"rate_hz": config.loop.rate_hz, "seconds": n * dt, "lateness_us": _pct(late),
            "bare_lateness_us": _pct(bare), "overruns": session.overruns,
            "bare_overruns": bare_session.overruns, "missed_ticks": session.missed_ticks,
            "bare_missed_ticks": bare_session.missed_ticks, "scheduling": session.scheduling.as_dict(),
            "faults": [f.as_dict() for f in controller.faults]}


def run(config: Config, *, ticks: int, realtime_seconds: float) -> dict:
    out = {"config": config.source, "virtual": virtual_part(config, ticks)}
    out["tick_cost_us"] = out["virtual"]["tick_cost_us"]
    if realtime_seconds > 0:
        out["realtime"] = realtime_part(config, realtime_seconds)
    return out


def format_report(r: dict) -> str:
    v = r["virtual"]
    rows = [f"vcmd bench {r['config']}: {v['axes']} axes, {v['ticks']} ticks in virtual time ({v['scan']})",
            f"{'':38s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s}  [us]"]

    def line(label, p):
        return f"{label:38s} {p['p50']:8.2f} {p['p99']:8.2f} {p['p999']:8.2f} {p['max']:8.1f}"
    rows.append(line("tick, whole", v["tick_cost_us"]))
    rows.append(line("tick, excluding driver read", v["tick_cost_excluding_read_us"]))
    rows.append(line("tick, excluding driver read and write", v["tick_cost_excluding_io_us"]))
    rows.append(line("driver read (sim: plant + ADC)", v["read_us"]))
    rows.append(line("driver write", v["write_us"]))
    rows.append("stages alone, all axes (p50 us): " + ", ".join(f"{k} {x:.2f}" for k, x in v["stages_us"].items()))
    rt = r.get("realtime")
    if rt:
        rows.append(f"real time at {rt['rate_hz']:g} Hz for {rt['seconds']:.1f} s "
                    f"({rt['scheduling']['policy']}, memory locked: {rt['scheduling']['memory_locked']}, "
                    f"timer slack {rt['scheduling']['timer_slack_ns']} ns)")
        rows.append(line("lateness, vcmd loop", rt["lateness_us"]) + f"   overruns {rt['overruns']}"
                    + (f", {rt['missed_ticks']} given up" if rt.get("missed_ticks") else ""))
        rows.append(line("lateness, bare loop (same deadlines)", rt["bare_lateness_us"])
                    + f"   overruns {rt['bare_overruns']}"
                    + (f", {rt['bare_missed_ticks']} given up" if rt.get("bare_missed_ticks") else ""))
        ratio = rt["lateness_us"]["p99"] / max(rt["bare_lateness_us"]["p99"], 1e-9)
        rows.append(f"p99 lateness, vcmd / bare: {ratio:.2f}")
        rows += [f"note: {n}" for n in rt["scheduling"]["notes"]]
    return "\n".join(rows)


__all__ = ["run", "format_report", "virtual_part", "realtime_part"]
