"""``vcmd identify``: commissioning tests on a recording, and their live form in ``vcmd run``.

The result file starts with the ``coil``, ``stage``, ``amplifier`` and/or ``nonlinear`` sections under exactly
the config's keys, so they can be pasted under ``axes.NAME`` as they are. How far to trust them lives in
separate top-level keys (``uncertainty``, ``fit``, ``details``, ``notes``) that a config never
has, plus comments; keys a test does not measure are copied from the config and marked so.
"""

from __future__ import annotations

import math
import os
import tempfile
from datetime import datetime, timezone

from ..errors import VcmdError
from .common import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, check_writable, prepare_kernel, signals_interrupt

TESTS = ("electrical", "step", "sweep", "nonlinear")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "identify", help="measure coil and stage parameters from a recording (commissioning)",
        description="Identify an axis's coil (R, L) and stage (k, c, m) from a CSV recording, for pasting "
                    "into the config. electrical: a current square wave with the stage at rest -> R, L, "
                    "and the amplifier's current response (the amplifier: section, as sweep gives too). "
                    "step: a current step with a validation encoder column x [m] -> k, c, m (alpha from "
                    "the config). sweep: a current chirp, only v and i, the weighed mass given -> R, L, "
                    "alpha, k, c. nonlinear: short chirps at several DC deflections, v and i only -> "
                    "alpha(x) and k(x) as polynomials (the nonlinear: section). The same tests run live "
                    "with: vcmd run CONFIG --identify TEST --axis NAME. See docs/commissioning.md.")
    p.add_argument("config", help="YAML config (its axis gives alpha for step and the starting values)")
    p.add_argument("recording", help="CSV with t and the axis's v, i (and x for step; u if recorded by vcmd)")
    p.add_argument("--axis", help="which axis (needed when the config or recording has several)")
    p.add_argument("--test", required=True, choices=TESTS)
    p.add_argument("--mass-kg", type=float, metavar="M", help="weighed moving mass [kg], needed by sweep")
    p.add_argument("--degree", type=int, default=2, metavar="N",
                   help="nonlinear: the polynomials' degree, 1 to 4 (default 2: a tilt and a fall-off)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.yaml")
    p.set_defaults(func=cmd_identify)


def _axis_name(cfg, rec_axes: list[str], wanted: str | None) -> str:
    if wanted is not None:
        if wanted not in cfg.axes:
            raise VcmdError(f"the config has no axis {wanted!r}; axes: {', '.join(cfg.axes)}")
        return wanted
    if len(cfg.axes) == 1:
        return next(iter(cfg.axes))
    if len(rec_axes) == 1 and rec_axes[0] in cfg.axes:
        return rec_axes[0]
    raise VcmdError(f"the config has axes {', '.join(cfg.axes)}: choose one with --axis")


def _check_mass(test: str, mass_kg: float | None) -> None:
    if test == "sweep" and mass_kg is None:
        raise VcmdError("the sweep test needs the weighed moving mass: give --mass-kg (the impedance fixes "
                        "only alpha^2/m, k/m and c/m)")
    if mass_kg is not None and not (mass_kg > 0 and math.isfinite(mass_kg)):
        raise VcmdError(f"--mass-kg must be a positive number of kilograms, got {mass_kg}")


def _check_degree(degree: int) -> None:
    from ..config import MAX_COEFFICIENTS
    if not 1 <= degree <= MAX_COEFFICIENTS:
        raise VcmdError(f"--degree must be 1 to {MAX_COEFFICIENTS} (the polynomials' room in the estimator), "
                        f"got {degree}")


def _fit(rec, axis, test, axis_cfg, args):
    """The test's fit on a recording, with a bar where it takes a while (nonlinear: a fit per level)."""
    from .. import identify
    from .progress import Progress

    bar = Progress("vcmd identify", unit="levels")
    try:
        result = identify.from_recording(rec, axis, test, axis_cfg, mass_kg=args.mass_kg, degree=args.degree,
                                         progress=bar)
    finally:
        bar.close()
    _carry_amplifier_keys(result, axis_cfg)
    return result


