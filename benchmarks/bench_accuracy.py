"""Estimator accuracy: the paper's eq. 3 (`backemf`) against vcmd's observer (`kalman`).

The truth comes from an integration that shares nothing with the estimators:
scipy's solve_ivp (DOP853, rtol 1e-11) on the paper's eqs. 1-2, the coil
driven by a smooth voltage as in the paper's Simulink model
(vcmd.validation). The samples then pass a converter model (16-bit
quantisation, 1 LSB of noise, offsets) where the case asks for one. Each
recording starts with a quiet lead-in (no drive), as the live loop does
while an axis is still disabled, so the offsets can be zeroed; errors are
scored from 0.5 s after the drive starts.

Cases (issue 3):
  (a) paper Table 2: Table 1 stage, ideal converters, 5.5 mm, 0.1/1/5/10 Hz
  (b) 16-bit converters with noise and offsets, estimator's R 2 % off, 2.5 mm, 0.5/1/5 Hz, 20 s
  (c) the coil heating 8 % during a 20 s run, estimator told the cold R
  (d) the lightly damped biflex stage, R 2 % off, 1 mm at 1 Hz (below its 3.84 Hz resonance) and 5 Hz (above)

    python benchmarks/bench_accuracy.py            # all cases, about a minute
    python benchmarks/bench_accuracy.py --quick    # shorter runs
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from vcmd.config import CoilConfig, EstimatorConfig, StageConfig
from vcmd.error_stats import rms_max
from vcmd.estimators import BackEmfEstimator, KalmanEstimator
from vcmd.validation import voltage_driven_recording

RATE = 10_000.0
DT = 1.0 / RATE
LEAD_S = 0.25          # quiet lead-in for offset zeroing
SKIP_S = 0.5           # scored from this long after the drive starts

COIL = CoilConfig(resistance_ohm=9.1, inductance_h=0.0042, force_constant_n_per_a=8.81)
DPF = StageConfig(stiffness_n_per_m=630.0, damping_n_s_per_m=34.5, mass_kg=0.0117)
BIFLEX = StageConfig(stiffness_n_per_m=3688.0, damping_n_s_per_m=3.91, mass_kg=6.335)


@dataclass(frozen=True)
class Converters:
    bits: int = 0
    voltage_range_v: float = 25.0
    current_range_a: float = 2.5
    voltage_noise_v: float = 0.0
    current_noise_a: float = 0.0
    voltage_offset_v: float = 0.0
    current_offset_a: float = 0.0

    def apply(self, v: np.ndarray, i: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(seed)
        v = v + self.voltage_offset_v + self.voltage_noise_v * rng.standard_normal(len(v))
        i = i + self.current_offset_a + self.current_noise_a * rng.standard_normal(len(i))
        if self.bits:
            lv = 2 * self.voltage_range_v / 2 ** self.bits
            li = 2 * self.current_range_a / 2 ** self.bits
            v = np.round(v / lv) * lv
            i = np.round(i / li) * li
        return v, i

    def noise(self) -> tuple[float, float]:
        """1-sigma noise including quantisation, as a driver's sense_spec() reports it."""
        if not self.bits:
            return self.voltage_noise_v, self.current_noise_a
        lv = 2 * self.voltage_range_v / 2 ** self.bits
        li = 2 * self.current_range_a / 2 ** self.bits
        return math.hypot(self.voltage_noise_v, lv / math.sqrt(12)), math.hypot(self.current_noise_a, li / math.sqrt(12))


IDEAL = Converters()
REAL16 = Converters(bits=16, voltage_noise_v=0.00076, current_noise_a=0.000076,
                    voltage_offset_v=0.002, current_offset_a=0.00005)


def voltage_for_amplitude(coil: CoilConfig, stage: StageConfig, x_amp: float, f: float) -> float:
    """Drive amplitude for a steady-state position amplitude ``x_amp`` at ``f`` (eqs. 1-2)."""
    s = 2j * math.pi * f
    a = coil.force_constant_n_per_a
    g = a / ((coil.inductance_h * s + coil.resistance_ohm) * (stage.mass_kg * s * s + stage.damping_n_s_per_m * s
                                                               + stage.stiffness_n_per_m) + a * a * s)
    return x_amp / abs(g)


