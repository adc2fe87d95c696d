"""The controller's command API (docs/architecture.md): what the daemon's commands call.

Everything runs in virtual time on the simulator: ticks are called, nothing sleeps. The last
tests are layout guards over the source, as tests/test_layout.py is: nothing outside
controller.py assigns an Axis field, no module spells a fault cause in its own words, and
the row layout and the error statistics are each defined once.
"""

from __future__ import annotations

import ast
import json
import math

import numpy as np
import pytest

from vcmd import config
from vcmd.errors import Refused
from vcmd.error_stats import ErrorStats, accuracy_percent, rms_max
from vcmd.motion import move_shape, stop_duration
from vcmd.supervisor import FaultCause
from vcmd.telemetry import AxisStats
from vcmd.trajectory import AxisTrajectory

from .conftest import CONFIG, ROOT
from .test_run import open_controller

SRC = ROOT / "src" / "vcmd"
HAL = ROOT / "hal"
ACC = 0.05          # m/s^2, the daemon's default move acceleration


def enabled_controller():
    cfg = config.load(CONFIG / "sim-xy.yaml")
    ctl, devices = open_controller(cfg)
    for _ in range(ctl.settle_ticks + 1):
        ctl.tick()
    ctl.enable()
    return ctl


def run(ctl, ticks: int) -> None:
    for _ in range(ticks):
        ctl.tick()


def start_move(ctl, axis: str, to_m: float, v: float = 0.005, acc: float = ACC) -> None:
    r0 = ctl.reference(axis)[0]
    ctl.set_trajectory(axis, AxisTrajectory(move_shape(r0, to_m, v, acc), ctl.t, r0, 1e-9))


# -- hold ------------------------------------------------------------------------------------
def test_hold_mid_move_is_bumpless_in_position():
    """The next tick's reference is the one it would have had; the PID goes on untouched."""
    ctl = enabled_controller()
    start_move(ctl, "x", 0.002)
    run(ctl, 500)                                   # accelerating
    ax = ctl.by_name["x"]
    would_be = ctl.reference("x")[0]
    pid_state = dict(vars(ax.pid))
    held = ctl.hold("x")
    assert held == would_be
    assert dict(vars(ax.pid)) == pid_state          # the integrator carries on
    ctl.tick()
    assert ax.r == would_be
    run(ctl, 2000)
    assert ax.r == would_be                         # and stays there
    assert ctl.reference("x") == (would_be, 0.0, 0.0)
    assert not ctl.faults


def test_hold_at_rest_keeps_the_stage_where_it_is():
    ctl = enabled_controller()
    start_move(ctl, "y", -0.001)
    run(ctl, 5000)                                  # the move is over: y rests at -1 mm
    ax = ctl.by_name["y"]
    r = ctl.reference("y")
    assert r == (-0.001, 0.0, 0.0)
    ctl.hold("y")
    run(ctl, 3000)
    assert ax.r == -0.001
    assert abs(ax.xhat - -0.001) < 20e-6
    assert not ctl.faults


def test_hold_open_loop_ends_the_excitation_at_the_estimate():
    ctl = enabled_controller()
    ctl.set_excitation("x", lambda t: 0.05)
    run(ctl, 200)
    assert ctl.open_loop("x")
    ax = ctl.by_name["x"]
    at = ax.xhat
    assert ctl.hold("x") == at
    assert not ctl.open_loop("x")
    assert ax.mc_limit == ax.mc_armed               # the model check is armed again
    ctl.tick()
    assert ax.r == at


# -- stop ------------------------------------------------------------------------------------
def test_stop_decelerates_within_the_limit_and_comes_to_rest():
    ctl = enabled_controller()
    start_move(ctl, "x", 0.004)
    run(ctl, 1500)                                  # cruising at 5 mm/s
    r0, v0, _ = ctl.reference("x")
    assert v0 == pytest.approx(0.005)
    span = ctl.stop("x", ACC)
    assert span == pytest.approx(stop_duration(v0, ACC))
    ax = ctl.by_name["x"]
    n_stop = int(math.ceil(span / ctl.dt))
    rs, vs = [], []
    for _ in range(n_stop + 1000):
        r, rd, rdd = ctl.reference("x")
        assert abs(rdd) <= ACC * (1 + 1e-9)        # never harder than asked
        assert rd >= -1e-12                         # decelerates, never reverses
        rs.append(r)
        vs.append(rd)
        ctl.tick()
    assert rs[0] == r0                              # continuous in position at the stop
    assert np.all(np.diff(rs) >= -1e-15)
    assert vs[-1] == 0.0 and rs[-1] == pytest.approx(r0 + 0.5 * v0 * span, abs=1e-12)
    assert ax.r == rs[-1]
    # a numeric check of the same: second differences of the reference stay within the limit
    acc = np.diff(rs[2:], 2) / ctl.dt ** 2
    assert np.max(np.abs(acc)) <= ACC * 1.01
    assert not ctl.faults and ax.enabled


