"""``vcmd``: run a job, check a config, estimate from a recording.

Every user mistake ends as one line on stderr and a non-zero exit code, never
a traceback: a traceback means a bug in vcmd, and should be reported.

Exit codes: 0 done; 1 bad input (config, spec, recording); 2 usage (an unknown
option, a missing argument: argparse's, in one line too); 3 the job ran but a
fault latched; 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import textwrap

from .. import __version__
from ..errors import VcmdError
from ..protocol import finite_or_null
from .cmd_identify import TESTS as IDENTIFY_TESTS
from .common import (EXIT_FAULT, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, OneLineParser, announce_on_stderr,
                     check_writable, parse_seconds, prepare_kernel, signals_interrupt)


#: commands that live in their own module ``vcmd.cli.cmd_NAME``, each with
#: ``add_parser(subparsers)`` that sets ``func`` through ``set_defaults``
COMMAND_MODULES = ("identify", "plot", "serve", "bench", "example")

EPILOG = """\
examples:
  vcmd run config/sim-xy.yaml --scan circle:diameter=2mm,frequency=0.15Hz
  vcmd run config/sim-xy.yaml --scan lissajous:amplitude=1mm,fx=5Hz,fy=4Hz --record out.csv
  vcmd run config/sim-dpf.yaml --scan sine:axis=x,amplitude=2.5mm,frequency=1Hz --json
  vcmd check config/sim-xy.yaml
  vcmd estimate config/sim-xy.yaml out.csv --axis x -o x.csv
  vcmd example sim-xy > my.yaml          (vcmd example lists the configs that ship with vcmd)

trajectory specs (units on every value; lengths must name theirs, other bare numbers are SI):
  hold[:position=0.5mm]                    step:amplitude=1mm[,at=0.5s,rise=100ms]
  sine|triangle|square:amplitude=..,frequency=..[,axis=x,phase=90deg,offset=..]
  circle:diameter=2mm,frequency=0.15Hz[,direction=cw,axes=x/y]
  lissajous:amplitude=1mm,fx=5Hz,fy=4Hz    zigzag:amplitude=1mm,fx=0.15Hz,fy=0.75Hz
  raster:width=2mm,height=2mm,lines=10,frequency=0.5Hz
  every scan also takes ramp=S (smooth blend-in time) and duration=S

exit codes: 0 done, 1 bad input (config, spec, recording), 2 usage, 3 a fault latched,
  130 interrupted
