"""Merge per-key state/action features into `observation.state` / `action`, and split them back.

LeRobot 0.6.1 only builds action chunks for the key `action` (`resolve_delta_timestamps`) and
`batch_to_transition` drops every other `action.*` key, so a dataset that stores actions per
body part (e.g. Galaxea's `action.left_arm`, `action.left_gripper`, ...) cannot be trained on
directly. `merge_dataset` rewrites such a dataset so that an ordered list of keys becomes one
`observation.state` column and another becomes one `action` column. Statistics are per
dimension, so the merged stats are the per-key stats concatenated: per-key normalization is
preserved exactly. The key layout is kept in the merged features' names, "<source key>.<i>" (see
`lerobot_policy_simvla.action_layout`), so predictions can be split back per key.

CLI: simvla-merge-keys --src DIR --dst DIR --state-keys a,b --action-keys c,d
"""

import argparse
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..action_layout import Layout, entry_names

STATE = "observation.state"
ACTION = "action"
FLOAT_DTYPES = ("float16", "float32", "float64")

# Paths the merge writes itself; the rest is carried over unchanged.
_REWRITTEN = ("data", "meta/info.json", "meta/stats.json", "meta/episodes")
# Media folders carried over as hard links (large; lerobot never writes into an existing video file).
_LINKED = ("videos", "images")


def merge(parts: Mapping, entry: Layout):
    """Concatenate {key: (..., dim)} along the last axis in layout order; inverse of `action_layout.split`."""
    missing = [key for key, _ in entry if key not in parts]
    if missing:
        raise ValueError(f"Cannot merge: keys {missing} are missing; got {sorted(parts)}.")
    for key, dim in entry:
        if parts[key].shape[-1] != dim:
            raise ValueError(
                f"Cannot merge: '{key}' has last dimension {parts[key].shape[-1]}, layout says {dim}."
            )
    values = [parts[key] for key, _ in entry]
    if isinstance(values[0], np.ndarray):
        return np.concatenate(values, axis=-1)
    import torch

    return torch.cat(values, dim=-1)


def _resolve_groups(features: dict, state_keys: Sequence[str], action_keys: Sequence[str]) -> dict:
    """Validate the configured keys against the dataset features; return {target: [(key, dim)]}."""
    vectors = sorted(k for k, ft in features.items() if ft["dtype"] in FLOAT_DTYPES and len(ft["shape"]) == 1)
    groups = {STATE: list(state_keys), ACTION: list(action_keys)}
    all_keys = [k for keys in groups.values() for k in keys]
    duplicates = sorted({k for k in all_keys if all_keys.count(k) > 1})
    if duplicates:
        raise ValueError(f"Keys {duplicates} are listed more than once in state_keys/action_keys.")
    layout = {}
    for target, keys in groups.items():
        if not keys:
            raise ValueError(f"No keys given to merge into '{target}'.")
        for key in keys:
            if key not in features:
                raise ValueError(
                    f"Key '{key}' (for '{target}') is not in the dataset. Available 1-D float keys: {vectors}"
                )
            ft = features[key]
            if ft["dtype"] not in FLOAT_DTYPES or len(ft["shape"]) != 1:
                raise ValueError(
                    f"Key '{key}' (for '{target}') has dtype {ft['dtype']} and shape {list(ft['shape'])}; "
                    f"only 1-D float features can be merged. Available 1-D float keys: {vectors}"
                )
        if target in features and target not in keys:
            raise ValueError(
                f"The dataset already has '{target}' and it is not among the keys merged into it; "
                f"add '{target}' to the list to keep it, or remove it from the dataset first."
            )
        layout[target] = [(key, int(features[key]["shape"][0])) for key in keys]
    return layout


def _merged_features(features: dict, layout: dict) -> dict:
    """Feature dict with each group's sources replaced, at the first source's position, by its target."""
    first_source = {entry[0][0]: target for target, entry in layout.items()}
    sources = {key for entry in layout.values() for key, _ in entry}
    merged = {}
    for key, ft in features.items():
        if key in first_source:
            target = first_source[key]
            entry = layout[target]
            dtype = np.result_type(*[features[k]["dtype"] for k, _ in entry]).name
            names = entry_names(entry)  # the layout travels in the names (action_layout.py)
            merged[target] = {"dtype": dtype, "shape": [len(names)], "names": names}
        elif key not in sources:
            merged[key] = ft
    return merged


