"""What the wheel ships, read from pyproject.toml, and the presets' one home: configs/ at the top of the
repository, which the wheel carries as lerobot_policy_simvla/configs/ (scripts/wheel_smoke.sh builds, installs
and trains from it)."""

import json
import tomllib
from pathlib import Path

import pytest

from lerobot_policy_simvla.tools import presets

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "lerobot_policy_simvla"
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
NAMES = ["galaxea_r1lite", "google_robot", "libero", "widowx"]
NAMES = sorted(NAMES + [f"simvla2_{n}" for n in ["calvin", "google_robot", "libero", "widowx"]])  # + SimVLA 2


def test_pyproject_lists_every_package_folder():
    """The packages are listed (`packages.find` cannot add configs/), so a new subpackage must be too."""
    folders = {
        ".".join(d.relative_to(ROOT).parts)
        for d in [PACKAGE, *PACKAGE.rglob("*")]
        if d.is_dir() and "__pycache__" not in d.parts and any(d.glob("*.py"))
    }
    assert set(SETUPTOOLS["packages"]) == folders | {"lerobot_policy_simvla.configs"}
    assert SETUPTOOLS["package-dir"] == {"lerobot_policy_simvla.configs": "configs"}
    assert SETUPTOOLS["package-data"] == {"lerobot_policy_simvla.configs": ["*.json", "README.md"]}


def test_the_presets_have_one_home():
    assert presets.PRESETS_DIR == ROOT / "configs"  # a checkout reads configs/ itself
    assert presets.names() == NAMES
    files = [f"{n}.json" if n.startswith("simvla2_") else f"simvla_{n}.json" for n in NAMES]
    assert sorted(p.name for p in (ROOT / "configs").iterdir()) == ["README.md"] + sorted(files)
    assert not list(PACKAGE.rglob("simvla*_*.json")), "a second copy of a preset inside the package folder"
    for name in NAMES:
        kind = "simvla2" if name.startswith("simvla2_") else "simvla"
        assert json.loads(presets.preset_path(name).read_text())["policy"]["type"] == kind


def test_simvla_preset_lists_and_prints_paths(capsys):
    presets.main([])
    assert capsys.readouterr().out.split() == NAMES
    for name in ("libero", "simvla_libero", "simvla_libero.json"):
        presets.main([name])
        assert capsys.readouterr().out == f"{ROOT / 'configs' / 'simvla_libero.json'}\n"
    with pytest.raises(SystemExit, match="no SimVLA preset 'nope': the presets are galaxea_r1lite, "):
        presets.main(["nope"])