def run_case(stage, f, x_amp, duration, conv, r_scale, heat=0.0, seed=1):
    """Return {kind: (rms, max)} of estimate error after SKIP_S, in metres."""
    true_coil = replace(COIL, resistance_ohm=COIL.resistance_ohm * r_scale)
    vamp = voltage_for_amplitude(true_coil, stage, x_amp, f)
    r_true = true_coil.resistance_ohm
    resistance = (lambda t: r_true * (1.0 + heat * max(0.0, t - LEAD_S) / duration)) if heat else None
    ref = voltage_driven_recording(true_coil, stage, rate_hz=RATE, duration_s=LEAD_S + duration,
                                   amplitude_v=vamp, frequency_hz=f, delay_s=LEAD_S, resistance=resistance)
    v, i = conv.apply(ref.v, ref.i, seed)
    vn, i_n = conv.noise()
    lead = int(LEAD_S * RATE)
    v_off, i_off = float(np.mean(v[:lead])), float(np.mean(i[:lead]))
    out = {}
    for kind in ("backemf", "kalman"):
        if kind == "kalman":
            est = KalmanEstimator(COIL, stage, EstimatorConfig(), DT, vn, i_n)
        else:
            est = BackEmfEstimator(COIL, DT)
        # as the live loop: run from the first sample, zero offsets and restart at enable
        xs = np.empty(len(v))
        vl, il = v.tolist(), i.tolist()
        for n in range(len(vl)):
            if n == lead:
                est.set_offsets(v_off, i_off)
                est.reset(vl[n - 1], il[n - 1], x0=0.0)
            xs[n] = est.update(vl[n], il[n])
        scored = slice(lead + int(SKIP_S * RATE), None)
        err = xs[scored] - ref.x[scored]
        out[kind] = rms_max(err)                     # as vcmd run and vcmd plot report it
    return out


CASES = [
    # label, stage, f, amplitude, duration, converters, R scale, heating, bound (rms, max) for kalman
    ("(a) Table 2, ideal", DPF, 0.1, 5.5e-3, 10.0, IDEAL, 1.0, 0.0, (None, 0.014e-6)),
    ("(a) Table 2, ideal", DPF, 1.0, 5.5e-3, 5.0, IDEAL, 1.0, 0.0, (None, 0.016e-6)),
    ("(a) Table 2, ideal", DPF, 5.0, 5.5e-3, 5.0, IDEAL, 1.0, 0.0, (None, 0.04e-6)),
    ("(a) Table 2, ideal", DPF, 10.0, 5.5e-3, 5.0, IDEAL, 1.0, 0.0, (None, 0.06e-6)),
    ("(b) 16-bit, R 2 % off", DPF, 0.5, 2.5e-3, 20.0, REAL16, 1.02, 0.0, (1.0e-6, 5e-6)),
    ("(b) 16-bit, R 2 % off", DPF, 1.0, 2.5e-3, 20.0, REAL16, 1.02, 0.0, (1.0e-6, 5e-6)),
    ("(b) 16-bit, R 2 % off", DPF, 5.0, 2.5e-3, 20.0, REAL16, 1.02, 0.0, (2.0e-6, 5e-6)),
    ("(c) coil heats 8 %", DPF, 1.0, 2.5e-3, 20.0, REAL16, 1.0, 0.08, (2.0e-6, None)),
    ("(d) biflex, R 2 % off", BIFLEX, 1.0, 1.0e-3, 20.0, REAL16, 1.02, 0.0, (2.0e-6, None)),
    ("(d) biflex, R 2 % off", BIFLEX, 5.0, 1.0e-3, 20.0, REAL16, 1.02, 0.0, (2.0e-6, None)),
]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="shorter runs (at most 5 s each)")
    args = p.parse_args(argv)
    print(f"{'case':24s} {'f [Hz]':>6s} {'amp':>6s} | {'backemf rms':>11s} {'max':>9s} | "
          f"{'kalman rms':>10s} {'max':>9s} | {'bound rms':>9s} {'max':>8s} | ok")
    print(f"{'':24s} {'':>6s} {'[mm]':>6s} | {'[um]':>11s} {'[um]':>9s} | {'[um]':>10s} {'[um]':>9s} | "
          f"{'[um]':>9s} {'[um]':>8s} |")
    all_ok = True
    t0 = time.perf_counter()
    for label, stage, f, amp, duration, conv, r_scale, heat, bound in CASES:
        if args.quick:
            duration = min(duration, 5.0)
        res = run_case(stage, f, amp, duration, conv, r_scale, heat)
        (brms, bmax), (krms, kmax) = res["backemf"], res["kalman"]
        ok = (bound[0] is None or krms <= bound[0]) and (bound[1] is None or kmax <= bound[1])
        all_ok &= ok
        fmt = lambda b: "-" if b is None else f"{b * 1e6:.3g}"  # noqa: E731
        print(f"{label:24s} {f:6g} {amp * 1e3:6g} | {brms * 1e6:11.4g} {bmax * 1e6:9.4g} | "
              f"{krms * 1e6:10.4g} {kmax * 1e6:9.4g} | {fmt(bound[0]):>9s} {fmt(bound[1]):>8s} | "
              f"{'yes' if ok else 'NO'}")
    print(f"\n{'all within bounds' if all_ok else 'SOME CASES OUT OF BOUNDS'}; "
          f"{time.perf_counter() - t0:.0f} s; rate {RATE:g} Hz; scored from {SKIP_S} s after the drive starts")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
