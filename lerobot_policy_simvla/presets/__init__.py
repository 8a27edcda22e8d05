"""The paper's training recipes as lerobot-train config files, shipped inside the package.

`simvla-preset libero` prints the installed path of `simvla_libero.json`, so a pip install (no clone) runs
    lerobot-train --config_path=$(simvla-preset libero) [--flag=override ...]
`simvla-preset` alone lists the presets. README.md in this folder cites the paper row of each.
"""

import argparse
import sys
from pathlib import Path

PRESETS_DIR = Path(__file__).parent


def names() -> list[str]:
    return sorted(p.stem.removeprefix("simvla_") for p in PRESETS_DIR.glob("simvla_*.json"))


def preset_path(name: str) -> Path:
    """The packaged file of preset `name` ('libero' or 'simvla_libero' or 'simvla_libero.json')."""
    stem = name.removesuffix(".json").removeprefix("simvla_")
    path = PRESETS_DIR / f"simvla_{stem}.json"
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
