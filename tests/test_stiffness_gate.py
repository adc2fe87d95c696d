"""track_stiffness's excitation gate: dk learns on a scan near the resonance, and holds on a
slow one, where a heating coil's R ripple has the stiffness's signature."""

from __future__ import annotations

import pytest
import yaml

from vcmd import config
from vcmd.job import resolve_scan, run_job

from .conftest import SMALL_XY

LISSAJOUS = "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"
CIRCLE = "circle:diameter=2mm,frequency=0.15Hz"
#: dk learning from the start, as track_stiffness did until stop 29
FROM_THE_START_KEYS = {"track_stiffness": True, "stiffness_evidence_sigma2": 0.0}
BOUND_ON_EVIDENCE_M = 5e-6
#: the 10 % payload's estimate RMS over 6 s on the Lissajous (20.6 um: dk converging)
PAYLOAD_RMS_M = 30e-6
#: the warm coil's estimate RMS over 6 s on the Lissajous, worse axis (27.8 um; 38.0 before stop 30)
WARM_START_RMS_M = 33e-6


def _bench(estimator: dict, stiffness: float | None = None, heating: bool = False) -> config.Config:
    data = yaml.safe_load(SMALL_XY)
    plant = data["devices"]["plant"]
    if stiffness is not None:
        plant["channels"] = {ch: {"stage": {"stiffness_n_per_m": 3688.0 * stiffness}} for ch in ("x", "y")}
    if heating:
        plant["heating"] = {"thermal_resistance_k_per_w": 20.0, "thermal_time_constant_s": 30.0}
    for axis in data["axes"].values():
        axis["estimator"] = {"kind": "kalman", **estimator}
    return config.loads(yaml.safe_dump(data))


def _run(cfg, scan: str, seconds: float):
    result = run_job(cfg, resolve_scan(cfg, scan, seconds), virtual=True)
    worst = max(a["estimate_error_rms_m"] for a in result.summary["axes"].values())
    return result, worst


@pytest.mark.parametrize("estimator, bound_m", [({"track_stiffness": True}, BOUND_ON_EVIDENCE_M),
                                                 (FROM_THE_START_KEYS, 1e-6)], ids=["on-evidence", "from-start"])
def test_near_the_resonance_dk_learns_a_stiffness_2_percent_low(estimator, bound_m):
    """The 5/4 Hz Lissajous on a stage 2 % softer than its model: without track_stiffness the
    estimate runs off and "external force implausible" latches (71 um, at 9.3 s over 20 s).
    With dk learning from the start, within 1 um over these 6 s (0.30 um RMS over 20 s). dk
    starting on evidence (the default since stop 29) waits for the error to show, some 0.1 s
    after the scan gets brisk: 2.33 um RMS over 20 s (benchmarks/README.md, stop 29)."""
    result, worst = _run(_bench(estimator, stiffness=0.98), LISSAJOUS, 6.0)
    assert result.faults == [], str(result.faults[0])
    assert worst < bound_m


def test_on_the_slow_circle_the_gate_holds_dk_against_a_heating_coil():
    """A 20 K/W coil on the 0.15 Hz circle: its R ripple at 0.3 Hz reads as a 25 % stiffness
    error; ungated, dk took it (25 um, then "stage not moving" at 2.2 s). Gated, dk holds and
    the estimate is as without track_stiffness (0.55 um over 20 s)."""
    gated, worst = _run(_bench({"track_stiffness": True}, heating=True), CIRCLE, 6.0)
    assert gated.faults == [], str(gated.faults[0])
    plain, plain_worst = _run(_bench({"track_stiffness": False}, heating=True), CIRCLE, 6.0)
    assert worst == pytest.approx(plain_worst, rel=1e-6)      # (dk = 0: x = s + V dR + W 0)
    ungated, ungated_worst = _run(_bench({"track_stiffness": True, "stiffness_min_frequency_ratio": 0.0},
                                         heating=True), CIRCLE, 6.0)
    assert ungated.faults or ungated_worst > 5 * worst      # what the gate is for


