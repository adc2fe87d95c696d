"""The stage is never its model (issue 14): tracking against the true position when the true
plant differs from the model, for each estimator variant, in one run.

Each case is a ``vcmd run`` of one scan on a copy of the base config (``--config``; default
config/sim-xy.yaml, later config/sim-bench.yaml) in which only the TRUE plant is changed: the
``sim`` device's ``channels.<ch>.coil/stage`` overrides, ``heating``, ``vibration``, or a
``disturbance`` fault (a cable pull). The axes' model (``axes.<a>.coil/stage``) is never
touched, so the controller meets a bench that is not what commissioning told it. Each
estimator variant (:data:`VARIANTS`) is a set of overrides of every axis's ``estimator:`` block,
applied to the same copy; ``today`` is the config as it is.

Figures per case and variant, the worse of the axes:
  * tracking RMS and max |r - x| [um], x the simulator's true position (``vcmd run --json``'s
    ``tracking_error_*``: the reference minus the sim's true x over the enabled ticks, the
    blend-in included; not the estimate);
  * estimate error RMS |xhat - x| [um];
  * faults (axis, cause, time [s] from the first sample);
  * for a cable pull, the settle time after each edge: from the edge until the recorded
    tracking error (largest over the axes) stays under 2 um up to the next edge or the end.
Each case is checked against the issue's "Must show" targets (PASS/FAIL); a fault fails any case.

Virtual time (no --realtime), seeded noise: the same run twice gives the same table.

    python benchmarks/bench_realistic.py                       # every case, every variant
    python benchmarks/bench_realistic.py --config config/sim-bench.yaml
    python benchmarks/bench_realistic.py --quick               # a short smoke: 4 cases, 3 s each
    python benchmarks/bench_realistic.py --cases 'circle-pull*' --variants today --json
    python benchmarks/bench_realistic.py --variants today --variant 'f10=disturbance_force_n: 0.01'
                                                               # today beside a variant of your own
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import fnmatch
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "config" / "sim-xy.yaml"

#: Estimator variants: each a set of overrides of every axis's ``estimator:`` block
#: (vcmd.config.EstimatorConfig). A new estimator is one line here, for example
#: ``"mass": {"track_mass": True}``; a key this checkout does not have is refused with a
#: message, before anything runs.
VARIANTS: dict[str, dict] = {
    "today": {},                                   # the shipped estimator (track_force on; dk on evidence where the amplifier is modelled)
    "held": {"track_stiffness": False},           # dk held: the default until stop 29
    "stiffness": {"track_stiffness": True},        # the stiffness filter on, the amplifier modelled or not (docs/estimator.md)
    "no-force": {"track_force": False},            # without the force-step detector, as up to stop 21
    # the stiffness filter without its excitation gate, as up to stop 24
    "ungated": {"track_stiffness": True, "stiffness_min_frequency_ratio": 0.0},
}

CIRCLE = "circle:diameter=2mm,frequency=0.15Hz"
LISSAJOUS = "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"
RASTER = "raster:width=2mm,height=1mm,lines=10,frequency=1Hz"
DURATION_S = 20.0
#: a cable pull starts this long after the first sample (the circle's 1 s blend-in is long over)
PULL_AT_S = 8.0
PULL_HOLD_S = 3.0
#: the settle criterion after each edge of a pull
SETTLE_UNDER_M = 2e-6
QUICK_DURATION_S = 3.0
QUICK_PULL_AT_S = 1.5
QUICK_PULL_HOLD_S = 0.8
QUICK_CASES = ("circle-base", "circle-stiffness+2%", "circle-pull-0.2N", "lissajous-stiffness-2%")
#: where the issue's targets for the base itself apply: sim-bench, not the idealised sim-xy
BENCH_STEM = "sim-bench"


@dataclass(frozen=True)
class Targets:
    """What a case must show (None: reported only). Any fault fails a case."""

    rms_um: float | None = None
    max_um: float | None = None
    settle_s: float | None = None     # back under SETTLE_UNDER_M within this after each edge

    def words(self) -> str:
        parts = [f"rms<={self.rms_um:g}" if self.rms_um is not None else "",
                 f"max<={self.max_um:g}" if self.max_um is not None else "",
                 f"settle<={self.settle_s:g}s" if self.settle_s is not None else ""]
        return " ".join(p for p in parts if p) or "reported"


@dataclass(frozen=True)
class Plant:
    """What a deviation needs of the base's true plant: its sim devices, each with its
    channels' true parameters (vcmd.hal.plant_config.PlantParams) and its vibration."""

    channels: dict          # device name -> {channel: PlantParams}
    vibration_n: dict       # device name -> force_rms_n
    pulled: tuple           # (device, channel) a cable pulls on: the first axis's drive


