"""The per-key layout of a merged state/action vector: [(dataset key, dim), ...] in vector order.

LeRobot 0.6.1 trains on one `action` key, so robots that store actions per body part (Galaxea) are
merged first (`simvla-merge-keys`, in `dataset_tools/`). The merge names each merged entry
"<source key>.<i>" in the dataset's features, which LeRobot's own dataset tools (lerobot-edit-dataset)
keep; the policy records the layout in its config at training time, so `SimVLAPolicy.split_action`
can hand each body part its own slice.
"""

MERGED_TARGETS = ("observation.state", "action")

Layout = list[tuple[str, int]]


def entry_names(layout: Layout) -> list[str]:
    """The feature `names` of a merged vector: "<source key>.<i>" per entry, e.g. "action.left_arm.0"."""
    return [f"{key}.{i}" for key, dim in layout for i in range(dim)]


def layout_from_names(names) -> Layout | None:
    """Inverse of entry_names; None when the names are not of that form (a dataset that was not merged)."""
    if not isinstance(names, list) or not names:
        return None
    layout: Layout = []
    for name in names:
        key, _, index = str(name).rpartition(".")
        if not key or not index.isdigit():
            return None
        if layout and layout[-1][0] == key and int(index) == layout[-1][1]:
            layout[-1] = (key, layout[-1][1] + 1)
        elif int(index) == 0:
            layout.append((key, 1))
        else:
            return None
    return layout


def read_layouts(features: dict) -> dict[str, Layout] | None:
    """{target: layout} for the merged targets of a dataset's `features` (meta/info.json's), or None for
    a dataset that was not merged by simvla-merge-keys."""
    layouts = {}
    for target in MERGED_TARGETS:
        layout = layout_from_names((features.get(target) or {}).get("names"))
        if layout is not None:
            layouts[target] = layout
    return layouts or None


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
