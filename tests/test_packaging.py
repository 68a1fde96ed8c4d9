"""The product as a wheel: a non-editable install finds its default config and robot model from any
working directory, and the wheel holds every package of the source tree."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

REPO = Path(__file__).resolve().parents[1]


def test_the_package_list_names_every_package_of_the_tree():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for top in ("app", "drivers", "isr", "sim_drivers")
             for p in (REPO / top).rglob("__init__.py")}
    assert found | {"isr_teleop_config"} == listed


def test_a_non_editable_install_finds_its_config_and_robot_model_from_anywhere(tmp_path):
    # Built from a copy of the tree: setuptools' build/ directory in the tree would keep files of
    # modules since removed and put them in the wheel, and two builds at once would share it.
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"))
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(wheels), str(source)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("isr_teleop-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for packaged in ("isr_teleop_config/sim.toml", "isr_teleop_config/piper_alicia.toml",
                     "isr_teleop_config/piper_description.urdf", "app/frontends/tui/tui.tcss"):
        assert packaged in names, packaged

    target = tmp_path / "site"
    install = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                              str(wheel)], capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    probe = ("import app, isr_teleop_config\n"
             "from app.config import DEFAULT_CONFIG, load_config\n"
             "from isr.kinematics import PiperKinematics\n"
             "import can.interfaces\n"
             "config = load_config()\n"
             "fk = PiperKinematics()\n"
             "print(app.__file__); print(DEFAULT_CONFIG); print(fk.urdf_path); print(config.fps)\n"
             # python-can found the unix_can interface through the wheel's entry point alone.
             "print(':'.join(can.interfaces.BACKENDS['unix_can']))\n")
    # The installed copy comes first on the path (the dependencies stay those of this interpreter).
    env = dict(os.environ, PYTHONPATH=str(target))
    run = subprocess.run([sys.executable, "-c", probe], cwd=elsewhere, env=env, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    app_file, config_file, urdf_file, fps, can_interface = run.stdout.split()
    for path in (app_file, config_file, urdf_file):
        assert Path(path).is_relative_to(target), path
    assert fps == "30"
    assert can_interface == "drivers.unix_can.bus:UnixCanBus"
    cli = subprocess.run([sys.executable, "-m", "app", "resample", "--help"], cwd=elsewhere, env=env,
                         capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and "SRC_ROOT" in cli.stdout, cli.stderr[-3000:]
