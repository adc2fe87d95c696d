"""The figures issue 13 ("a compiled control kernel") must show, for whatever vcmd is importable.

Run it once before the change and once after, on the same machine in the same session, and
compare: every ratio the issue asks for is measured inside one run, so the two sides of a ratio
always share the machine's load. What it measures, and how:

a. **Virtual time.** ``vcmd run CONFIG --scan SCAN --duration D --json`` as a subprocess,
   ``--repeats`` times (default 3); the median of ``sim_time_s / wall_time_s`` (the run's own
   figures, so interpreter start-up is not in it). Default: sim-xy at its 10 kHz, a 2 mm circle at
   0.15 Hz, 10 s.
b. **Tick cost, two axes, excluding driver I/O.** ``vcmd bench CONFIG --realtime-seconds 0 --json``
   (``virtual.tick_cost_excluding_io_us`` where it exists, else ``tick_cost_excluding_read_us``: the whole tick minus the device I/O, so minus the
   simulator's plant integration), and in this same run the plain filterpy ``KalmanFilter`` plus
   simple-pid loop of benchmarks/bench_tick.py (its ``record`` and ``plain_loop``, imported, on
   samples recorded from a closed-loop run). Printed: both p50/p99 and plain / vcmd at p50.
c. **Real time.** ``vcmd bench CONFIG --realtime-seconds S --json`` (default 60 s at the config's
   rate): overruns and p99 lateness of the vcmd loop and of the bare loop that ``vcmd bench`` runs
   right after it on the same deadlines, and vcmd / bare for both. ``--rates 10000,20000`` repeats
   it (``--rates-seconds`` each) on a temporary copy of the config with ``loop.rate_hz`` changed
   (and ``loop.realtime.spin_s`` with ``--spin-s``, for every real-time run: the default 50 us spin
   is the whole period at 20 kHz, so a SCHED_FIFO loop, the bare one too, spins without a break
   and the kernel's real-time throttling stalls it)
   (``vcmd bench`` has no rate check of its own; vcmd.preflight's applies to ``run`` and ``serve``),
   and reports the highest rate *sustained*: overruns <= 1.5 x the bare loop's (so none when the
   bare loop had none) and p99 lateness <= 1.5 x the bare loop's.
d. **Start-up.** Wall time from process start to exit of ``vcmd run CONFIG --duration 0.1 --json``,
   and from process start to READY=1 of ``vcmd serve CONFIG`` (a Unix datagram socket bound here
   stands in for systemd's ``$NOTIFY_SOCKET``, as tests/daemon_rig.py does; then SIGTERM, and the
   exit is waited for and checked), each twice: "first" and "second". ``--cold`` points
   ``NUMBA_CACHE_DIR`` at a fresh empty directory for run's pair and another for serve's, so each
   "first" compiles and each "second" finds that cache; without ``--cold`` the environment's own
   cache (if any) serves all four. Python's bytecode cache is as the environment has it (with
   ``PYTHONDONTWRITEBYTECODE=1`` there is none: every start compiles vcmd's source; recorded).
e. **The machine**: CPU model, CPUs, the load average at start and at end, Python, the vcmd
   imported (path, version, git commit of its tree) and numba if importable.

    python benchmarks/bench_kernel.py                       # all of it: about 2.5 min
    python benchmarks/bench_kernel.py --cold --json > after.json
    python benchmarks/bench_kernel.py --only realtime --rates 10000,20000,30000 --rates-seconds 10
    python benchmarks/bench_kernel.py --output figures.json   # the table on stdout, the JSON to a file

vcmd is run as ``vcmd`` beside this interpreter (a venv's console script), else as
``python -m vcmd.cli.main``; ``--vcmd`` overrides it. Needs simple-pid for (b): ``pip install -e '.[bench]'``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent
DEFAULT_CONFIG = ROOT / "config" / "sim-xy.yaml"
DEFAULT_SCAN = "circle:diameter=2mm,frequency=0.15Hz"
#: "sustained": vcmd's overruns and p99 lateness each at most this times the bare loop's
SUSTAIN_FACTOR = 1.5
PARTS = ("virtual", "tick", "realtime", "startup")


# --- running vcmd -------------------------------------------------------------------------------

def vcmd_command(override: str | None) -> list[str]:
    if override:
        return override.split()
    script = Path(sys.executable).parent / "vcmd"
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", "vcmd.cli.main"]


def run_json(cmd: list[str], timeout: float, env: dict | None = None) -> tuple[dict, float]:
    """Run ``cmd``; its stdout is one JSON object. Returns (object, wall seconds start to exit)."""
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                       env={**os.environ, **(env or {})})
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {p.stderr.strip()[-2000:]}")
    try:
        return json.loads(p.stdout), wall
    except json.JSONDecodeError as err:
        raise RuntimeError(f"{' '.join(cmd)}: stdout is not one JSON object ({err}): {p.stdout[:500]!r}") from None


def config_at_rate(config: Path, rate_hz: float, tmp: Path, spin_s: float | None = None) -> Path:
    """A copy of ``config`` with loop.rate_hz (and loop.realtime.spin_s) set (a temporary file:
    the tree is not touched)."""
    import yaml

    data = yaml.safe_load(config.read_text(encoding="utf-8"))
    loop = data.setdefault("loop", {})
    loop["rate_hz"] = float(rate_hz)
    if spin_s is not None:
        loop.setdefault("realtime", {})["spin_s"] = float(spin_s)
    out = tmp / f"{config.stem}-{int(rate_hz)}hz.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return out


def config_rate(config: Path) -> float:
    import yaml

    data = yaml.safe_load(config.read_text(encoding="utf-8")) or {}
    return float((data.get("loop") or {}).get("rate_hz", 10_000.0))


# --- e. the machine -----------------------------------------------------------------------------

def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "processor\t: arm")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_mhz() -> float | None:
    try:
        mhz = [float(line.split(":", 1)[1]) for line in Path("/proc/cpuinfo").read_text().splitlines()
               if line.lower().startswith("cpu mhz")]
        return statistics.mean(mhz) if mhz else None
    except (OSError, ValueError):
        return None


def git_head(path: Path) -> str | None:
    try:
        p = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        return p.stdout.strip() or None if p.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def machine() -> dict:
    out = {"cpu_model": cpu_model(), "cpu_mhz": cpu_mhz(), "cpus": os.cpu_count(),
           "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
           "kernel": platform.release(), "python": platform.python_version(),
           "python_executable": sys.executable, "hostname": platform.node()}
    try:
        import vcmd
        out["vcmd_path"] = str(Path(vcmd.__file__).resolve().parent)
        out["vcmd_version"] = getattr(vcmd, "__version__", None)
        out["vcmd_git_head"] = git_head(Path(vcmd.__file__).resolve().parent)
    except ImportError as err:
        out["vcmd_path"] = f"not importable: {err}"
    try:
        import numba
        out["numba"] = numba.__version__
    except ImportError:
        out["numba"] = None
    out["NUMBA_DISABLE_JIT"] = os.environ.get("NUMBA_DISABLE_JIT")
    out["NUMBA_CACHE_DIR"] = os.environ.get("NUMBA_CACHE_DIR")
    out["PYTHONDONTWRITEBYTECODE"] = os.environ.get("PYTHONDONTWRITEBYTECODE")
    return out


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# --- a. virtual time ----------------------------------------------------------------------------

def part_virtual(vcmd: list[str], config: Path, scan: str, duration: float, repeats: int) -> dict:
    runs = []
    for _ in range(repeats):
        r, wall = run_json(vcmd + ["run", str(config), "--scan", scan, "--duration", str(duration), "--json"],
                           timeout=600 + 100 * duration)
        runs.append({"sim_time_s": r["sim_time_s"], "wall_time_s": r["wall_time_s"],
                     "ratio": r["sim_time_s"] / r["wall_time_s"], "process_wall_s": wall,
                     "ticks": r["ticks"], "virtual_time": r.get("virtual_time"), "faults": r.get("faults"),
                     "accuracy_percent": {k: v.get("accuracy_percent") for k, v in r.get("axes", {}).items()}})
    return {"command": " ".join(vcmd[-1:] + ["run", str(config), "--scan", scan, "--duration", str(duration), "--json"]),
            "repeats": repeats, "median_ratio": statistics.median(x["ratio"] for x in runs), "runs": runs}


# --- b. tick cost -------------------------------------------------------------------------------

def plain_tick(config: Path, ticks: int) -> dict:
    """benchmarks/bench_tick.py's plain filterpy + simple-pid loop, on samples it records."""
    import numpy as np

    sys.path.insert(0, str(HERE))
    try:
        import bench_tick
    finally:
        sys.path.remove(str(HERE))
    from vcmd import config as cfgmod

    cfg = cfgmod.load(config)
    ctl, samples = bench_tick.record(cfg, ticks)
    per_tick, _ = bench_tick.plain_loop(cfg, ctl, samples)
    p50, p99 = np.percentile(per_tick, [50, 99]) * 1e6
    return {"ticks": len(per_tick), "scan": bench_tick.SPEC, "p50": float(p50), "p99": float(p99),
            "mean": float(per_tick.mean() * 1e6)}