def _carry_amplifier_keys(result, axis_cfg) -> None:
    """The written ``amplifier:`` section is pasted over the config's own, so it also carries the
    config's keys the test does not measure (``supply_v``): without it, a paste would unset the
    supply and with it the "supply lost" check. They are marked as copied in the file."""
    from dataclasses import fields

    if not result.amplifier:
        return
    for f in fields(axis_cfg.amplifier):
        value = getattr(axis_cfg.amplifier, f.name)
        if f.name in result.amplifier or value is None:
            continue
        result.amplifier[f.name] = value
        result.from_config.append(f"amplifier.{f.name}")


def cmd_identify(args) -> int:
    from .. import config as cfgmod
    from .. import recording

    cfg = cfgmod.load(args.config)
    _check_mass(args.test, args.mass_kg)
    _check_degree(args.degree)
    rec = recording.read(args.recording)
    axis = _axis_name(cfg, rec.axes(), args.axis)
    check_writable(args.output, "the result")
    result = _fit(rec, axis if rec.axes() else None, args.test, cfg.axes[axis], args)
    write_result(args.output, result, axis=axis, source=args.recording)
    print(format_result(result, axis))
    print(f"result: {args.output}")
    return EXIT_OK


def run_live(args, cfg) -> int:
    """``vcmd run CONFIG --identify TEST --axis NAME``: excite, record, identify, write."""
    from .. import identify, recording
    from ..job import resolve_scan, run_job
    from .main import format_summary
    from .progress import Progress

    test = args.identify
    if args.scan:
        raise VcmdError("--identify drives the axis itself: it cannot be combined with --scan")
    if args.axis is None and len(cfg.axes) > 1:
        raise VcmdError(f"--identify needs --axis (the config has axes {', '.join(cfg.axes)})")
    axis = _axis_name(cfg, [], args.axis)
    _check_mass(test, args.mass_kg)
    _check_degree(args.degree)
    plan = identify.plan_excitation(test, cfg.axes[axis], cfg.loop.rate_hz)
    duration = plan.duration_s if args.duration is None else args.duration
    if not (duration > 0 and math.isfinite(duration)):
        raise VcmdError(f"--duration must be a positive number of seconds, got {duration}")
    output = args.output or f"identify-{axis}-{test}.yaml"
    check_writable(args.record, "the recording")
    check_writable(output, "the result")
    prepare_kernel()
    # the fit needs the recording, but the user keeps it only by naming it with --record: no file
    # appears unasked in the working directory; otherwise it goes to a temporary file, removed here
    record = args.record or _temporary_csv(f"vcmd-identify-{axis}-{test}-")
    try:
        print(f"vcmd run --identify {test}: axis {axis} open loop, {plan.description}, {duration:.3g} s")
        bar = Progress("vcmd run", unit="s")
        try:
            with signals_interrupt():
                job = run_job(cfg, resolve_scan(cfg, "hold", duration), record=record, progress=bar,
                              virtual=False if args.realtime else None, excitations={axis: plan.current})
        finally:
            bar.close()
        if not args.record:
            job.summary["recording"] = None        # the temporary file is no recording of the user's
        if job.summary["interrupted"]:
            print(format_summary(job.summary))
            return EXIT_INTERRUPTED
        if job.faults:
            print(format_summary(job.summary))
            print("identify: not run, the excitation tripped a fault "
                  + ("(recording kept)" if args.record else "(give --record FILE to keep the recording)"))
            return EXIT_FAULT
        rec = recording.read(record)
        result = _fit(rec, axis, test, cfg.axes[axis], args)
        result.details["excitation"] = plan.description
        write_result(output, result, axis=axis,
                     source=args.record or f"a live run (vcmd run --identify {test}, not recorded)")
        print(format_result(result, axis))
        print((f"recording: {args.record}\n" if args.record else "") + f"result: {output}")
        return EXIT_OK
    finally:
        if not args.record:
            try:
                os.unlink(record)
            except FileNotFoundError:
                pass


