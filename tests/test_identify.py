"""`vcmd identify`: commissioning accuracy on the simulator, and refusal of bad recordings.

The recordings come from the live path itself (run_job with the planned open-loop excitation,
in virtual time), so these tests also cover `vcmd run --identify`. The true plant is the sim
preset, which the example configs carry as their axis values.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from vcmd import config, identify, recording
from vcmd.job import resolve_scan, run_job

from .conftest import CONFIG, run_cli, run_cli_here

XY, DPF = CONFIG / "sim-xy.yaml", CONFIG / "sim-dpf.yaml"


def _record(cfg_path, path, excitation=None, test=None, duration=None):
    cfg = config.load(cfg_path)
    if test is not None:
        plan = identify.plan_excitation(test, cfg.axes["x"], cfg.loop.rate_hz)
        excitation, duration = plan.current, plan.duration_s
    result = run_job(cfg, resolve_scan(cfg, "hold", duration), record=str(path),
                     excitations={"x": excitation} if excitation else None)
    assert result.ok, result.faults
    return recording.read(path)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    base = tmp_path_factory.mktemp("identify")
    out = {}
    for name, cfg_path, test in (("xy-electrical", XY, "electrical"), ("xy-step", XY, "step"),
                                 ("xy-sweep", XY, "sweep"), ("dpf-electrical", DPF, "electrical"),
                                 ("dpf-step", DPF, "step")):
        out[name] = _record(cfg_path, base / f"{name}.csv", test=test)
    return out


def _truth(cfg_path):
    return config.load(cfg_path).axes["x"]


def _err(measured, true):
    return abs(measured / true - 1.0)


@pytest.mark.parametrize("name,cfg_path", [("xy-electrical", XY), ("dpf-electrical", DPF)])
def test_electrical_gives_r_within_1_percent_and_l_within_2(recordings, name, cfg_path):
    ax = _truth(cfg_path)
    res = identify.from_recording(recordings[name], "x", "electrical", ax)
    assert _err(res.coil["resistance_ohm"], ax.coil.resistance_ohm) <= 0.01
    assert _err(res.coil["inductance_h"], ax.coil.inductance_h) <= 0.02
    assert res.coil["force_constant_n_per_a"] == ax.coil.force_constant_n_per_a     # copied, and said so
    assert res.from_config == ["coil.force_constant_n_per_a"]
    for key in ("resistance_ohm", "inductance_h"):
        assert 0 < res.uncertainty["coil"][key] < 0.01 * res.coil[key]
    assert res.quality["r_squared"] > 0.999
    assert res.quality["residual_over_noise"] < 1.5


def test_electrical_does_not_lean_on_a_wrong_stage_config(recordings):
    """On the creeping Table 1 stage the back-EMF is 11 % of the voltage: its shape is fitted,
    so a stage config 30 % off does not move R."""
    ax = _truth(DPF)
    wrong = config.StageConfig(stiffness_n_per_m=ax.stage.stiffness_n_per_m * 1.3,
                               damping_n_s_per_m=ax.stage.damping_n_s_per_m * 0.7, mass_kg=ax.stage.mass_kg * 1.2)
    rec = recordings["dpf-electrical"]
    on = rec.find("enabled", "x") > 0.5
    cols = {n: rec.find(n, "x")[on] for n in ("v", "i", "u")}
    res = identify.electrical(cols["v"], cols["i"], 1e-4, ax.coil, wrong, cols["u"])
    assert _err(res.coil["resistance_ohm"], ax.coil.resistance_ohm) <= 0.01
    assert _err(res.coil["inductance_h"], ax.coil.inductance_h) <= 0.02
    assert "stage_shape_from_back_emf" in res.details


@pytest.mark.parametrize("name,cfg_path", [("xy-step", XY), ("dpf-step", DPF)])
def test_step_gives_k_m_within_2_percent_and_c_within_5(recordings, name, cfg_path):
    ax = _truth(cfg_path)
    res = identify.from_recording(recordings[name], "x", "step", ax)
    st = res.stage
    assert _err(st["stiffness_n_per_m"], ax.stage.stiffness_n_per_m) <= 0.02
    assert _err(st["mass_kg"], ax.stage.mass_kg) <= 0.02
    assert _err(st["damping_n_s_per_m"], ax.stage.damping_n_s_per_m) <= 0.05
    assert set(res.uncertainty["stage"]) == set(st)
    tf = res.details["transfer_function"]                 # the paper's eq. 7 form
    wn, zeta = res.details["natural_frequency_rad_s"], res.details["damping_ratio"]
    assert tf["denominator"] == pytest.approx([1.0, 2 * zeta * wn, wn * wn])
    assert tf["numerator"][0] == pytest.approx(ax.coil.force_constant_n_per_a / st["mass_kg"], rel=1e-9)


def test_step_on_the_lightly_damped_stage_uses_log_decrement(recordings):
    res = identify.from_recording(recordings["xy-step"], "x", "step", _truth(XY))
    ld = res.details["log_decrement"]
    assert ld["peaks"] >= 5
    # the corrected eq. 6 on the biflex stage gives the paper's zeta = 0.0128 to a few percent
    assert ld["damping_ratio"] == pytest.approx(0.0128, rel=0.05)
    assert ld["natural_frequency_rad_s"] == pytest.approx(24.12, rel=0.01)


def test_step_on_the_overdamped_table1_stage_says_log_decrement_is_impossible(recordings):
    res = identify.from_recording(recordings["dpf-step"], "x", "step", _truth(DPF))
    assert res.details["log_decrement"] is None
    assert any("log decrement not applicable" in n and "overdamped" in n for n in res.notes)
    assert res.details["damping_ratio"] == pytest.approx(6.4, rel=0.05)


def test_sweep_with_the_weighed_mass_gives_alpha_k_within_2_percent_and_c_within_5(recordings):
    ax = _truth(XY)
    res = identify.from_recording(recordings["xy-sweep"], "x", "sweep", ax, mass_kg=6.335)
    assert _err(res.coil["force_constant_n_per_a"], ax.coil.force_constant_n_per_a) <= 0.02
    assert _err(res.stage["stiffness_n_per_m"], ax.stage.stiffness_n_per_m) <= 0.02
    assert _err(res.stage["damping_n_s_per_m"], ax.stage.damping_n_s_per_m) <= 0.05
    assert _err(res.coil["resistance_ohm"], ax.coil.resistance_ohm) <= 0.01
    assert _err(res.coil["inductance_h"], ax.coil.inductance_h) <= 0.02
    assert res.stage["mass_kg"] == 6.335
    lo, hi = res.details["band_hz"]
    assert lo < 3.84 < hi


def test_sweep_on_the_table1_stage_refuses_rather_than_answer_wrong(tmp_path):
    """Its large back-EMF disturbs the current loop: the fit looks good (R^2 > 0.9999) but k is
    ~10 % off. The residual against the converters' noise gives it away (docs/commissioning.md)."""
    rec = _record(DPF, tmp_path / "sweep.csv", test="sweep")
    with pytest.raises(identify.RecordingError, match="use the step test"):
        identify.from_recording(rec, "x", "sweep", _truth(DPF), mass_kg=0.0117)


