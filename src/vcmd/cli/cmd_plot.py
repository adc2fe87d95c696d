"""``vcmd plot``: a recording drawn as the paper's figures, to PNG, PDF or SVG.

This module is imported every time ``vcmd`` builds its parser, so it imports
nothing but argparse at the top: matplotlib is loaded only when a figure is
actually drawn, and its absence is a one-line error, not a broken ``vcmd``.
"""

from __future__ import annotations

import argparse
import sys

DESCRIPTION = """\
Draw a recording as the paper's figures (its figures 4-7, 16-19 and 21-24):

  for each axis, over time:
    position [mm]           the reference r, the true (or encoder) position x and the
                            estimate x-hat, on top of each other;
    estimate error [um]     x-hat - x: how good the sensorless estimate is;
    tracking error [um]     r - x: how well the stage followed the scan;
  for a two-axis recording, beside them:
    XY path [mm]            reference, true and estimate, equal aspect;
    error vectors [um]      the same errors as points in the plane: a round cloud is
                            noise, an ellipse a scale error, a loop a lag.

The titles give rms and max of each error over every enabled row (never over the
decimated points that are drawn) and the accuracy as vcmd run reports it,
100 (1 - max|r - x| / amplitude). Only the enabled part of the run is shown unless
--from/--to say otherwise. A fault (the outputs disabled while the recording goes
on) is a red line; what the stage did afterwards stays visible in grey.

A recording with fewer columns gets the panels it allows: the output of vcmd estimate
(t, x) is a position plot; a bench file with t, v, i, x adds voltage and current.
Needs matplotlib: pip install 'vcmd[plot]'."""

EPILOG = """\
examples:
  vcmd run config/sim-xy.yaml --scan circle:diameter=2mm,frequency=0.15Hz --record circle.csv
  vcmd plot circle.csv -o circle.png                  x and y over time, and the XY path
  vcmd plot circle.csv -o x.pdf --axis x              one axis, as a vector figure
  vcmd plot circle.csv -o end.png --from 5 --to 7.7   a window (seconds, or with units: 500ms)
  vcmd plot circle.csv -o big.png --dpi 200           more pixels (the layout stays the same)
  vcmd estimate config/sim-xy.yaml circle.csv --axis x -o est.csv && vcmd plot est.csv -o est.png
"""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "plot", help="draw a recording as the paper's figures: estimate, reference, errors, XY path",
        description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", metavar="REC.csv",
                   help="a recording from vcmd run --record, or any CSV with t and x, v, i columns")
    p.add_argument("-o", "--output", required=True, metavar="FIG.png",
                   help="the figure to write; the extension picks the format: .png, .pdf or .svg")
    p.add_argument("--axis", metavar="NAME", help="plot only this axis (default: every axis)")
    p.add_argument("--xy", action=argparse.BooleanOptionalAction, default=None,
                   help="add the XY path and error vectors (default: yes for exactly two axes)")
    p.add_argument("--from", dest="t_from", metavar="S",
                   help="start of the window, recording time in s (default: where the run was enabled)")
    p.add_argument("--to", dest="t_to", metavar="S",
                   help="end of the window, recording time in s (default: where it was last enabled, "
                        "or the end of the recording after a fault)")
    p.add_argument("--dpi", type=int, default=100, metavar="N",
                   help="pixels per inch for PNG (default 100: about 1900 x 800 for two axes and XY)")
    p.set_defaults(func=cmd_plot)


def cmd_plot(args) -> int:
    from .. import plot, recording

    t_from, t_to = _seconds(args.t_from, "--from"), _seconds(args.t_to, "--to")
    # the cheap checks first: a typo in -o must not cost the reading of a long recording
    plot.check_output(args.output)
    plot.check_dpi(args.dpi)
    plot.require_matplotlib()
    rec = recording.read(args.recording)
    fig = plot.figure(rec, axis=args.axis, xy=args.xy, t_from=t_from, t_to=t_to, dpi=args.dpi)
    plot.save(fig, args.output)
    if rec.dropped_partial_line:
        print(f"vcmd: note: {args.recording} ended in a partial line (a crash?); it was ignored",
              file=sys.stderr)
    # one line on success, so that a script's log (and the user) sees what was drawn, and where
    print(f"wrote {args.output} ({fig.shows})")
    return 0


def _seconds(text: str | None, name: str) -> float | None:
    """A time from the command line: a bare number is seconds, or one with a unit (500ms, 2min)."""
    from .common import parse_seconds

    return parse_seconds(text, name)