def _merged_stats(stats: dict, layout: dict) -> dict:
    """stats.json entries of the targets, concatenated per dimension from the per-key entries."""
    out = {k: v for k, v in stats.items() if k not in {key for e in layout.values() for key, _ in e}}
    for target, entry in layout.items():
        missing = [key for key, _ in entry if key not in stats]
        if missing:
            raise ValueError(
                f"meta/stats.json has no entry for {missing}; recompute the source dataset's stats "
                f"(lerobot.datasets.dataset_tools.recompute_stats) before merging."
            )
        out[target] = _concat_stat_dicts([stats[key] for key, _ in entry], [key for key, _ in entry])
    return out


def _concat_stat_dicts(per_key: list[dict], keys: list[str]) -> dict:
    stat_names = list(per_key[0])
    for key, stats in zip(keys, per_key, strict=True):
        if set(stats) != set(stat_names):
            raise ValueError(
                f"Stats of '{key}' have {sorted(stats)}, but '{keys[0]}' has {sorted(stat_names)}."
            )
    merged = {}
    for name in stat_names:
        values = [np.asarray(stats[name]) for stats in per_key]
        if name == "count":
            if any(not np.array_equal(v, values[0]) for v in values):
                raise ValueError(f"Keys {keys} have different stat counts {[v.tolist() for v in values]}.")
            merged[name] = values[0]
        else:
            merged[name] = np.concatenate([np.atleast_1d(v) for v in values], axis=-1)
    return merged


def _column_2d(column: pa.ChunkedArray, dim: int) -> np.ndarray:
    array = column.combine_chunks()
    if pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type):
        array = array.flatten()
    return array.to_numpy(zero_copy_only=False).reshape(-1, dim)


def _merge_table(table: pa.Table, layout: dict, features: dict, schema: pa.Schema) -> pa.Table:
    columns = {name: table.column(name) for name in table.column_names}
    for target, entry in layout.items():
        dtype = features[target]["dtype"]
        values = np.concatenate([_column_2d(columns.pop(key), dim) for key, dim in entry], axis=1)
        values = values.astype(dtype, copy=False)
        if values.shape[1] == 1:
            columns[target] = pa.array(values[:, 0])
        else:
            columns[target] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
    return pa.table({field.name: columns[field.name] for field in schema}).cast(schema)


def _merge_data_files(src: Path, dst: Path, layout: dict, features: dict) -> None:
    """Rewrite every data parquet file, keeping file names and one row group per source row group."""
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    # info.json holds shapes as lists; lerobot's helper only recognizes scalar (1,) columns as tuples.
    tupled = {key: {**ft, "shape": tuple(ft["shape"])} for key, ft in features.items()}
    schema = get_hf_features_from_features(tupled).arrow_schema
    for path in sorted((src / "data").rglob("*.parquet")):
        out = dst / path.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        source = pq.ParquetFile(path)
        with pq.ParquetWriter(out, schema, compression="snappy", use_dictionary=True) as writer:
            for i in range(source.num_row_groups):
                writer.write_table(_merge_table(source.read_row_group(i), layout, features, schema))


def _merge_episode_files(src: Path, dst: Path, layout: dict) -> None:
    """Rewrite meta/episodes: per-episode `stats/<key>/<stat>` columns concatenated like stats.json."""
    for path in sorted((src / "meta/episodes").rglob("*.parquet")):
        table = pq.read_table(path)
        names = table.column_names
        for target, entry in layout.items():
            keys = [key for key, _ in entry]
            stat_names = [n.split("/")[-1] for n in names if n.startswith(f"stats/{keys[0]}/")]
            if not stat_names:
                continue  # this dataset keeps no per-episode stats
            new_columns = {}
            for stat in stat_names:
                cols = [f"stats/{key}/{stat}" for key in keys]
                absent = [c for c in cols if c not in names]
                if absent:
                    raise ValueError(f"{path} lacks the per-episode stats columns {absent}.")
                rows = zip(*[table.column(c).to_pylist() for c in cols], strict=True)
                per_episode = [
                    _concat_stat_dicts([{stat: v} for v in row], keys)[stat].tolist() for row in rows
                ]
                new_columns[f"stats/{target}/{stat}"] = pa.array(
                    per_episode, type=table.schema.field(cols[0]).type
                )
            drop = [n for n in names if any(n.startswith(f"stats/{key}/") for key in keys)]
            table = table.drop_columns(drop)
            for name, column in new_columns.items():
                table = table.append_column(name, column)
            names = table.column_names
        # Column set changed: stale HF feature metadata would make `datasets` reject the file.
        table = table.replace_schema_metadata(
            {k: v for k, v in (table.schema.metadata or {}).items() if k != b"huggingface"}
        )
        out = dst / path.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, out)