def part_tick(vcmd: list[str], config: Path, ticks: int) -> dict:
    r, _ = run_json(vcmd + ["bench", str(config), "--ticks", str(ticks), "--realtime-seconds", "0", "--json"],
                    timeout=600)
    v = r["virtual"]
    out = {"command": f"vcmd bench {config} --ticks {ticks} --realtime-seconds 0 --json",
           "vcmd_excluding_read_us": v["tick_cost_excluding_read_us"], "vcmd_whole_us": v["tick_cost_us"],
           # the figure: excluding the driver I/O, read and write (a vcmd bench that
           # times the write apart; before it did, the read only)
           "vcmd_excluding_io_us": v.get("tick_cost_excluding_io_us", v["tick_cost_excluding_read_us"]),
           "read_us": v["read_us"], "stages_us": v.get("stages_us"), "axes": v["axes"], "scan": v["scan"],
           "faults": v.get("faults"), "raw": r}
    try:
        out["plain"] = plain_tick(config, ticks)
        out["plain_over_vcmd_p50"] = out["plain"]["p50"] / out["vcmd_excluding_io_us"]["p50"]
    except Exception as err:  # noqa: BLE001 - the plain loop needs simple-pid and vcmd internals
        out["plain"] = {"error": f"{type(err).__name__}: {err}"}
        out["plain_over_vcmd_p50"] = None
    return out