def _temporary_csv(prefix: str) -> str:
    """An empty file for a recording that is only read back, in the system's temporary directory."""
    fd, path = tempfile.mkstemp(prefix=prefix, suffix=".csv")
    os.close(fd)
    return path


# -- output -------------------------------------------------------------------------------------

def _plain(obj):
    """Numbers as plain floats (numpy scalars and NaN do not belong in a YAML for humans)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    try:
        value = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    if not math.isfinite(value):
        return None
    return int(value) if isinstance(obj, int) else float(f"{value:.7g}")


def write_result(path: str, result, *, axis: str, source: str) -> None:
    import yaml

    copied = {key.split(" ")[0] for key in result.from_config}
    lines = [f"# vcmd identify --test {result.test}, axis {axis}, from {source}",
             f"# {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
             f"# Paste the section(s) below under axes.{axis} in the config, each in place of the config's own.",
             "# The keys under 'uncertainty' are 1-sigma in the same units; 'fit', 'details' and 'notes'",
             "# say how good the fit was."]
    kept = [key.split(".", 1)[1] for key in sorted(copied) if key.startswith("amplifier.")]
    if kept:
        lines.append(f"# amplifier: also carries the config's {', '.join(kept)} (not measured), so a paste keeps "
                     f"{'them' if len(kept) > 1 else 'it'}.")
    for section in ("coil", "stage", "amplifier", "nonlinear"):
        values = getattr(result, section)
        if not values:
            continue
        lines.append(f"{section}:")
        for key, value in values.items():
            note = "   # from the config, not measured by this test" if f"{section}.{key}" in copied else ""
            if f"{section}.{key}" == "stage.mass_kg" and result.test == "sweep":
                note = "   # weighed (--mass-kg), not measured by this test"
            lines.append(f"  {key}: {_plain(value)!r}{note}")
    extra = {"uncertainty": result.uncertainty, "fit": result.quality, "details": result.details,
             "notes": result.notes}
    text = "\n".join(lines) + "\n" + yaml.safe_dump(_plain(extra), sort_keys=False, default_flow_style=None,
                                                   width=100)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)


def format_result(result, axis: str) -> str:
    out = [f"identify {result.test}, axis {axis}:"]
    copied = {key.split(" ")[0] for key in result.from_config}
    if result.nonlinear:
        sig = result.uncertainty.get("nonlinear", {})
        out.append(f"  nonlinear.reference_excursion_m   {result.nonlinear['reference_excursion_m']:g}")
        for key in ("force_constant_coefficients", "stiffness_coefficients"):
            pairs = ", ".join(f"{c:+.4g} +- {e:.1g}" for c, e in zip(result.nonlinear[key], sig.get(key, [])))
            out.append(f"  nonlinear.{key:24s} [{pairs}]")
        out.append(f"  from {len(result.details['levels'])} DC levels (the range: the first note)")
    for section in ("coil", "stage", "amplifier"):
        values = getattr(result, section) or {}
        sig = result.uncertainty.get(section, {})
        for key, value in values.items():
            if key in sig:
                rel = 100 * sig[key] / abs(value) if value else float("nan")
                out.append(f"  {section}.{key:24s} {value:12.6g} +- {sig[key]:.2g} ({rel:.2g} %)")
            elif section == "amplifier" and f"amplifier.{key}" not in copied:
                fit = result.details.get("current_loop", {}).get("r_squared", float("nan"))
                out.append(f"  {section}.{key:24s} {value:12.6g}    (the current loop's fit, R^2 = {fit:.7f})")
            else:
                out.append(f"  {section}.{key:24s} {value:12.6g}    (not measured: copied)")
    q = result.quality
    if "r_squared" in q:
        out.append(f"  fit: R^2 = {q['r_squared']:.7f}, normalised RMS residual {q.get('nrmse', float('nan')):.3g}")
    else:
        out.append("  fit: " + ", ".join(f"{k} {v:.3g}" for k, v in q.items()))
    out += [f"  note: {n}" for n in result.notes]
    return "\n".join(out)