@pytest.mark.parametrize("track_stiffness,bound_m", [(False, 40e-6), (True, 50e-6)])
def test_a_warm_coil_on_a_brisk_scan_is_not_taken_for_force_steps(track_stiffness, bound_m):
    """A coil 3 % warmer than at commissioning, on the 5/4 Hz Lissajous: while dR catches up
    its error left innovations the force-step detector took for six steps adding to 1.26 N,
    folded in for good (317 um RMS over 20 s, no fault). The detector now raises no alarm while
    dR moves faster than 0.4 % of R per second: 14.6 um RMS over 20 s with dk held (the default until stop 29).
    With track_stiffness on, dk takes up part of dR's error while dR converges (y, at 4 Hz next
    to the resonance, where R shows least): 28 um RMS over 20 s, 41.9 um at worst over these 6 s,
    still no fault (benchmarks/README.md)."""
    data = yaml.safe_load(SMALL_XY)
    data["devices"]["plant"]["channels"] = {ch: {"coil": {"resistance_ohm": 9.1 * 1.03}} for ch in ("x", "y")}
    for axis in data["axes"].values():
        axis["estimator"] = {**axis["estimator"], "track_stiffness": track_stiffness}
    cfg = config.loads(yaml.safe_dump(data))
    result, worst = _run(cfg, LISSAJOUS, 6.0)
    assert result.faults == [], str(result.faults[0])
    assert worst < bound_m


FROM_THE_START = FROM_THE_START_KEYS
HELD = {"track_stiffness": False}


@pytest.mark.parametrize("estimator, at_s, hole", [(HELD, 0.8, False), (HELD, 1.2, False),
                                                   ({"track_stiffness": True}, 0.8, False),
                                                   ({"track_stiffness": True}, 1.2, False),
                                                   (FROM_THE_START, 0.8, False), (FROM_THE_START, 1.2, True)],
                         ids=["held-0.8", "held-1.2", "tracked-0.8", "tracked-1.2", "from-start-0.8", "from-start-1.2"])
def test_a_cable_pull_early_in_a_brisk_scan(estimator, at_s, hole):
    """A 0.2 N pull on x early in the 5/4 Hz Lissajous, held 1 s. With dk held the
    force-step detector finds it: 2.5 / 3.3 um RMS over the 3 s at 0.8 / 1.2 s (its edges'
    transients). With dk learning from the start (stiffness_evidence_sigma2 0, track_stiffness
    until stop 29) the 1.2 s pull is the hole: dk starts to learn as the pull begins and takes up
    part of its transient, the CUSUM's alarm comes past the detector's 512 kept innovations, where
    a step is taken for a bias older than its history, and the pull is never found (42 um RMS).
    Since stop 29 dk starts only on evidence of a stiffness error, which a stage that is its
    model never shows: the pull is found as with dk held (the same 3.3 um), and dk tracked is the
    default where the amplifier is modelled."""
    data = yaml.safe_load(SMALL_XY)
    data["devices"]["plant"]["faults"] = [{"kind": "disturbance", "channel": "x", "at_s": at_s,
                                           "duration_s": 1.0, "force_n": 0.2}]
    for axis in data["axes"].values():
        axis["estimator"] = {**axis["estimator"], **estimator}
    result, _ = _run(config.loads(yaml.safe_dump(data)), LISSAJOUS, 3.0)
    assert result.faults == [], str(result.faults[0])
    rms = result.summary["axes"]["x"]["estimate_error_rms_m"]
    if hole:
        assert rms > 15e-6, rms
    else:
        assert rms < 5e-6, rms


def test_on_a_stage_that_is_its_model_dk_never_starts():
    """The test suite's sim-xy is its own model: on the 5/4 Hz Lissajous the evidence for a
    stiffness error stays under 4 sigma^2 (the start needs 50), dk never learns, and the estimate
    is dk held's (benchmarks/recording_hash.py: the same recordings to the bit; the summary's
    RMS is summed in chunks as the writer wakes, so it is compared to 1e-12). That is why a cable
    pull can no longer meet dk's first learning there (test_a_cable_pull_early_in_a_brisk_scan)."""
    held, held_worst = _run(_bench({"track_stiffness": False}), LISSAJOUS, 3.0)
    tracked, tracked_worst = _run(_bench({"track_stiffness": True}), LISSAJOUS, 3.0)
    assert held.faults == [] and tracked.faults == []
    for axis in ("x", "y"):
        assert (tracked.summary["axes"][axis]["estimate_error_rms_m"]
                == pytest.approx(held.summary["axes"][axis]["estimate_error_rms_m"], rel=1e-12)), axis