#: a deviation edits the raw YAML mapping of the base (data) given the base's true plant
Deviation = Callable[[dict, Plant, "Timing"], None]


@dataclass(frozen=True)
class Timing:
    duration_s: float = DURATION_S
    pull_at_s: float = PULL_AT_S
    pull_hold_s: float = PULL_HOLD_S


@dataclass(frozen=True)
class Case:
    name: str
    scan: str
    what: str                                   # the deviation in words
    deviation: Deviation | None = None
    targets: Targets = field(default_factory=Targets)
    pull_n: float | None = None                 # a cable pull: record, and time each edge


def _channel(dev: dict, ch: str, part: str) -> dict:
    chans = dev.setdefault("channels", {}) or {}
    dev["channels"] = chans
    entry = chans.setdefault(ch, {}) or {}
    chans[ch] = entry
    block = entry.setdefault(part, {}) or {}
    entry[part] = block
    return block


def scaled(part: str, key: str, factor: float) -> Deviation:
    """Every true channel's ``part.key`` (coil/stage) times ``factor``, from the base's true value."""
    def apply(data: dict, plant: Plant, timing: Timing) -> None:
        for name, chans in plant.channels.items():
            for ch, params in chans.items():
                _channel(data["devices"][name], ch, part)[key] = getattr(params, key) * factor
    return apply


def heating(thermal_resistance_k_per_w: float, thermal_time_constant_s: float) -> Deviation:
    def apply(data: dict, plant: Plant, timing: Timing) -> None:
        for name in plant.channels:
            dev = data["devices"][name]
            dev["heating"] = {**(dev.get("heating") or {}),
                              "thermal_resistance_k_per_w": thermal_resistance_k_per_w,
                              "thermal_time_constant_s": thermal_time_constant_s}
    return apply


def vibration(force_rms_n: float | None = None, times: float | None = None) -> Deviation:
    """Floor vibration at ``force_rms_n``, or ``times`` the base's."""
    def apply(data: dict, plant: Plant, timing: Timing) -> None:
        for name in plant.channels:
            dev = data["devices"][name]
            rms = force_rms_n if force_rms_n is not None else times * plant.vibration_n[name]
            dev["vibration"] = {**(dev.get("vibration") or {}), "force_rms_n": rms}
    return apply


def pull(force_n: float) -> Deviation:
    """A cable pull: ``force_n`` on the first axis's channel, held ``timing.pull_hold_s``."""
    def apply(data: dict, plant: Plant, timing: Timing) -> None:
        name, ch = plant.pulled
        dev = data["devices"][name]
        dev["faults"] = list(dev.get("faults") or []) + [
            {"kind": "disturbance", "channel": ch, "at_s": timing.pull_at_s,
             "duration_s": timing.pull_hold_s, "force_n": force_n}]
    return apply