def test_stop_of_an_open_loop_or_disabled_axis():
    ctl = enabled_controller()
    ctl.set_excitation("y", lambda t: 0.05)
    ctl.tick()
    assert ctl.stop("y", ACC) == 0.0
    assert not ctl.open_loop("y")
    ctl.disable(["x"])
    assert ctl.stop("x", ACC) == 0.0


# -- set_trajectory, blend_to, reference -----------------------------------------------------
def test_set_trajectory_refused_where_it_would_be_dropped():
    ctl = enabled_controller()
    traj = AxisTrajectory(lambda t: (0.0, 0.0, 0.0), ctl.t, 0.0, 1e-9)
    ctl.set_excitation("x", lambda t: 0.0)
    with pytest.raises(Refused, match="open loop"):
        ctl.set_trajectory("x", traj)
    ctl.disable(["y"])
    with pytest.raises(Refused, match="not enabled"):
        ctl.set_trajectory("y", traj)
    with pytest.raises(KeyError):
        ctl.set_trajectory("z", traj)


def test_reference_of_a_disabled_axis_is_its_estimate():
    ctl = enabled_controller()
    ctl.disable(["x"])
    ctl.tick()
    ax = ctl.by_name["x"]
    assert ctl.reference("x") == (ax.xhat, 0.0, 0.0)


def test_blend_to_rest_is_continuous_mid_move():
    ctl = enabled_controller()
    start_move(ctl, "x", 0.003)
    run(ctl, 1500)
    r0, v0, _ = ctl.reference("x")
    ctl.blend_to("x", 0.0, 0.4)
    r1, v1, _ = ctl.reference("x")
    assert r1 == r0
    ctl.tick()
    assert ctl.reference("x")[1] == pytest.approx(v0, rel=0.01)    # velocity carries on
    run(ctl, 4000)
    assert ctl.reference("x") == (0.0, 0.0, 0.0)
    assert not ctl.faults


# -- clear, disable --------------------------------------------------------------------------
def test_clear_disables_ends_excitations_and_rearms_the_model_check():
    ctl = enabled_controller()
    ctl.set_excitation("x", lambda t: 0.05)
    ctl.tick()
    ctl.trip("y", FaultCause.FOLLOWING_ERROR, "test")
    cleared = ctl.clear()
    assert [(f.axis, f.cause) for f in cleared] == [("y", "following error")]
    assert not ctl.faults
    assert not any(a.enabled for a in ctl.axes)
    assert not ctl.open_loop("x")
    ax = ctl.by_name["x"]
    assert ax.mc_limit == ax.mc_armed


def test_disable_ends_an_excitation():
    """A disable, then an enable, runs closed loop with the model check armed (it was left off)."""
    ctl = enabled_controller()
    ctl.set_excitation("x", lambda t: 0.05)
    ctl.tick()
    ctl.disable(["x"])
    ax = ctl.by_name["x"]
    assert not ctl.open_loop("x") and ax.mc_limit == ax.mc_armed


def test_fault_causes_are_the_enum_and_read_as_their_words():
    ctl = enabled_controller()
    ctl.set_trajectory("x", AxisTrajectory(lambda t: (0.004, 0.0, 0.0), ctl.t, 0.004, 1e-9))
    ctl.tick()                                      # a 4 mm jump: far past the following error
    (fault,) = ctl.faults
    assert fault.cause is FaultCause.FOLLOWING_ERROR
    assert fault.cause == "following error"
    assert json.loads(json.dumps(fault.as_dict()))["cause"] == "following error"
    assert str(fault).startswith("axis x: following error at t=")