def _payload(scale: float) -> config.Config:
    data = yaml.safe_load(SMALL_XY)
    data["devices"]["plant"]["channels"] = {ch: {"stage": {"mass_kg": 6.335 * scale}} for ch in ("x", "y")}
    for axis in data["axes"].values():
        axis["estimator"] = {**axis["estimator"], "track_stiffness": True}
    return config.loads(yaml.safe_dump(data))


def test_a_ten_percent_payload_is_taken_up_on_a_brisk_scan():
    """10 % more mass than the model on the 5/4 Hz Lissajous is 400-625 N/m of apparent stiffness
    at 4-5 Hz (-w^2 dm), past stiffness_bound's 369 N/m. Until stop 30 dk sat on that bound and
    the job latched "model inconsistent" at 1.6 s (39 um RMS). payload_bound (15 % of the
    moving mass) lets dk below it by w^2 dm: no fault, and dk converges (sim-xy over 20 s:
    10.95 um RMS, benchmarks/README.md, stop 30)."""
    result, worst = _run(_payload(1.1), LISSAJOUS, 6.0)
    assert result.faults == [], [str(f) for f in result.faults]
    assert worst < PAYLOAD_RMS_M, worst


def test_a_payload_past_both_bounds_is_a_fault_not_a_silent_error():
    """40 % more mass is -2500 N/m at 5 Hz, past the 369 N/m bound and the 15 % payload's 937:
    "model inconsistent" (here the model check's, at 0.85 s, before dk has sat on its bound)."""
    result, _ = _run(_payload(1.4), LISSAJOUS, 3.0)
    assert result.faults, "a stage 40 % heavier than its model went unreported"
    first = result.faults[0]
    assert first.cause == "model inconsistent" and first.t_s < 2.5, str(first)


def test_a_stage_stiffer_than_the_bound_is_a_fault_named_so():
    """15 % stiffer is +553 N/m, past the 369 N/m bound (payload_bound widens only the other
    side): dk on its bound for 0.3 s is "model inconsistent", named as such (docs/faults.md)."""
    result, _ = _run(_bench({"track_stiffness": True}, stiffness=1.15), LISSAJOUS, 3.0)
    assert result.faults, "a stage 15 % stiffer than its model went unreported"
    first = result.faults[0]
    assert first.cause == "model inconsistent" and "stiffness_bound" in first.detail, str(first)
    assert "+369 N/m" in first.detail, str(first)
    assert first.t_s < 2.5, str(first)


def test_a_warm_coil_at_a_brisk_start_is_not_taken_for_force_steps():
    """A coil 3 % warm on the 5/4 Hz Lissajous: as the scan's current starts, dR still knows
    nothing, and a force step and the R error fit the first innovations alike (44.4 against
    44.3 sigma^2). The detector took them for 116 and 169 mN steps, and dk chased what they left:
    38.0 um RMS on the worse axis over 6 s (34.1 over 20 s in bench_realistic.py). A step dated
    while dR knows nothing is judged again at its fold, over all its innovations, and dropped if
    a change of R fits them about as well: 27.8 um (15.6 over 20 s). A pull at the scan's first
    tick is still found (benchmarks/pull_onsets.py: 0 of 33 missed)."""
    data = yaml.safe_load(SMALL_XY)
    data["devices"]["plant"]["channels"] = {ch: {"coil": {"resistance_ohm": 9.1 * 1.03}} for ch in ("x", "y")}
    result, worst = _run(config.loads(yaml.safe_dump(data)), LISSAJOUS, 6.0)
    assert result.faults == [], [str(f) for f in result.faults]
    assert worst < WARM_START_RMS_M, worst