def cases(base_stem: str) -> list[Case]:
    """The case list (issue 14, Must show): circle 2 mm at 0.15 Hz unless named otherwise."""
    bench = base_stem == BENCH_STEM
    pull_t = Targets(rms_um=5.0, max_um=40.0, settle_s=0.5)
    out = [Case("circle-base", CIRCLE, "none (the base config)",
                targets=Targets(rms_um=2.0, max_um=10.0) if bench else Targets())]
    for sign, f in (("+", 1.02), ("-", 0.98)):
        out.append(Case(f"circle-stiffness{sign}2%", CIRCLE, f"stiffness x{f:g}", scaled("stage", "stiffness_n_per_m", f),
                        Targets(rms_um=3.0)))
    for sign, f in (("+", 1.02), ("-", 0.98)):
        out.append(Case(f"circle-force-constant{sign}2%", CIRCLE, f"force constant x{f:g}",
                        scaled("coil", "force_constant_n_per_a", f), Targets(rms_um=6.0)))
    out.append(Case("circle-payload+10%", CIRCLE, "mass x1.1", scaled("stage", "mass_kg", 1.1), Targets(rms_um=1.0)))
    for sign, f in (("+", 1.3), ("-", 0.7)):
        out.append(Case(f"circle-damping{sign}30%", CIRCLE, f"damping x{f:g}",
                        scaled("stage", "damping_n_s_per_m", f), Targets(rms_um=1.0)))
    out += [
        Case("circle-coil-warm-3%", CIRCLE, "coil resistance x1.03 from the start",
             scaled("coil", "resistance_ohm", 1.03), Targets(rms_um=1.0)),
        Case("circle-coil-heating", CIRCLE, "coil heating 20 K/W, 30 s", heating(20.0, 30.0), Targets(rms_um=2.0)),
        Case("circle-vibration-5mN", CIRCLE, "floor vibration 5 mN rms", vibration(force_rms_n=0.005),
             Targets(rms_um=1.0)),
        Case("circle-vibration-x10", CIRCLE, "floor vibration x10 the base's", vibration(times=10.0)),
    ]
    for force in (0.05, 0.2, 0.5):
        out.append(Case(f"circle-pull-{force:g}N", CIRCLE, f"{force:g} N cable pull", pull(force),
                        pull_t if force == 0.2 else Targets(), pull_n=force))
    out += [
        Case("lissajous-base", LISSAJOUS, "none (the base config)", targets=Targets(rms_um=5.0)),
        Case("lissajous-stiffness-2%", LISSAJOUS, "stiffness x0.98", scaled("stage", "stiffness_n_per_m", 0.98),
             Targets(rms_um=5.0)),
        Case("lissajous-stiffness+2%", LISSAJOUS, "stiffness x1.02", scaled("stage", "stiffness_n_per_m", 1.02)),
        Case("lissajous-coil-warm-3%", LISSAJOUS, "coil resistance x1.03 from the start",
             scaled("coil", "resistance_ohm", 1.03)),
        Case("lissajous-coil-heating", LISSAJOUS, "coil heating 20 K/W, 30 s", heating(20.0, 30.0)),
        Case("lissajous-payload+10%", LISSAJOUS, "mass x1.1", scaled("stage", "mass_kg", 1.1)),
        Case("raster-base", RASTER, "none (the base config)"),
    ]
    return out


# -- the copy of the config ----------------------------------------------------------------------

def true_plant(config_path: Path) -> Plant:
    """The base's true plant, as its sim devices resolve it (presets with overrides)."""
    from vcmd import config as vconfig

    cfg = vconfig.load(config_path)
    channels, vib = {}, {}
    for name, dev in cfg.devices.items():
        if dev.driver != "sim":
            continue
        cls = dev.driver_class
        channels[name] = {ch: cls.plant_params(dev.options, ch) for ch in cls.channels(dev.options)}
        vib[name] = dev.options.vibration.force_rms_n
    if not channels:
        raise SystemExit(f"{config_path}: no 'sim' device: the true plant can only be changed in the simulator")
    first = next(iter(cfg.axes.values()))
    pulled = (first.drive.device, first.drive.channel)
    if pulled[0] not in channels:
        raise SystemExit(f"{config_path}: the first axis is not driven by a 'sim' device")
    return Plant(channels=channels, vibration_n=vib, pulled=pulled)


def check_variants(variants: dict[str, dict]) -> None:
    """Refuse a variant that names an estimator key this checkout does not have."""
    from vcmd.config import EstimatorConfig

    known = [f.name for f in dataclasses.fields(EstimatorConfig)]
    for name, overrides in variants.items():
        unknown = [k for k in overrides if k not in known]
        if unknown:
            raise SystemExit(f"variant {name!r}: the estimator block has no key {', '.join(map(repr, unknown))} "
                             f"in this checkout (is the new estimator merged?); its keys: {', '.join(known)}")


def build_config(base: dict, case: Case, plant: Plant, timing: Timing, overrides: dict) -> dict:
    """The case's config: the base with the true plant changed and the estimator overrides."""
    data = copy.deepcopy(base)
    if case.deviation is not None:
        case.deviation(data, plant, timing)
    for axis in data["axes"].values():
        if overrides:
            axis["estimator"] = {**(axis.get("estimator") or {}), **overrides}
    return data


# -- running --------------------------------------------------------------------------------------

@dataclass
class Result:
    case: str
    variant: str
    scan: str
    what: str
    targets: Targets
    tracking_rms_m: float | None = None
    tracking_max_m: float | None = None
    estimate_rms_m: float | None = None
    faults: list = field(default_factory=list)
    settle_s: list = field(default_factory=list)     # per edge; None: never back under
    error: str | None = None
    wall_s: float = 0.0

    @property
    def verdict(self) -> str:
        if self.error:
            return "ERROR"
        t = self.targets
        bad = bool(self.faults)
        if t.rms_um is not None:
            bad |= self.tracking_rms_m is None or self.tracking_rms_m > t.rms_um * 1e-6
        if t.max_um is not None:
            bad |= self.tracking_max_m is None or self.tracking_max_m > t.max_um * 1e-6
        if t.settle_s is not None:
            bad |= not self.settle_s or any(s is None or s > t.settle_s for s in self.settle_s)
        if bad:
            return "FAIL"
        return "PASS" if t != Targets() else "ok"

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["targets"] = dataclasses.asdict(self.targets)
        d["verdict"] = self.verdict
        return d


