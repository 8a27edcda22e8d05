"""The paper's training recipes as lerobot-train config files, shipped inside the package.

`simvla-preset libero` prints the path of `simvla_libero.json`, so a pip install (no clone) runs
    lerobot-train --config_path=$(simvla-preset libero) [--flag=override ...]
`simvla-preset` alone lists the presets (`simvla2_<domain>`: SimVLA 2.0's). They are configs/ at the top of
the repository; its README.md cites the paper row of each.
"""

import argparse
import sys
from pathlib import Path


def _presets_dir() -> Path:
    """The one folder of preset files: the repository's configs/. The wheel ships it inside the package, as
    the data package lerobot_policy_simvla.configs (pyproject.toml's package-dir). A clone, or an editable
    install of one, has no such folder in the package, and setuptools' editable finder cannot import a folder
    without an __init__.py (importlib.resources.files raises ModuleNotFoundError there), so the files are read
    where they are: configs/ beside the package folder."""
    package = Path(__file__).parents[1]
    installed = package / "configs"
    return installed if installed.is_dir() else package.parent / "configs"


PRESETS_DIR = _presets_dir()


def names() -> list[str]:
    """SimVLA's presets by domain ('libero'), SimVLA 2.0's by file stem ('simvla2_libero')."""
    return sorted(p.stem.removeprefix("simvla_") for p in PRESETS_DIR.glob("simvla*_*.json"))


def preset_path(name: str) -> Path:
    """The file of preset `name` ('libero' or 'simvla_libero' or 'simvla_libero.json'; 'simvla2_libero')."""
    stem = name.removesuffix(".json")
    if not stem.startswith("simvla2_"):
        stem = "simvla_" + stem.removeprefix("simvla_")
    path = PRESETS_DIR / f"{stem}.json"
    if not path.is_file():
        raise FileNotFoundError(f"no SimVLA preset {name!r}: the presets are {', '.join(names())}")
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="simvla-preset", description=__doc__.splitlines()[0])
    parser.add_argument("name", nargs="?", help=f"one of: {', '.join(names())} (omit to list them)")
    args = parser.parse_args(argv)
    if args.name is None:
        print("\n".join(names()))
        return
    try:
        print(preset_path(args.name))
    except FileNotFoundError as e:
        sys.exit(f"simvla-preset: {e}")