def test_sweep_result_does_not_depend_on_the_configs_stage_guess(recordings):
    """The fit starts from the spectrum, not from the config: a 30 % wrong stage changes nothing."""
    ax = _truth(XY)
    wrong = config.StageConfig(stiffness_n_per_m=ax.stage.stiffness_n_per_m * 1.3,
                               damping_n_s_per_m=ax.stage.damping_n_s_per_m * 3, mass_kg=ax.stage.mass_kg)
    rec = recordings["xy-sweep"]
    on = rec.find("enabled", "x") > 0.5
    cols = {n: rec.find(n, "x")[on] for n in ("v", "i", "u")}
    res = identify.sweep(cols["v"], cols["i"], 1e-4, ax.coil, wrong, 6.335, cols["u"])
    assert _err(res.stage["stiffness_n_per_m"], ax.stage.stiffness_n_per_m) <= 0.02


# -- the command line ---------------------------------------------------------------------------

def _write(rec, path, columns=None, rows=None, transform=None):
    names = columns or rec.columns
    data = rec.data if rows is None else rec.data[rows]
    cols = [data[:, rec.columns.index(n)].copy() for n in names]
    if transform:
        transform(names, cols)
    recording.write_columns(path, names, cols)
    return path


def test_cli_writes_pasteable_sections(recordings, tmp_path):
    rec_path = _write(recordings["dpf-step"], tmp_path / "step.csv")
    out = tmp_path / "stage.yaml"
    proc = run_cli("identify", str(DPF), str(rec_path), "--axis", "x", "--test", "step", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    doc = yaml.safe_load(out.read_text())
    assert set(doc["stage"]) == {"stiffness_n_per_m", "damping_n_s_per_m", "mass_kg"}
    assert set(doc["uncertainty"]["stage"]) == set(doc["stage"])
    assert "r_squared" in doc["fit"]
    # paste it into the config: it loads, with the measured values
    text = DPF.read_text()
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("stage: {stiffness"))
    pasted = "    stage: " + yaml.safe_dump(doc["stage"], default_flow_style=True).strip()
    cfg = config.loads(text.replace(line, pasted))
    assert cfg.axes["x"].stage.stiffness_n_per_m == pytest.approx(630.0, rel=0.02)