"""

#: what vcmd run's table means (format_summary; the figures are vcmd.telemetry.AxisStats')
RUN_TABLE_HELP = """\
the result table, per axis, over the ticks the axis was enabled (the blend-in ramp included,
the settle time not), against the true position x (the simulator's, or an encoder's; "-" for a
device that knows none):
  est rms, est max [um]      rms and max of |xhat - x|: how far the sensorless estimate was off
  track rms, track max [um]  rms and max of |r - x|: how far the stage was from the reference r
  accuracy [%]               100 (1 - track max / amplitude), the amplitude half the span of r
                             ("-" for a reference that does not move, such as hold)
  R est [ohm]                the coil resistance the estimator ended with (kalman tracks it as
                             the coil heats; backemf keeps the config's)

settle time: before it enables, vcmd run holds every axis disabled for loop.settle_s (at least
1.5 periods of the stage's resonance), averaging the converters' offsets and making sure the
stage is at rest (longer while it still rings, up to 30 s). It is part of the stage time the
first line reports, not of --duration.

"""


ESTIMATE_DESCRIPTION = "\n\n".join(textwrap.fill(p, 88, break_on_hyphens=False) for p in (
    "Run an axis's estimator on a CSV recording with columns t [s], v [V] and i [A] (axis-prefixed "
    "columns such as x.v_V are found by --axis). Writes t_s,x_m with one row per input row.",
    "By default the estimate is smoothed: the observer runs forward from an unknown state (the "
    "position anywhere in the stroke, any velocity the stage can reach) with a time-varying gain, "
    "then backwards over the whole recording (a Rauch-Tung-Striebel smoother), so every row uses the "
    "rows after it too. That is the better answer offline, and a recording that starts with the "
    "stage moving is right within a fraction of a second. External force steps (a cable pull) are "
    "found by a causal pass first and smoothed over as known forces, as is the force of a stiffness "
    "error it tracks (estimator.track_stiffness); an axis whose model has alpha(x) and k(x) "
    "(nonlinear:) runs causal.",
    "--causal gives what a live loop would have seen instead: each row from the rows before it "
    "only. On a vcmd run recording that is the loop's own xhat."))

ESTIMATE_EPILOG = """\
examples:
  vcmd estimate config/sim-xy.yaml out.csv --axis x -o x.csv
  vcmd estimate config/sim-xy.yaml out.csv --axis x --causal -o live.csv

docs/estimator.md ("Offline") says what each assumes.
"""


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="vcmd",
        description="Sensorless position control of voice-coil flexure stages: the stage position is "
                    "estimated from the coil's voltage and current, and a PID loop closes on it.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"vcmd {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    run = sub.add_parser("run", help="run one scan from start to finish and print how well it tracked",
                         description="Open the devices disabled, zero the converters' offsets, enable, "
                                     "run the scan (smoothly from where the stage is), disable. On the "
                                     "simulator this runs in virtual time, as fast as the machine allows.",
                         epilog=RUN_TABLE_HELP + EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("config", help="YAML config, for example config/sim-xy.yaml")
    run.add_argument("--scan", metavar="SPEC", help="trajectory spec (default: the config's 'scan', else hold)")
    run.add_argument("--duration", metavar="S",
                     help="how long to scan after the settle time (the axes held disabled at the start "
                          "while the converters' offsets are zeroed; see below), in s or with a unit: 2.5, "
                          "2s, 500ms, 1min (default: one period plus the ramp)")
    run.add_argument("--record", metavar="FILE", help="write every tick to this CSV recording")
    run.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of a table")
    run.add_argument("--realtime", action="store_true",
                     help="run in real time even on the simulator (default: virtual time on sim)")
    run.add_argument("--identify", metavar="TEST", choices=IDENTIFY_TESTS,
                     help="commissioning: drive --axis open loop with TEST's excitation (electrical, step, "
                          "sweep, nonlinear) and write the identified parameters (see vcmd identify); the "
                          "recording is kept only if --record names it")
    run.add_argument("--axis", help="the axis --identify drives")
    run.add_argument("-o", "--output", metavar="OUT.yaml",
                     help="where --identify writes its result (default identify-AXIS-TEST.yaml)")
    run.add_argument("--mass-kg", type=float, metavar="M", help="weighed moving mass, for --identify sweep")
    run.add_argument("--degree", type=int, default=2, metavar="N",
                     help="for --identify nonlinear: the polynomials' degree, 1 to 4 (default 2)")

    check = sub.add_parser("check", help="validate a config and print it resolved, with every default",
                           description="Load CONFIG with every check the loop would make; print the "
                                       "resolved config (defaults filled in) or the first problem.")
    check.add_argument("config", help="YAML config to validate, for example config/sim-xy.yaml")
    check.add_argument("--json", action="store_true", help="print the resolved config as JSON")

    est = sub.add_parser("estimate", help="run the estimator on a recording (t, v, i columns)",
                         description=ESTIMATE_DESCRIPTION, epilog=ESTIMATE_EPILOG,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    est.add_argument("config", help="YAML config whose axis model (coil, stage, estimator) runs on the "
                                    "recording, for example config/sim-xy.yaml")
    est.add_argument("recording", metavar="REC.csv",
                     help="CSV with t [s] and the axis's v [V], i [A] (a vcmd run --record file, or "
                          "plain t,v,i)")
    est.add_argument("--axis", help="which axis (needed when the recording has several)")
    est.add_argument("-o", "--output", required=True, metavar="OUT.csv",
                     help="where the estimate goes: t_s,x_m, one row per recording row")
    est.add_argument("--causal", action="store_true",
                     help="no smoothing: each row estimated from the rows before it, as the live loop "
                          "does (a vcmd run recording gives back its xhat); a recording that does not "
                          "start disabled starts from an unknown state")
    run.set_defaults(func=cmd_run)
    check.set_defaults(func=cmd_check)
    est.set_defaults(func=cmd_estimate)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"vcmd.cli.cmd_{name}")
        except ModuleNotFoundError as err:
            if err.name != f"vcmd.cli.cmd_{name}":
                raise
            continue
        module.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except VcmdError as err:
        print(f"vcmd: error: {err}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("vcmd: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK


def cmd_check(args) -> int:
    from .. import config as cfgmod

    cfg = cfgmod.load(args.config)
    plain = cfgmod.to_plain(cfg)
    if args.json:
        print(json.dumps(finite_or_null(plain), indent=2, allow_nan=False))
    else:
        import yaml

        print(f"# {args.config}: OK ({_count(len(cfg.axes), 'axis', 'axes')}, "
              f"{_count(len(cfg.devices), 'device', 'devices')}, "
              f"{cfg.loop.rate_hz:g} Hz, {'virtual' if cfg.virtual_time() else 'real'} time)")
        print(yaml.safe_dump(plain, sort_keys=False, default_flow_style=None), end="")
    return EXIT_OK


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def cmd_run(args) -> int:
    from .. import config as cfgmod
    from ..job import resolve_scan, run_job
    from .progress import Progress

    args.duration = parse_seconds(args.duration, "--duration")
    cfg = cfgmod.load(args.config)
    if args.identify:
        from .cmd_identify import run_live

        return run_live(args, cfg)
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise VcmdError(f"--duration must be a positive number of seconds, got {args.duration}")
    scan = resolve_scan(cfg, args.scan, args.duration)
    check_writable(args.record, "the recording")
    prepare_kernel()
    bar = Progress("vcmd run", unit="s")
    try:
        with signals_interrupt():
            result = run_job(cfg, scan, record=args.record, progress=bar,
                             virtual=False if args.realtime else None)
    finally:
        bar.close()
    s = result.summary
    if args.json:
        print(json.dumps(finite_or_null(s), allow_nan=False))
    else:
        print(format_summary(s))
    if s["interrupted"]:
        return EXIT_INTERRUPTED
    return EXIT_FAULT if result.faults else EXIT_OK


def _um(value) -> str:
    return "-" if value is None else f"{value * 1e6:9.3f}"


def format_summary(s: dict) -> str:
    lines = [f"{s['scan']} on {s['config']}: {s['sim_time_s']:.3f} s of stage time "
             f"({s['ticks']} ticks at {s['rate_hz']:g} Hz) in {s['wall_time_s']:.2f} s wall"
             + (f", {s['realtime_factor']:.1f}x real time" if s.get("realtime_factor") else "")]
    lines.append(f"{'axis':6s} {'estimator':9s} {'est rms':>9s} {'est max':>9s} {'track rms':>9s} "
                 f"{'track max':>9s} {'accuracy':>9s} {'R est':>8s}")
    lines.append(f"{'':6s} {'':9s} {'[um]':>9s} {'[um]':>9s} {'[um]':>9s} {'[um]':>9s} {'[%]':>9s} "
                 f"{'[ohm]':>8s}")
    for name, a in s["axes"].items():
        acc = "-" if a.get("accuracy_percent") is None else f"{a['accuracy_percent']:9.2f}"
        res = "-" if a.get("resistance_estimate_ohm") is None else f"{a['resistance_estimate_ohm']:8.3f}"
        lines.append(f"{name:6s} {a['estimator']:9s} {_um(a['estimate_error_rms_m'])} "
                     f"{_um(a['estimate_error_max_m'])} {_um(a['tracking_error_rms_m'])} "
                     f"{_um(a['tracking_error_max_m'])} {acc:>9s} {res:>8s}")
    if not s["virtual_time"]:
        sched = s["scheduling"]
        missed = f", {s['missed_ticks']} ticks given up after stalls" if s.get("missed_ticks") else ""
        lines.append(f"real time: {s['overruns']} overruns{missed}, worst lateness {s['max_lateness_s'] * 1e6:.0f} us, "
                     f"{sched['policy']}" + "".join(f"\n  note: {n}" for n in sched["notes"]))
    if s.get("telemetry_dropped_rows"):
        lines.append(f"telemetry: {s['telemetry_dropped_rows']} rows dropped (ring full)")
    if s["recording"]:
        lines.append(f"recording: {s['recording']} ({s['recorded_rows']} rows)")
    if s.get("recording_error"):
        lines.append(f"RECORDING FAILED: {s['recording_error']}")
    for f in s["faults"]:
        lines.append(f"FAULT axis {f['axis']}: {f['cause']} at t={f['t_s']:.4f} s (tick {f['tick']})"
                     + (f": {f['detail']}" if f["detail"] else ""))
    for note in s.get("notes", []):
        lines.append(f"note: {note}")
    if s["interrupted"]:
        lines.append("interrupted: outputs zeroed, recording flushed")
    return "\n".join(lines)


def cmd_estimate(args) -> int:
    from .. import config as cfgmod
    from .. import recording

    cfg = cfgmod.load(args.config)
    rec = recording.read(args.recording)
    axis = args.axis
    if axis is None:
        axis = rec.select_axis(None) or (list(cfg.axes)[0] if len(cfg.axes) == 1 else None)
        if axis is None:
            raise VcmdError(f"the config has axes {', '.join(cfg.axes)}: choose one with --axis")
    recording.coil_columns(rec, axis, cfg.axes)    # a wrong file is one line now, before the estimator loads
    check_writable(args.output, "the estimate")
    from ..offline import estimate
    from .progress import Progress
    if not args.causal:
        from ..estimators.smoother import warm_up

        warm_up(announce_on_stderr)
    bar = Progress("vcmd estimate", unit="samples")
    try:
        t, x, _ = estimate(cfg, rec, axis, smooth=not args.causal, progress=bar)
    finally:
        bar.close()
    try:
        recording.write_columns(args.output, ["t_s", "x_m"], [t, x])
    except OSError as err:
        raise VcmdError(f"cannot write {args.output}: {err.strerror or err}") from err
    if rec.dropped_partial_line:
        print(f"vcmd: note: {args.recording} ended in a partial line (a crash?); it was ignored",
              file=sys.stderr)
    # a command that succeeds in silence leaves the user to look for the file to know it worked
    print(f"wrote {args.output} ({len(t)} rows)")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
