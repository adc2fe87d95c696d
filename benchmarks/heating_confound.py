"""Why a stiffness error cannot be learned on a slow scan with a heating coil, and what would
separate them (issue 14, docs/estimator.md "The excitation gate"): a batch least-squares fit.

One closed-loop run of sim-xy's 2 mm, 0.15 Hz circle on a stage 2 % stiffer than its model, its
coil heating at 20 K/W (30 s), the simulated amplifier made fast (200 kHz, so the sampled
voltage needs no slew correction and the fit below can integrate it plainly). From the recording
(v, i of axis x only, no encoder), over 5-18 s, the integrated coil equation

    Y(t) = int (v - R0 i) dt = int dR(t) i dt + alpha x(t) + V0 t + c

is fitted with alpha x(t) the model's position from the measured current at k0, its derivative
in k (so the fit's dk is the stiffness error), the stage's free response (the record starts with
it ringing), and a model of R(t): a quadratic in time (the slow warming), and optionally the
heating ripple's shape h(t) = int (i^2 - mean i^2) dt, whose gain beta is the thermal
parameters'. The first row uses the simulator's true R(t) (its thermal model run on the
recorded current): the best a fit of this form can do with R known.

    python benchmarks/heating_confound.py
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
SEG_S = (5.0, 18.0)


class _NoAliases(yaml.SafeDumper):
    def ignore_aliases(self, data):
        return True


def _record(path: Path) -> None:
    from vcmd import config
    from vcmd.job import resolve_scan, run_job

    data = yaml.safe_load((ROOT / "config" / "sim-xy.yaml").read_text())
    plant = data["devices"]["plant"]
    plant["channels"] = {ch: {"stage": {"stiffness_n_per_m": 3688.0 * 1.02}} for ch in ("x", "y")}
    plant["heating"] = {"thermal_resistance_k_per_w": 20.0, "thermal_time_constant_s": 30.0}
    plant["amplifier"]["bandwidth_hz"] = 200000.0
    for axis in data["axes"].values():
        axis["amplifier"]["bandwidth_hz"] = 200000.0
    cfg = config.loads(yaml.dump(data, Dumper=_NoAliases))
    run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 20.0), record=str(path), virtual=True)


def main() -> int:
    from vcmd import recording
    from vcmd.identify.fit import second_order

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rec.csv"
        _record(path)
        rec = recording.read(path)
        v, i, enabled = rec.find("v", "x"), rec.find("i", "x"), rec.find("enabled", "x")
    dt = 1e-4
    r0, alpha, k0, c, m = 9.1, 8.81, 3688.0, 3.91, 6.335
    true_r = np.empty(len(i))                   # the simulator's thermal model on the measured current
    temp = 0.0
    for n in range(len(i)):
        res = r0 * (1.0 + 0.0039 * temp)
        true_r[n] = res
        temp += (i[n] ** 2 * res * 20.0 - temp) * (dt / 30.0)
    on = int(np.argmax(enabled > 0.5))
    v, i, true_r = v[on:], i[on:], true_r[on:]
    n = len(v)
    t = np.arange(n) * dt

    def integ(z):
        return np.concatenate([[0.0], np.cumsum(0.5 * (z[1:] + z[:-1]) * dt)])

    def position(k):
        return alpha / m * second_order(i, dt, k / m, c / m)

    x0 = position(k0)
    dx_dk = (position(k0 * 1.001) - x0) / (k0 * 0.001)
    sigma, wd = -c / (2 * m), math.sqrt(k0 / m - (c / (2 * m)) ** 2)
    free = [alpha * np.exp(sigma * t) * np.cos(wd * t), alpha * np.exp(sigma * t) * np.sin(wd * t)]
    window = int(10.0 / dt)
    mean_i2 = np.convolve(i ** 2, np.ones(window) / window, mode="same")
    h = integ(i ** 2 - mean_i2)
    seg = slice(int(SEG_S[0] / dt), int(SEG_S[1] / dt))
    base = [alpha * dx_dk, np.ones(n), t, *free]

    def fit(target, extra):
        a = np.column_stack(base + extra)[seg]
        theta, *_ = np.linalg.lstsq(a, (target - alpha * x0)[seg], rcond=None)
        return theta

    rows = [("R(t) known (the simulator's)", fit(integ(v - true_r * i), []), None)]
    y0 = integ(v - r0 * i)
    quad = [integ(i), integ(t * i), integ(t * t * i)]
    rows.append(("R(t) a quadratic in time", fit(y0, quad), None))
    theta = fit(y0, quad + [integ(h * i)])
    rows.append(("R(t) a quadratic + beta h(t)", theta, float(theta[-1])))
    print(f"sim-xy circle, stiffness +2 % (dk = {0.02 * k0:.1f} N/m), coil 20 K/W, {SEG_S[0]:g}-{SEG_S[1]:g} s, axis x")
    print("| R model | dk fitted [N/m] | beta [ohm/(A^2 s)] |")
    print("|---|---|---|")
    for name, th, beta in rows:
        print(f"| {name} | {th[0]:.1f} | {'' if beta is None else f'{beta:.3f}'} |")
    print(f"(beta from the thermal model: R0 tc Rth R / tau = {r0 * 0.0039 * 20.0 * r0 / 30.0:.3f} at the cold R)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