# -- error statistics ------------------------------------------------------------------------
def test_error_stats_blockwise_equal_the_ring_statistics():
    rng = np.random.default_rng(3)
    width = 1 + 12
    block = np.zeros((5000, width))
    block[:, 1 + 11] = 1.0                          # enabled
    block[:, 1 + 2] = x = rng.normal(0, 1e-3, 5000)
    block[:, 1 + 3] = xhat = x + rng.normal(0, 1e-6, 5000)
    block[:, 1 + 4] = r = x + rng.normal(0, 2e-6, 5000)
    st = AxisStats()
    st.add(block[:2000], 1)
    st.add(block[2000:], 1)
    est, trk = ErrorStats().add((xhat - x)[:2000]).add((xhat - x)[2000:]), ErrorStats()
    trk.add((r - x)[:2000]).add((r - x)[2000:])
    s = st.summary()
    assert s["estimate_error_rms_m"] == est.rms and s["estimate_error_max_m"] == est.max
    assert s["tracking_error_rms_m"] == trk.rms and s["tracking_error_max_m"] == trk.max
    assert s["accuracy_percent"] == accuracy_percent(trk.max, float(r.min()), float(r.max()))
    one = rms_max(xhat - x)
    assert one[0] == pytest.approx(est.rms, rel=1e-12) and one[1] == est.max
    back = AxisStats.from_dict(json.loads(json.dumps(st.as_dict())))   # the recorder's answer
    assert back.summary() == s
    assert rms_max(np.array([])) == (None, None)


# -- layout guards ---------------------------------------------------------------------------
def _sources():
    return [p for p in sorted(SRC.rglob("*.py")) + sorted(HAL.rglob("*.py"))]


def _axis_fields() -> set[str]:
    tree = ast.parse((SRC / "controller.py").read_text(encoding="utf-8"))
    axis = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Axis")
    fields = set()
    for node in ast.walk(axis):
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else []
        for t in targets:
            for el in (t.elts if isinstance(t, ast.Tuple) else [t]):
                if isinstance(el, ast.Attribute) and isinstance(el.value, ast.Name) and el.value.id == "self":
                    fields.add(el.attr)
    # and the fields that are views onto the kernel's workspace: class-level descriptors
    # (``enabled = flag(...)``) and properties with a setter (``trajectory``)
    for node in axis.body:
        if isinstance(node, ast.Assign):
            fields.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.FunctionDef) and any(
                isinstance(d, ast.Attribute) and d.attr == "setter" for d in node.decorator_list):
            fields.add(node.name)
    return fields


def _assigned_attributes(tree):
    for node in ast.walk(tree):
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else []
        for t in targets:
            for el in (t.elts if isinstance(t, ast.Tuple) else [t]):
                if isinstance(el, ast.Attribute):
                    yield el


def test_nothing_outside_the_controller_assigns_an_axis_field():
    fields = _axis_fields()
    assert {"trajectory", "excitation", "enabled", "i_max", "mc_limit"} <= fields
    offenders = []
    for path in _sources():
        if path == SRC / "controller.py":
            continue
        for el in _assigned_attributes(ast.parse(path.read_text(encoding="utf-8"))):
            obj = el.value
            # an object's own fields (self.enabled of a driver) are its business
            if el.attr in fields and not (isinstance(obj, ast.Name) and obj.id == "self"):
                offenders.append(f"{path.relative_to(ROOT)}:{el.lineno}: {ast.unparse(el)} =")
    assert not offenders, "assign Axis fields through Controller methods:\n" + "\n".join(offenders)


def test_fault_causes_are_spelt_only_by_the_enum():
    words = {c.value for c in FaultCause}
    found = []
    for path in _sources():
        if path == SRC / "supervisor.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Constant) and node.value in words:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert not found, "use vcmd.supervisor.FaultCause:\n" + "\n".join(found)


def test_the_row_layout_and_the_error_statistics_are_defined_once():
    for path in _sources():
        if path.name in ("row.py", "error_stats.py"):
            continue
        text = path.read_text(encoding="utf-8")
        name = path.relative_to(ROOT)
        assert "len(AXIS_COLUMNS)" not in text, f"{name}: use vcmd.row (AXIS_WIDTH, axis_base)"
        assert "AXIS_COLUMNS = (" not in text, f"{name}: the columns are vcmd.row's"
        for pattern in ("np.sqrt(np.mean(", "err @ err"):
            assert pattern not in text or path.parent.name == "identify", \
                f"{name}: {pattern}: use vcmd.error_stats"