def test_a_pasted_amplifier_section_keeps_the_configs_supply(recordings, tmp_path):
    """The electrical test measures the amplifier's response, not its supply: the written section
    carries the config's supply_v, so pasting it in place of the config's own keeps "supply lost"."""
    rec_path = _write(recordings["xy-electrical"], tmp_path / "el.csv")
    out = tmp_path / "el.yaml"
    proc = run_cli("identify", str(XY), str(rec_path), "--axis", "x", "--test", "electrical", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    assert "supply_v" in "".join(ln for ln in text.splitlines()[:8] if ln.startswith("#"))   # the header says so
    doc = yaml.safe_load(text)
    assert doc["amplifier"]["supply_v"] == 24.0
    assert "amplifier.supply_v" in proc.stdout and "copied" in proc.stdout
    cfg = yaml.safe_load(XY.read_text())
    cfg["axes"]["x"]["amplifier"] = doc["amplifier"]           # the paste: the whole section replaced
    pasted = config.loads(yaml.safe_dump(cfg)).axes["x"].amplifier
    assert pasted.supply_v == 24.0
    assert pasted.bandwidth_hz == pytest.approx(2000.0, rel=0.01)


def test_live_identify_from_vcmd_run(tmp_path):
    out, rec = tmp_path / "r.yaml", tmp_path / "r.csv"
    proc = run_cli("run", str(DPF), "--identify", "step", "--axis", "x", "-o", str(out), "--record", str(rec))
    assert proc.returncode == 0, proc.stderr
    assert "current step" in proc.stdout and rec.exists()
    doc = yaml.safe_load(out.read_text())
    assert doc["stage"]["stiffness_n_per_m"] == pytest.approx(630.0, rel=0.02)
    assert "excitation" in doc["details"]


#: sim-xy with the x channel's true plant 1.5-2.6 % off the config in R, L, alpha and k, with
#: eddy currents and a 450 Hz coil mode: a bench before its first commissioning
ROUGH_BENCH = (CONFIG / "sim-xy.yaml").read_text().replace(
    "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n",
    "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n    channels:\n      x:\n"
    "        coil: {resistance_ohm: 9.23, inductance_h: 0.00431, force_constant_n_per_a: 8.69}\n"
    "        stage: {stiffness_n_per_m: 3742.0, damping_n_s_per_m: 4.4, mass_kg: 6.335}\n"
    "        eddy: {inductance_h: 0.002, resistance_ohm: 40.0}\n"
    "        parasitic: {mass_kg: 0.3, frequency_hz: 450.0, damping_ratio: 0.03}\n")


def test_commissioning_a_bench_that_is_not_its_config_runs_through(tmp_path):
    """The first commissioning of a bench (ROUGH_BENCH): the config is what it is before anything
    was measured. Open loop the model check and the force-step detector are held, since the
    model's errors driven hard look like faults: the square wave's edges measured as a 5.7 N
    step and tripped "external force implausible" before the detector was held. R comes out of
    the true plant, not of the config (0.76 % high: the coil model has no eddy branch; L reads
    the two inductances together, 6.07 mH)."""
    assert "inductance_h: 0.00431" in ROUGH_BENCH
    (tmp_path / "bench.yaml").write_text(ROUGH_BENCH)
    out = tmp_path / "elec.yaml"
    proc = run_cli("run", str(tmp_path / "bench.yaml"), "--identify", "electrical", "--axis", "x", "-o", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = yaml.safe_load(out.read_text())
    assert doc["coil"]["resistance_ohm"] == pytest.approx(9.23, rel=0.01)


def test_a_sweep_on_a_coil_with_eddy_currents_does_not_trip_the_amplifier_check():
    """The sweep's chirp on ROUGH_BENCH: the current loop into a coil with an eddy branch is not
    the second-order response the config (or the electrical fit) describes, and near the
    current's zero crossings it was 2-3 mA off the model at 0.59 s, over the check's 2 mA floor
    plus 5 % of the current's value there: "current off its command". The share is now of the
    current's recent peak (vcmd.kernel.tick._check_amplifier)."""
    cfg = config.loads(ROUGH_BENCH)
    plan = identify.plan_excitation("sweep", cfg.axes["x"], cfg.loop.rate_hz)
    result = run_job(cfg, resolve_scan(cfg, "hold", 1.5), excitations={"x": plan.current})
    assert result.faults == [], str(result.faults[0])


def test_live_identify_writes_no_recording_unless_asked(tmp_path, monkeypatch):
    """Without --record the fit's recording is a temporary file, removed: only the result is left."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))                  # where the temporary recording goes
    proc = run_cli("run", str(DPF), "--identify", "step", "--axis", "x", "-o", "r.yaml", cwd=work)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in work.iterdir()) == ["r.yaml"]
    assert list(tmp.iterdir()) == []
    assert "recording:" not in proc.stdout and "result: r.yaml" in proc.stdout
    doc = yaml.safe_load((work / "r.yaml").read_text())
    assert doc["stage"]["stiffness_n_per_m"] == pytest.approx(630.0, rel=0.02)


def _one_line_error(proc, words):
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr
    return lines[0]


def _identify(tmp_path, rec_path, test, *extra):
    return run_cli_here("identify", str(XY), str(rec_path), "--axis", "x", "--test", test,
                   "-o", str(tmp_path / "out.yaml"), *extra)


def test_wrong_columns_is_one_line(recordings, tmp_path):
    rec = recordings["xy-electrical"]
    path = _write(rec, tmp_path / "nov.csv", columns=[c for c in rec.columns if c != "x.v_V"])
    _one_line_error(_identify(tmp_path, path, "electrical"), "no column 'v'")
    path = _write(rec, tmp_path / "nox.csv", columns=[c for c in rec.columns if c != "x.x_m"])
    _one_line_error(_identify(tmp_path, path, "step"), "no column 'x'")


def test_gap_in_time_is_one_line(recordings, tmp_path):
    rec = recordings["xy-electrical"]
    keep = np.ones(len(rec.data), bool)
    keep[3000:3010] = False
    _one_line_error(_identify(tmp_path, _write(rec, tmp_path / "gap.csv", rows=keep), "electrical"),
                    "gap in time")


def test_clipped_converter_is_one_line(recordings, tmp_path):
    rec = recordings["xy-electrical"]

    def clip(names, cols):
        k = names.index("x.v_V")
        cols[k] = np.minimum(cols[k], 0.8 * cols[k].max())
    path = _write(rec, tmp_path / "clip.csv", transform=clip)
    _one_line_error(_identify(tmp_path, path, "electrical"), "clipped")


def test_too_little_excitation_is_one_line_for_each_test(tmp_path):
    tiny = _record(XY, tmp_path / "tiny.csv",
                   excitation=lambda t: 5e-4 if (t * 40.0) % 1.0 < 0.5 else -5e-4, duration=0.3)
    _one_line_error(_identify(tmp_path, tiny.path, "electrical"), "too little excitation for the electrical test")
    _one_line_error(_identify(tmp_path, tiny.path, "step"), "no current step found")
    # a chirp far above the 3.84 Hz resonance: the impedance cannot give k and c
    high = _record(XY, tmp_path / "high.csv", duration=3.0,
                   excitation=lambda t: 0.05 * math.sin(2 * math.pi * (15.0 * t + 4.0 * t * t)))
    line = _one_line_error(_identify(tmp_path, high.path, "sweep", "--mass-kg", "6.335"),
                           "too little excitation for the sweep test")
    assert "Hz" in line


def test_sweep_without_mass_is_one_line(recordings, tmp_path):
    path = _write(recordings["xy-electrical"], tmp_path / "e.csv")
    _one_line_error(_identify(tmp_path, path, "sweep"), "--mass-kg")


def test_sweep_refuses_a_recording_that_is_not_a_sweep(tmp_path):
    """A closed-loop hold fitted as a sweep gave R = 0.23 ohm with tiny uncertainties: refused."""
    from .conftest import run_cli

    rec = tmp_path / "hold.csv"
    assert run_cli("run", "config/sim-xy.yaml", "--duration", "0.3", "--record", str(rec)).returncode == 0
    proc = run_cli_here("identify", "config/sim-xy.yaml", str(rec), "--axis", "x", "--test", "sweep",
                        "--mass-kg", "6.335", "-o", str(tmp_path / "o.yaml"))
    assert proc.returncode == 1 and "not a current chirp" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_the_clis_list_of_tests_is_the_excitation_planners():
    """The CLI keeps its own copy of the test names (it does not import numpy at start-up): the
    two lists must not drift apart."""
    from vcmd.cli.cmd_identify import TESTS as cli_tests
    from vcmd.identify.excitation import TESTS as planned

    assert tuple(cli_tests) == tuple(planned)
