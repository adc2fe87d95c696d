"""Commission config/sim-bench.yaml's simulated bench with vcmd's own tests, as a user would.

config/sim-bench.yaml is a bench a month after commissioning (issue 14): its simulator's TRUE
plant differs from the paper's values in every way a bench does (R, L, alpha, k, c per axis;
alpha(x) and k(x); eddy currents; a coil mode; heating that weakens the magnet; floor and cable
vibration; a cable drag; a payload mounted since). Its axes' model is not written by hand:
it is what this script measures, with the commands of docs/commissioning.md, on that bench as
it was at commissioning (the payload not yet mounted), starting from the datasheet values.

Per axis, each test's result pasted before the next runs:

  1. vcmd run BENCH --identify electrical --axis A       R, L and the amplifier's response
  2. vcmd run BENCH --identify sweep --axis A --mass-kg M   alpha, k, c (the mass weighed)
  3. vcmd run BENCH --identify nonlinear --axis A        alpha(x), k(x)

    python benchmarks/commission_bench.py            # commission, print the commands and the axes
    python benchmarks/commission_bench.py --write    # and write them into config/sim-bench.yaml
    python benchmarks/commission_bench.py --check    # exit 1 if the file's model is not what it measures

It takes about a minute (the nonlinear test's fits are most of it).
"""

from __future__ import annotations

import argparse
import copy
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "config" / "sim-bench.yaml"
BEGIN = "# >>> commissioned: benchmarks/commission_bench.py writes from here"
END = "# <<< commissioned"
#: what a user starts from: the datasheet (the paper's section 4 values)
DATASHEET = {"coil": {"resistance_ohm": 9.1, "inductance_h": 0.0042, "force_constant_n_per_a": 8.81},
             "stage": {"stiffness_n_per_m": 3688.0, "damping_n_s_per_m": 3.91, "mass_kg": 6.335}}
#: the moving mass, weighed on a scale before the payload went on
WEIGHED_KG = 6.335
#: the values are compared to this relative tolerance by --check (the fits' last digits may
#: differ between machines' floating point)
CHECK_REL = 1e-4


class _NoAliases(yaml.SafeDumper):
    def ignore_aliases(self, data):
        return True


def _dump(data) -> str:
    return yaml.dump(data, Dumper=_NoAliases, sort_keys=False, default_flow_style=None, width=120)


def commissioning_copy(bench: dict) -> dict:
    """The bench as it was commissioned: the payload off, the axes at their datasheet values."""
    data = copy.deepcopy(bench)
    for dev in data["devices"].values():
        if dev.get("driver") == "sim":
            dev.pop("payload", None)
    for axis in data["axes"].values():
        axis["coil"] = dict(DATASHEET["coil"])
        axis["stage"] = dict(DATASHEET["stage"])
        axis.pop("amplifier", None)
        axis.pop("nonlinear", None)
    return data


def _run(cmd: list[str], cwd: Path) -> None:
    print("  $ " + " ".join(cmd), flush=True)
    proc = subprocess.run([sys.executable, "-m", "vcmd.cli.main", *cmd[1:]], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"commissioning step failed ({' '.join(cmd)}):\n{proc.stdout}{proc.stderr}")


def commission(bench: dict) -> dict:
    """Each axis's measured model: {axis: {coil, stage, amplifier, nonlinear}}."""
    data = commissioning_copy(bench)
    measured = {}
    with tempfile.TemporaryDirectory(prefix="vcmd-commission-") as tmp:
        work = Path(tmp)
        cfg = work / "bench.yaml"
        for name in data["axes"]:
            axis = data["axes"][name]
            cfg.write_text(_dump(data), encoding="utf-8")
            _run(["vcmd", "run", "bench.yaml", "--identify", "electrical", "--axis", name, "-o", f"{name}-electrical.yaml"], work)
            elec = yaml.safe_load((work / f"{name}-electrical.yaml").read_text())
            axis["coil"].update(resistance_ohm=elec["coil"]["resistance_ohm"], inductance_h=elec["coil"]["inductance_h"])
            axis["amplifier"] = {**elec["amplifier"], "supply_v": 24.0}
            cfg.write_text(_dump(data), encoding="utf-8")
            _run(["vcmd", "run", "bench.yaml", "--identify", "sweep", "--axis", name, "--mass-kg", f"{WEIGHED_KG:g}",
                  "-o", f"{name}-sweep.yaml"], work)
            sweep = yaml.safe_load((work / f"{name}-sweep.yaml").read_text())
            # R and L from the electrical test (its plateaus and edges fix them best), alpha, k, c
            # from the sweep, the mass as weighed
            axis["coil"]["force_constant_n_per_a"] = sweep["coil"]["force_constant_n_per_a"]
            axis["stage"] = dict(sweep["stage"])
            cfg.write_text(_dump(data), encoding="utf-8")
            _run(["vcmd", "run", "bench.yaml", "--identify", "nonlinear", "--axis", name, "-o", f"{name}-nonlinear.yaml"],
                 work)
            axis["nonlinear"] = yaml.safe_load((work / f"{name}-nonlinear.yaml").read_text())["nonlinear"]
            measured[name] = {key: axis[key] for key in ("coil", "stage", "amplifier", "nonlinear")}
    return measured


def axes_text(bench: dict, measured: dict) -> str:
    """The axes block as config/sim-bench.yaml carries it, one flow mapping per section."""
    lines = ["axes:"]
    for name, axis in bench["axes"].items():
        m = measured[name]
        lines.append(f"  {name}:")
        lines.append(f"    coil: {_flow(m['coil'])}      # R, L: electrical; alpha: sweep")
        lines.append(f"    stage: {_flow(m['stage'])}      # k, c: sweep; the mass weighed")
        lines.append(f"    amplifier: {_flow(m['amplifier'])}      # electrical; supply: its rating")
        lines.append(f"    nonlinear: {_flow(m['nonlinear'])}      # nonlinear")
        for key, value in axis.items():
            if key not in ("coil", "stage", "amplifier", "nonlinear"):
                lines.append(f"    {key}: {_flow(value)}")
    return "\n".join(lines) + "\n"


def _flow(value) -> str:
    return yaml.dump(value, Dumper=_NoAliases, default_flow_style=True, width=1000, sort_keys=False).strip()


def _same(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=CHECK_REL, abs_tol=1e-9)
    return a == b


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--write", action="store_true", help="write the measured axes into config/sim-bench.yaml")
    p.add_argument("--check", action="store_true", help="exit 1 if config/sim-bench.yaml's axes differ from them")
    args = p.parse_args(argv)
    text = BENCH.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{BENCH}: no '{BEGIN}' ... '{END}' markers around its axes")
    bench = yaml.safe_load(text)
    t0 = time.monotonic()
    print(f"commissioning {BENCH.relative_to(ROOT)}'s bench (payload off, axes from the datasheet):")
    measured = commission(bench)
    block = axes_text(bench, measured)
    print(f"\n{block}\n({time.monotonic() - t0:.0f} s)")
    if args.check:
        shipped = {name: {k: axis.get(k) for k in ("coil", "stage", "amplifier", "nonlinear")}
                   for name, axis in bench["axes"].items()}
        if not _same(shipped, measured):
            print(f"{BENCH.relative_to(ROOT)}: its axes' model is not what commissioning measures "
                  "(python benchmarks/commission_bench.py --write)")
            return 1
        print(f"{BENCH.relative_to(ROOT)}: its axes' model is what commissioning measures")
    if args.write:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        BENCH.write_text(head + BEGIN + "\n" + block + END + tail, encoding="utf-8")
        print(f"wrote {BENCH.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