# --- c. real time -------------------------------------------------------------------------------

def _ratio(a: float, b: float) -> float | None:
    if b > 0:
        return a / b
    return 0.0 if a == 0 else None          # None: vcmd had some and the bare loop none


def realtime_once(vcmd: list[str], config: Path, seconds: float) -> dict:
    r, wall = run_json(vcmd + ["bench", str(config), "--ticks", "1000", "--realtime-seconds", str(seconds), "--json"],
                       timeout=600 + 4 * seconds)
    rt = r["realtime"]
    late, bare = rt["lateness_us"], rt["bare_lateness_us"]
    ok = (rt["overruns"] <= SUSTAIN_FACTOR * rt["bare_overruns"]
          and late["p99"] <= SUSTAIN_FACTOR * bare["p99"])
    return {"rate_hz": rt["rate_hz"], "seconds": rt["seconds"], "overruns": rt["overruns"],
            "bare_overruns": rt["bare_overruns"], "ticks": int(round(rt["seconds"] * rt["rate_hz"])),
            "p99_lateness_us": late["p99"], "bare_p99_lateness_us": bare["p99"],
            "p50_lateness_us": late["p50"], "bare_p50_lateness_us": bare["p50"],
            "max_lateness_us": late["max"], "bare_max_lateness_us": bare["max"],
            "overruns_ratio": _ratio(rt["overruns"], rt["bare_overruns"]),
            "p99_ratio": _ratio(late["p99"], bare["p99"]), "sustained": ok,
            "scheduling": rt["scheduling"], "faults": rt.get("faults"), "process_wall_s": wall,
            "load_after": loadavg(), "raw": rt}


