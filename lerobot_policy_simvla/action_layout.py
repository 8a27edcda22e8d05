"""The per-key layout of a merged state/action vector: [(dataset key, dim), ...] in vector order.

LeRobot 0.6.1 trains on one `action` key, so robots that store actions per body part (Galaxea) are
merged first (`simvla-merge-keys`, in `dataset_tools/`). The merge writes the layout next to the
dataset; the policy records it in its config at training time, so `SimVLAPolicy.split_action`
can hand each body part its own slice.
"""

import json
from pathlib import Path

LAYOUT_FILE = "meta/simvla_key_layout.json"  # relative to the dataset root

Layout = list[tuple[str, int]]


def read_layouts(dataset_root: str | Path) -> dict[str, Layout] | None:
    """{"observation.state": layout, "action": layout} of a merged dataset, or None for any other dataset."""
    path = Path(dataset_root) / LAYOUT_FILE
    if not path.exists():
        return None
    raw = json.loads(path.read_text())
    return {target: [(key, int(dim)) for key, dim in layout] for target, layout in raw.items()}


def split(vector, layout: Layout) -> dict:
    """(..., D) tensor or array → {key: (..., dim)} views along the last axis, in layout order."""
    expected = sum(dim for _, dim in layout)
    if vector.shape[-1] != expected:
        raise ValueError(
            f"the vector to split has last dimension {vector.shape[-1]}, but the layout "
            f"{[k for k, _ in layout]} needs {expected}"
        )
    parts, start = {}, 0
    for key, dim in layout:
        parts[key] = vector[..., start : start + dim]
        start += dim
    return parts
