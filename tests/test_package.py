"""Packaging: only `deconf` lands in site-packages; the bare folder names are never importable."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_bare_folder_names_not_importable(tmp_path):
    code = (
        "import importlib.util, deconf, deconf.models, deconf.checks, deconf.il\n"
        "bad = [n for n in ('models', 'checks', 'il') if importlib.util.find_spec(n) is not None]\n"
        "assert not bad, bad\n"
        "assert deconf.models.__name__ == 'deconf.models'\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)


def test_wheel_contains_only_the_deconf_package(tmp_path):
    pytest.importorskip("setuptools")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("deconf-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops <= {"deconf", next(t for t in tops if t.endswith(".dist-info"))}, tops
    for pkg in ("deconf/models/ppca.py", "deconf/checks/__init__.py", "deconf/il/expert.py",
                "deconf/il/assets/hopper_sac_actor.safetensors"):
        assert pkg in names


def test_models_import_only_torch_and_pyro(tmp_path):
    code = (
        "import sys, deconf.models\n"
        "bad = [m for m in ('deconf.il', 'deconf.checks', 'gymnasium', 'arviz', 'matplotlib') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)
