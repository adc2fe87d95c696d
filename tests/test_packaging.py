"""The package carries what a user needs without a checkout: the example configs (``vcmd example``),
its version, and an error that points a missing config at them.

Building a wheel here would take too long for CI; the installed package is asked through
importlib.resources instead, which is what ``vcmd example`` itself reads."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from importlib import metadata, resources

import pytest

import vcmd
from vcmd import config, examples

from .conftest import CONFIG, ROOT, run_cli

HINT = "(the example configs ship with vcmd: `vcmd example` lists them, `vcmd example {0} > {0}.yaml` writes one)"


def test_installed_package_exposes_every_example_config():
    shipped = {entry.name for entry in resources.files("vcmd.examples").iterdir() if entry.name.endswith(".yaml")}
    assert shipped == {path.name for path in CONFIG.glob("*.yaml")}
    assert "sim-xy.yaml" in shipped
    for name in shipped:   # the same files, not copies that could drift
        assert resources.files("vcmd.examples").joinpath(name).read_text(encoding="utf-8") == \
            (CONFIG / name).read_text(encoding="utf-8")


def test_example_lists_each_config_with_its_first_comment_line():
    proc = run_cli("example")
    assert proc.returncode == 0, proc.stderr
    rows = dict(line.split(None, 1) for line in proc.stdout.splitlines())
    assert list(rows) == examples.names()
    assert rows["sim-xy"] == "The paper's biflex XY flexure stage (section 4) on the built-in simulator."
    for name, text in rows.items():
        assert text.strip() and not text.startswith("#"), name


@pytest.mark.parametrize("name", ["sim-xy", "sim-xy.yaml"])
def test_example_prints_a_config_that_loads(name, tmp_path):
    proc = run_cli("example", name, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == (CONFIG / "sim-xy.yaml").read_text(encoding="utf-8")
    cfg = config.loads(proc.stdout, file="stdout")
    assert list(cfg.axes) == ["x", "y"]


def test_every_example_loads():
    for name in examples.names():
        config.loads(examples.read(name), file=name)


def test_unknown_example_is_one_line():
    proc = run_cli("example", "sim-zz")
    assert proc.returncode == 1
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1
    assert proc.stderr.startswith("vcmd: error: no example config named 'sim-zz'; the examples are: ")
    assert "sim-xy" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("module", ["vcmd.cli.main", "vcmd.cli.vcmctl"])
def test_version_on_both_commands(module):
    proc = subprocess.run([sys.executable, "-m", module, "--version"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == f"vcmd {metadata.version('vcmd')}\n"   # 0.1.0 as pyproject says, below


def test_version_fallback_is_pyproject_version():
    pyproject = ROOT / "pyproject.toml"
    project = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]
    assert vcmd._SOURCE_VERSION == project["version"] == vcmd.__version__


def test_import_vcmd_is_light():
    code = ("import sys, vcmd; heavy = [m for m in ('numpy', 'scipy', 'yaml', 'vcmd.cli', 'vcmd.hal') "
            "if m in sys.modules]; print(heavy, '__version__' in vars(vcmd))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "[] False", proc.stderr


@pytest.mark.parametrize("path, name", [("config/sim-xy.yaml", "sim-xy"), ("config/sim-dpf.yaml", "sim-dpf"),
                                        ("mine.yaml", "sim-xy")])
def test_missing_config_points_to_the_examples(path, name, tmp_path):
    proc = run_cli("run", path, cwd=tmp_path)   # an empty directory: no checkout, as after pip install
    assert proc.returncode == 1
    assert proc.stderr == f"vcmd: error: {path}: no such file {HINT.format(name)}\n"
