"""The GPU drivers in benchmarks/ (shell, run through the device tool) parse, and refuse bad input on
a CPU before they launch anything: a typo in a config name must not cost a GPU call."""

import glob
import os
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def bash(*args, **env):
    return subprocess.run(
        ["bash", *args], cwd=ROOT, capture_output=True, text=True, env={**os.environ, **env}, timeout=60
    )


@pytest.mark.parametrize("script", sorted(glob.glob(os.path.join(ROOT, "benchmarks", "*.sh"))))
def test_every_driver_parses(script):
    r = bash("-n", script)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("script", ["fig5_gpu.sh", "jaco_ablations.sh"])
def test_side_by_side_drivers_refuse_an_unknown_config_before_launching(script, tmp_path):
    r = bash(f"benchmarks/{script}", "start", "mid" if script == "fig5_gpu.sh" else "A", "bogus", ROOT=str(tmp_path))
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()  # one line, that names the config
    assert line.startswith(f"{script}: unknown config 'bogus'"), line
    assert not glob.glob(str(tmp_path / "*.pid")) and not glob.glob(str(tmp_path / "*.log"))  # nothing started
    r = bash(f"benchmarks/{script}", "gpu", "1", "mid", ROOT=str(tmp_path), OUT="")
    assert r.returncode == 2 and "$OUT is unset; run it through the device tool" in r.stderr
    r = bash(f"benchmarks/{script}", "wait", "5", ROOT=str(tmp_path))  # no runs: returns at once
    assert r.returncode == 0 and r.stdout == ""
    assert bash(f"benchmarks/{script}").returncode == 2  # no step: the usage line