def part_realtime(vcmd: list[str], config: Path, seconds: float, rates: list[float], rates_seconds: float,
                  tmp: Path, spin_s: float | None = None) -> dict:
    base_rate = config_rate(config)
    main_cfg = config if spin_s is None else config_at_rate(config, base_rate, tmp, spin_s)
    out = {"command": f"vcmd bench {main_cfg} --ticks 1000 --realtime-seconds {seconds:g} --json",
           "spin_s": spin_s, "main": realtime_once(vcmd, main_cfg, seconds) if seconds > 0 else None,
           "sweep": []}
    for rate in rates:
        cfg = config if rate == base_rate and spin_s is None else config_at_rate(config, rate, tmp, spin_s)
        try:
            out["sweep"].append(realtime_once(vcmd, cfg, rates_seconds))
        except RuntimeError as err:
            out["sweep"].append({"rate_hz": rate, "seconds": rates_seconds, "error": str(err), "sustained": False})
    held = [r["rate_hz"] for r in ([out["main"]] if out["main"] else []) + out["sweep"] if r.get("sustained")]
    out["highest_sustained_rate_hz"] = max(held) if held else None
    return out


# --- d. start-up --------------------------------------------------------------------------------

def _notify_listener(path: str):
    """tests/daemon_rig.py's stand-in for systemd (a datagram socket; monotonic times)."""
    sys.path.insert(0, str(ROOT))
    try:
        from tests.daemon_rig import NotifyListener
    finally:
        sys.path.remove(str(ROOT))
    return NotifyListener(path)


def _first_ready(listener) -> tuple[float, str] | None:
    return next(((t, m) for t, m in list(listener.messages) if "READY=1" in m.split("\n")), None)


def serve_once(vcmd: list[str], config: Path, env: dict, timeout: float = 120.0) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench-kernel-serve-"))
    listener = _notify_listener(str(tmp / "notify.sock"))
    log = open(tmp / "serve.log", "w+")
    full_env = {**os.environ, **env, "NOTIFY_SOCKET": str(tmp / "notify.sock"), "VCMD_LOG_PRIORITY": "1"}
    t0 = time.monotonic()
    proc = subprocess.Popen(vcmd + ["serve", str(config), "--socket", str(tmp / "vcmd.sock"),
                                    "--recordings", str(tmp)],
                            cwd=ROOT, env=full_env, stdout=log, stderr=subprocess.STDOUT)
    out: dict = {"pid": proc.pid}
    try:
        ready = None
        deadline = t0 + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            ready = _first_ready(listener)
            if ready:
                break
            time.sleep(0.002)
        ready = ready or _first_ready(listener)
        if ready is None:
            raise RuntimeError(f"vcmd serve sent no READY=1 (exit {proc.poll()}): {_tail(log)}")
        out["ready_s"] = ready[0] - t0
        out["ready_message"] = ready[1]
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out["exit_code"] = proc.wait(30)
        out["stop_s"] = time.monotonic() - t_term
        out["clean_exit"] = out["exit_code"] == 0
    finally:
        if proc.poll() is None:              # never left running (it may hold SCHED_FIFO)
            proc.kill()
            proc.wait(10)
            out["killed"] = True
        listener.close()
        out["log_tail"] = _tail(log, 6)
        log.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _tail(f, lines: int = 20) -> str:
    f.flush()
    f.seek(0)
    return "\n".join(f.read().splitlines()[-lines:])


def part_startup(vcmd: list[str], config: Path, serve_config: Path, cold: bool) -> dict:
    cache = Path(tempfile.mkdtemp(prefix="bench-kernel-numba-cache-")) if cold else None
    env = {"NUMBA_CACHE_DIR": str(cache)} if cache else {}
    out = {"cold": cold, "NUMBA_CACHE_DIR": str(cache) if cache else os.environ.get("NUMBA_CACHE_DIR"),
           "run_command": f"vcmd run {config} --duration 0.1 --json",
           "serve_command": f"NOTIFY_SOCKET=... vcmd serve {serve_config} --socket ... --recordings ..."}
    try:
        # run first/second, then serve first/second, each with its own fresh cache when --cold
        for label in ("first", "second"):
            _, wall = run_json(vcmd + ["run", str(config), "--duration", "0.1", "--json"], timeout=600, env=env)
            out[f"run_{label}_s"] = wall
        if cache:
            shutil.rmtree(cache, ignore_errors=True)
            cache.mkdir()
        for label in ("first", "second"):
            out[f"serve_{label}"] = serve_once(vcmd, serve_config, env)
            out[f"serve_{label}_ready_s"] = out[f"serve_{label}"]["ready_s"]
    finally:
        if cache:
            out["cache_files"] = sum(1 for p in cache.rglob("*") if p.is_file())
            shutil.rmtree(cache, ignore_errors=True)
    return out