def settle_times(recording: Path, edges: list[float], end_s: float) -> list[float | None]:
    """Per edge: how long until the tracking error (largest over the axes) stays under
    SETTLE_UNDER_M up to the next edge (or the end); None if it is not under by then."""
    from vcmd.recording import read

    rec = read(recording)
    t = rec.find("t", None)
    err = np.zeros(len(t))
    for axis in rec.axes():
        e = np.abs(rec.find("r", axis) - rec.find("x", axis))
        e[rec.find("enabled", axis) < 0.5] = 0.0
        err = np.maximum(err, e)
    out = []
    bounds = list(edges) + [end_s]
    for k, edge in enumerate(edges):
        window = (t >= edge) & (t < bounds[k + 1])
        tw, ew = t[window], err[window]
        if not len(tw):
            out.append(None)
            continue
        above = np.nonzero(ew >= SETTLE_UNDER_M)[0]
        if not len(above):
            out.append(0.0)
        elif above[-1] == len(ew) - 1:
            out.append(None)
        else:
            out.append(float(tw[above[-1] + 1] - edge))
    return out


def run_one(path: Path, case: Case, variant: str, timing: Timing) -> Result:
    res = Result(case.name, variant, case.scan, case.what, case.targets)
    record = path.with_suffix(".csv") if case.pull_n is not None else None
    cmd = [sys.executable, "-m", "vcmd.cli.main", "run", str(path), "--scan", case.scan,
           "--duration", f"{timing.duration_s:g}", "--json"]
    if record is not None:
        cmd += ["--record", str(record)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    res.wall_s = time.perf_counter() - t0
    try:
        summary = json.loads(proc.stdout)
    except ValueError:
        last = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        res.error = last
        return res
    axes = summary["axes"].values()
    res.tracking_rms_m = _worst(a["tracking_error_rms_m"] for a in axes)
    res.tracking_max_m = _worst(a["tracking_error_max_m"] for a in axes)
    res.estimate_rms_m = _worst(a["estimate_error_rms_m"] for a in axes)
    res.faults = [{"axis": f.get("axis"), "cause": f.get("cause"), "t_s": f.get("t_s")} for f in summary["faults"]]
    if record is not None:
        edges = [timing.pull_at_s, timing.pull_at_s + timing.pull_hold_s]
        res.settle_s = settle_times(record, edges, summary["sim_time_s"])
        record.unlink(missing_ok=True)
    return res


def _worst(values) -> float | None:
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    return math.nan if any(math.isnan(v) for v in vals) else max(vals)


# -- the table --------------------------------------------------------------------------------------

def _um(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e6:.2f}"


def _settle(values: list) -> str:
    return " / ".join("never" if s is None else f"{s:.3f}" for s in values) if values else ""


def table(results: list[Result], title: str) -> str:
    head = ("case", "variant", "track RMS um", "track max um", "est RMS um", "faults", "settle s (on / off)",
            "target", "result")
    rows = []
    for r in results:
        faults = "; ".join(f"{f['axis']}: {f['cause']} at {f['t_s']:.3f} s" for f in r.faults) or "none"
        if r.error:
            faults = f"error: {r.error}"
        rows.append((r.case, r.variant, _um(r.tracking_rms_m), _um(r.tracking_max_m), _um(r.estimate_rms_m),
                     faults, _settle(r.settle_s), r.targets.words(), r.verdict))
    lines = [title, "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="the base config (default: %(default)s)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"estimator variants, comma-separated, of: {', '.join(VARIANTS)} (default: all)")
    p.add_argument("--cases", help="case names or globs, comma-separated (default: all; --list shows them)")
    p.add_argument("--list", action="store_true", help="print the case names and what each changes, and stop")
    p.add_argument("--quick", action="store_true",
                   help=f"a short smoke: {len(QUICK_CASES)} cases (unless --cases), {QUICK_DURATION_S:g} s each")
    p.add_argument("--workers", type=int, default=2, help="vcmd run processes at once (default: 2)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout instead of a table")
    p.add_argument("--keep", type=Path, metavar="DIR", help="write the case configs here and keep them")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=KEYS",
                   help="one more variant, run after --variants: its name, '=', and estimator keys in YAML "
                        "flow style without the braces, e.g. 'f10=disturbance_force_n: 0.01, "
                        "resistance_averaging_s: 0.1' (repeatable)")
    args = p.parse_args(argv)

    chosen = [v.strip() for v in args.variants.split(",") if v.strip()]
    missing = [v for v in chosen if v not in VARIANTS]
    if missing or not (chosen or args.variant):
        p.error(f"unknown variant {', '.join(missing) or '(none)'}; variants: {', '.join(VARIANTS)}")
    from vcmd.config import estimator_keys
    from vcmd.errors import ConfigError

    variants = {v: VARIANTS[v] for v in chosen}
    for spec in args.variant:
        name, sep, keys = spec.partition("=")
        name = name.strip()
        if not sep or not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
            p.error(f"--variant {spec!r}: NAME=KEYS, the name of letters, digits and _.+- (it names "
                    "files), e.g. 'f10=disturbance_force_n: 0.01'")
        if name in variants:
            p.error(f"--variant {spec!r}: a variant {name!r} is in the run already")
        try:
            variants[name] = estimator_keys(keys)
        except ConfigError as err:
            p.error(f"--variant {spec!r}: {err}")
    check_variants(variants)

    all_cases = cases(args.config.stem)
    if args.list:
        for c in all_cases:
            print(f"{c.name:26s} {c.scan:40s} {c.what}  [{c.targets.words()}]")
        return 0
    if args.cases:
        patterns = [c.strip() for c in args.cases.split(",") if c.strip()]
        for pat in patterns:
            if not any(fnmatch.fnmatchcase(c.name, pat) for c in all_cases):
                p.error(f"no case matches {pat!r}; cases: {', '.join(c.name for c in all_cases)}")
        selected = [c for c in all_cases if any(fnmatch.fnmatchcase(c.name, pat) for pat in patterns)]
    elif args.quick:
        selected = [c for c in all_cases if c.name in QUICK_CASES]
    else:
        selected = all_cases
    timing = Timing(QUICK_DURATION_S, QUICK_PULL_AT_S, QUICK_PULL_HOLD_S) if args.quick else Timing()

    from vcmd import config as vconfig

    try:
        plant = true_plant(args.config)
    except ConfigError as err:
        raise SystemExit(str(err)) from None
    base = yaml.safe_load(args.config.read_text(encoding="utf-8"))

    with tempfile.TemporaryDirectory(prefix="bench-realistic-") as tmp:
        where = args.keep or Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        jobs = []
        for case in selected:
            for variant, overrides in variants.items():
                path = where / f"{case.name}--{variant}.yaml".replace("%", "pc").replace("+", "p")
                path.write_text(yaml.safe_dump(build_config(base, case, plant, timing, overrides), sort_keys=False),
                                encoding="utf-8")
                try:
                    vconfig.load(path)           # a bad override: one line here, not a failed job each
                except ConfigError as err:
                    raise SystemExit(f"case {case.name}, variant {variant}: {err}") from None
                jobs.append((path, case, variant))
        results: dict[int, Result] = {}
        t0 = time.perf_counter()

        def done(k: int, r: Result) -> None:
            results[k] = r
            print(f"[{len(results)}/{len(jobs)}] {r.case} {r.variant}: rms {_um(r.tracking_rms_m)} um, "
                  f"{r.verdict} ({r.wall_s:.1f} s; {time.perf_counter() - t0:.0f} s in all)", file=sys.stderr)

        if jobs:      # the first alone: a cold numba cache is compiled once, not by both workers
            done(0, run_one(*jobs[0], timing))
        with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
            futures = {pool.submit(run_one, *job, timing): k for k, job in enumerate(jobs) if k}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
        ordered = [results[k] for k in range(len(jobs))]

    if args.json:
        print(json.dumps({"config": str(args.config), "quick": args.quick, "duration_s": timing.duration_s,
                          "results": [r.as_dict() for r in ordered]}, indent=1))
    else:
        shown = args.config.resolve()
        shown = shown.relative_to(ROOT) if shown.is_relative_to(ROOT) else shown
        title = (f"{shown}, {timing.duration_s:g} s per case" + (" (--quick: not the issue's figures)"
                                                                         if args.quick else ""))
        print(table(ordered, title))
    targeted = [r for r in ordered if r.verdict in ("PASS", "FAIL", "ERROR")]
    if not args.json:
        print(f"\n{sum(r.verdict == 'PASS' for r in targeted)} of {len(targeted)} targets met; "
              f"{sum(bool(r.faults) for r in ordered)} runs faulted; {sum(r.error is not None for r in ordered)} errors")
    return 1 if any(r.error for r in ordered) else 0


if __name__ == "__main__":
    sys.exit(main())
