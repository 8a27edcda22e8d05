"""Use the CPU Vulkan driver that `scripts/setup_vulkan.sh` unpacked, when there is one.

SAPIEN 3 (ManiSkill3's renderer) needs a Vulkan device even to build a scene. On a machine with a GPU the
system driver is used and the script installs nothing. Without one, the script unpacks Mesa 25's lavapipe
into `<repo>/.vulkan/` (or `$SIMVLA_VULKAN_DIR`) and writes `lvp_icd.json` there; `use_local_vulkan()`
points the Vulkan loader at it, so neither the tests nor `lerobot-eval` need exports.

In this process only `VK_ICD_FILENAMES` matters: the loader reads it when SAPIEN creates its Vulkan
instance, and the manifest names the driver by absolute path. On Debian 12 that driver runs with the
system's own libdrm (the script checks its libraries resolve). `LD_LIBRARY_PATH` is also prepended, as in
`.vulkan/env.sh`, but the dynamic linker only reads it at start-up, so it reaches child processes only.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

logger = logging.getLogger(__name__)

ICD_NAME = "lvp_icd.json"
LIB_SUBDIR = Path("root/usr/lib/x86_64-linux-gnu")


def local_vulkan_dirs() -> list[Path]:
    """Where `scripts/setup_vulkan.sh` may have put its driver: `$SIMVLA_VULKAN_DIR`, then `<repo>/.vulkan`
    (the repository of an editable install)."""
    dirs = []
    if os.environ.get("SIMVLA_VULKAN_DIR"):
        dirs.append(Path(os.environ["SIMVLA_VULKAN_DIR"]))
    dirs.append(Path(__file__).resolve().parents[2] / ".vulkan")
    return dirs


def use_local_vulkan() -> Path | None:
    """Point Vulkan at the local lavapipe, unless `VK_ICD_FILENAMES` is already set (the user's choice, or a
    GPU setup) or no local driver exists (then the system driver is used). Returns the manifest used."""
    if os.environ.get("VK_ICD_FILENAMES"):
        return None
    for folder in local_vulkan_dirs():
        icd = folder / ICD_NAME
        if icd.is_file():
            os.environ["VK_ICD_FILENAMES"] = str(icd)
            lib = str(folder / LIB_SUBDIR)
            parts = [p for p in os.environ.get("LD_LIBRARY_PATH", "").split(":") if p]
            if lib not in parts:
                os.environ["LD_LIBRARY_PATH"] = ":".join([lib, *parts])
            logger.info("Vulkan: using the local lavapipe driver %s", icd)
            return icd
    return None