# --- the table ----------------------------------------------------------------------------------

def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def table(r: dict) -> str:
    m = r["machine"]
    lines = [f"machine: {m['cpu_model']}, {m['cpus']} CPUs ({m['cpus_usable']} usable)"
             + (f", ~{m['cpu_mhz']:.0f} MHz" if m.get("cpu_mhz") else "")
             + f"; Linux {m['kernel']}; Python {m['python']}; numba {m['numba'] or 'not installed'}",
             f"vcmd: {m.get('vcmd_path')} (git {m.get('vcmd_git_head') or '?'})",
             f"load average (1, 5, 15 min): start {r['load_start']}, end {r['load_end']}",
             f"{'figure':62s} {'value':>14s}"]

    def row(label, value):
        lines.append(f"{label:62s} {value:>14s}")
    if "virtual" in r:
        v = r["virtual"]
        row(f"a. virtual time: sim/wall, median of {v['repeats']} "
            f"({', '.join('%.2f' % x['ratio'] for x in v['runs'])})", f"{v['median_ratio']:.2f}x")
    if "tick" in r:
        t = r["tick"]
        e = t["vcmd_excluding_read_us"]
        row(f"b. tick excl. driver read, vcmd bench ({t['axes']} axes), p50 / p99 us", f"{e['p50']:.2f} / {e['p99']:.1f}")
        io = t.get("vcmd_excluding_io_us", e)
        row("   tick excl. driver read and write, p50 / p99 us", f"{io['p50']:.2f} / {io['p99']:.1f}")
        p = t["plain"]
        if "error" in p:
            row(f"   plain filterpy + simple-pid: {p['error'][:40]}", "-")
        else:
            row("   plain filterpy + simple-pid loop, p50 / p99 us", f"{p['p50']:.2f} / {p['p99']:.1f}")
            row("   plain / vcmd (excl. I/O) at p50", f"{t['plain_over_vcmd_p50']:.2f}x")
    if "realtime" in r:
        rt = r["realtime"]
        runs = ([("main", rt["main"])] if rt["main"] else []) + [("sweep", s) for s in rt["sweep"]]
        for kind, s in runs:
            head = f"c. real time {s['rate_hz'] / 1000:g} kHz, {s['seconds']:g} s" + (" (sweep)" if kind == "sweep" else "")
            if "error" in s:
                row(head + f": {s['error'][:30]}", "error")
                continue
            row(head + ": overruns vcmd / bare", f"{s['overruns']} / {s['bare_overruns']}")
            row(f"   of {s['ticks']} ticks; overruns ratio vcmd/bare", _f(s["overruns_ratio"]) if s["overruns_ratio"] is not None else "inf")
            row("   p99 lateness us, vcmd / bare", f"{s['p99_lateness_us']:.1f} / {s['bare_p99_lateness_us']:.1f}")
            row("   p99.9 / max lateness us, vcmd", f"{s['raw']['lateness_us']['p999']:.0f} / {s['max_lateness_us']:.0f}")
            row("   p99.9 / max lateness us, bare",
                f"{s['raw']['bare_lateness_us']['p999']:.0f} / {s['bare_max_lateness_us']:.0f}")
            row(f"   p99 ratio; sustained (both <= {SUSTAIN_FACTOR}x)",
                f"{_f(s['p99_ratio'])} {'yes' if s['sustained'] else 'no'}")
            row(f"   scheduling: {s['scheduling']['policy']} {s['scheduling'].get('priority')}, "
                f"faults {len(s.get('faults') or [])}", "")
        if rt.get("spin_s") is not None:
            row("   loop.realtime.spin_s (--spin-s) for these runs, us", f"{rt['spin_s'] * 1e6:g}")
        row("   highest rate sustained (of those run)", _f(rt["highest_sustained_rate_hz"], "{:g} Hz"))
    if "startup" in r:
        s = r["startup"]
        tag = " (--cold)" if s["cold"] else ""
        row(f"d. start-up{tag}: vcmd run --duration 0.1, first / second s",
            f"{s['run_first_s']:.2f} / {s['run_second_s']:.2f}")
        row("   vcmd serve, process start to READY=1, first / second s",
            f"{s['serve_first_ready_s']:.2f} / {s['serve_second_ready_s']:.2f}")
        row("   vcmd serve SIGTERM: exit codes, seconds to exit",
            f"{s['serve_first']['exit_code']},{s['serve_second']['exit_code']} "
            f"{s['serve_first']['stop_s']:.1f},{s['serve_second']['stop_s']:.1f}")
    lines.append(f"total wall time of this benchmark: {r['wall_s']:.0f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="default: config/sim-xy.yaml")
    p.add_argument("--serve-config", type=Path, help="config for the serve start-up (default: --config)")
    p.add_argument("--scan", default=DEFAULT_SCAN, help=f"virtual-time scan (default {DEFAULT_SCAN})")
    p.add_argument("--duration", type=float, default=10.0, help="virtual-time run, s of sim time (default 10)")
    p.add_argument("--repeats", type=int, default=3, help="virtual-time runs, the median reported (default 3)")
    p.add_argument("--ticks", type=int, default=20_000, help="ticks for the tick cost, both loops (default 20000)")
    p.add_argument("--realtime-seconds", type=float, default=60.0,
                   help="real time at the config's rate, s (default 60; 0: skip)")
    p.add_argument("--rates", default="", help="comma-separated rates [Hz] to repeat the real-time part at")
    p.add_argument("--rates-seconds", type=float, default=10.0, help="seconds per --rates run (default 10)")
    p.add_argument("--spin-s", type=float, help="loop.realtime.spin_s for every real-time run (default: the config's)")
    p.add_argument("--cold", action="store_true", help="start-up with a fresh empty NUMBA_CACHE_DIR")
    p.add_argument("--only", default=",".join(PARTS), help=f"parts to run, of {','.join(PARTS)}")
    p.add_argument("--vcmd", help="command that runs vcmd (default: the vcmd beside this python)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout instead of the table")
    p.add_argument("--output", type=Path, help="also write the JSON object to this file")
    args = p.parse_args(argv)
    parts = [x.strip() for x in args.only.split(",") if x.strip()]
    bad = set(parts) - set(PARTS)
    if bad:
        p.error(f"--only: unknown part(s) {', '.join(sorted(bad))}")
    rates = [float(x) for x in args.rates.split(",") if x.strip()]
    vcmd = vcmd_command(args.vcmd)
    config = args.config.resolve()
    serve_config = (args.serve_config or args.config).resolve()

    t0 = time.perf_counter()
    report: dict = {"argv": sys.argv, "vcmd_command": vcmd, "config": str(config),
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "load_start": loadavg(), "machine": machine()}
    tmp = Path(tempfile.mkdtemp(prefix="bench-kernel-"))
    try:
        if "startup" in parts:
            report["startup"] = part_startup(vcmd, config, serve_config, args.cold)
        if "virtual" in parts:
            report["virtual"] = part_virtual(vcmd, config, args.scan, args.duration, args.repeats)
        if "tick" in parts:
            report["tick"] = part_tick(vcmd, config, args.ticks)
        if "realtime" in parts and (args.realtime_seconds > 0 or rates):
            report["realtime"] = part_realtime(vcmd, config, args.realtime_seconds, rates, args.rates_seconds, tmp,
                                               args.spin_s)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report["load_end"] = loadavg()
    report["wall_s"] = time.perf_counter() - t0
    if args.output:
        args.output.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(report) if args.json else table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