def _carry_unchanged(src: Path, dst: Path) -> None:
    """Carry over every file the merge does not rewrite: videos hard-linked (lerobot replaces video
    files, never writes into them), small metadata copied (lerobot rewrites e.g. tasks.parquet in place)."""
    for path in sorted(src.rglob("*")):
        rel = path.relative_to(src)
        if any(rel.as_posix() == r or rel.as_posix().startswith(r + "/") for r in _REWRITTEN):
            continue
        out = dst / rel
        if path.is_dir():
            out.mkdir(parents=True, exist_ok=True)
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        if rel.parts[0] in _LINKED:
            try:
                os.link(path, out)
                continue
            except OSError:  # another file system, or no hard links
                pass
        shutil.copy2(path, out)


def merge_dataset(
    src_root: str | Path,
    dst_root: str | Path,
    state_keys: Sequence[str],
    action_keys: Sequence[str],
    repo_id: str | None = None,
):
    """Write a copy of the dataset at `src_root` to `dst_root` with merged `observation.state`/`action`.

    The merged sources are removed; videos are hard-linked (copied across file systems), not
    re-encoded. Returns the `LeRobotDatasetMetadata` of the new dataset (loading it checks it).
    """
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.io_utils import load_stats, write_stats

    src, dst = Path(src_root), Path(dst_root)
    info_path = src / "meta/info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{src} is not a LeRobot dataset: {info_path} is missing.")
    if dst.exists() and any(dst.iterdir()):
        raise FileExistsError(f"{dst} exists and is not empty; choose a new destination.")
    if dst.resolve() == src.resolve():
        raise ValueError("dst_root must differ from src_root.")

    info = json.loads(info_path.read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise ValueError(
            f"{src} is codebase_version {info.get('codebase_version')}; only v3 datasets can be merged. "
            "Convert it first with python -m lerobot.scripts.convert_dataset_v21_to_v30."
        )
    layout = _resolve_groups(info["features"], state_keys, action_keys)
    features = _merged_features(info["features"], layout)
    stats = load_stats(src)
    if stats is None:
        raise ValueError(f"{src} has no meta/stats.json; recompute the dataset's stats before merging.")

    dst.mkdir(parents=True, exist_ok=True)
    _carry_unchanged(src, dst)
    _merge_data_files(src, dst, layout, features)
    _merge_episode_files(src, dst, layout)
    write_stats(_merged_stats(stats, layout), dst)
    (dst / "meta/info.json").write_text(
        json.dumps({**info, "features": features}, indent=4, ensure_ascii=False)
    )
    return LeRobotDatasetMetadata(repo_id or f"local/{dst.name}", root=dst)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="simvla-merge-keys",
        description=(
            "Merge per-key state/action features of a LeRobot v3 dataset into observation.state/action."
        ),
    )
    parser.add_argument("--src", required=True, help="root of the source dataset")
    parser.add_argument("--dst", required=True, help="root of the merged dataset (must not exist)")
    parser.add_argument(
        "--state-keys", required=True, help="comma-separated keys, in order, for observation.state"
    )
    parser.add_argument("--action-keys", required=True, help="comma-separated keys, in order, for action")
    parser.add_argument(
        "--repo-id", default=None, help="repo id used to load the result (default local/<dst name>)"
    )
    args = parser.parse_args(argv)

    def keys(text: str) -> list[str]:
        return [k.strip() for k in text.split(",") if k.strip()]

    meta = merge_dataset(args.src, args.dst, keys(args.state_keys), keys(args.action_keys), args.repo_id)
    for target in (STATE, ACTION):
        print(f"{target} ({meta.features[target]['shape'][0]} dims): {meta.features[target]['names']}")
    print(f"Wrote {meta.total_episodes} episodes, {meta.total_frames} frames to {args.dst}")


if __name__ == "__main__":
    main()
