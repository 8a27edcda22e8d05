"""Convert an authors' checkpoint (their release YuankaiLuo/SimVLA-LIBERO, or one trained with their code on
LIBERO) into a lerobot_policy_simvla checkpoint.

Upstream keeps the norm stats in a separate JSON and rebuilds preprocessing in its serving script; both are
common sources of silent 0 % success. The converted checkpoint carries the stats inside its processors and
the authors' inference settings in its config, so `lerobot-eval --policy.path=<out> --env.type=libero` runs
it as the authors did. Anything our model cannot express exactly is refused with the reason.

Their checkpoints do not record which cameras they were trained on (their LeRobot-data path trains on one
view or two, with the same weight shapes), so `--cameras` says it; without it, two views are assumed, as in
their release, and the converter says so (docs/paper_to_code.md, "The converter and the authors'
revisions").
"""

import argparse
import json
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from safetensors.torch import load_file

from ..checkpoint import resolve_checkpoint_dir
from ..configuration_simvla import SimVLAConfig
from ..modeling_simvla import SimVLAPolicy
from .conversion import head_fields, land_and_save, renamed
from .convert_simvla2 import convert as convert_simvla2

DEFAULT_VLM = "HuggingFaceTB/SmolVLM-500M-Instruct"
# upstream prefix -> ours; every upstream key must match one of these or be listed in DROPPED
KEY_MAP = [
    ("vlm.model.", "model.vlm.model."),
    ("transformer.vlm_proj.", "model.head.context_proj."),
    ("transformer.", "model.head."),
]
DROPPED = {"vlm.lm_head.weight"}  # the LM head is never used: Z_t is the LM's last hidden state
# LeRobot's LIBERO camera keys by short name: the agentview and the wrist camera
LIBERO_CAMERAS = {"image": "observation.images.image", "image2": "observation.images.image2"}
TWO_VIEWS = list(LIBERO_CAMERAS.values())  # the release's and the authors' shipped scripts' layout
STATS_FORMATS = (
    "the authors' norm_stats JSON {'norm_stats': {'state': …, 'actions': …}} (their "
    "norm_stats/libero_norm.json) or a LeRobot dataset's meta/stats.json holding both 'observation.state' "
    "and 'action'"
)
LIBERO_FEATURES = {  # what LeRobot's LIBERO env + LiberoProcessorStep deliver
    "input": {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    },
    "output": {"action": PolicyFeature(FeatureType.ACTION, (7,))},
}


def upstream_config_to_ours(
    up: dict, vlm: str, device: str = "cpu", cameras: list[str] = TWO_VIEWS
) -> SimVLAConfig:
    """Map the upstream config.json onto SimVLAConfig with the authors' inference settings; refuse the
    rest. `cameras` fill the view slots in order; an env camera left out (image2 of a single-view
    checkpoint) stays an input feature the VLM never reads, so LIBERO's two-camera observation is taken."""
    if up.get("model_type") != "smolvlm_vla":
        raise ValueError(f"model_type {up.get('model_type')!r} is not the authors' 'smolvlm_vla' checkpoint")
    if up.get("use_adaln"):
        raise ValueError(
            "use_adaln=true: the upstream AdaLN head differs from ours (its zero-init bug and layout); "
            "only the concat head converts exactly"
        )
    if up.get("action_mode") != "libero_joint":
        raise ValueError(
            f"action_mode {up.get('action_mode')!r}: only the LIBERO action space (7-d action, 8-d "
            "state) is released upstream and supported here"
        )
    if up.get("dim_time", 32) % 2:
        raise ValueError(f"dim_time {up['dim_time']} must be even (cos/sin halves)")
    slots = up.get("num_views", 3)
    if len(cameras) > slots:
        raise ValueError(
            f"--cameras gives {len(cameras)} cameras, but the checkpoint's model has num_views={slots} view "
            f"slots: give at most {slots}"
        )
    return SimVLAConfig(
        device=device,
        vlm_model_name=vlm,
        load_vlm_weights=False,
        input_features=dict(LIBERO_FEATURES["input"]),
        output_features=dict(LIBERO_FEATURES["output"]),
        # the authors' model leaves the slots its image_mask marks empty out of the sequence (the cameras
        # fill the first slots), so these cameras alone are the views it saw
        camera_keys=list(cameras),
        **head_fields(up),
        chunk_size=up.get("num_actions", 10),
        image_size=up.get("image_size", 384),
        conditioning="concat",
        # the authors' preprocessing and inference (docs/paper_to_code.md)
        mask_padding=False,
        tokenizer_padding_side="right",  # their processor pads right (padding="max_length", 50, truncation)
        normalization_eps=1e-6,
        num_inference_steps=10,
        n_action_steps=5,
        resize_interpolation="bilinear",
        authors_resize_via=224,  # their LIBERO client resizes to 224, their server to image_size
        action_target_offset=1,
    )


def parse_cameras(spec: str) -> list[str]:
    """`--cameras image,image2`: LIBERO's short names or full keys, in view-slot order."""
    cameras = [LIBERO_CAMERAS.get(c.strip(), c.strip()) for c in spec.split(",")]
    unknown = [c for c in cameras if c not in TWO_VIEWS]
    twice = len(set(cameras)) < len(cameras)
    if unknown or twice:
        raise ValueError(
            f"--cameras {spec!r}: {f'unknown camera(s) {unknown}' if unknown else 'a camera given twice'}. "
            f"Give LIBERO's cameras in view-slot order, by short name ({', '.join(LIBERO_CAMERAS)}) or key "
            f"({', '.join(TWO_VIEWS)}): --cameras image for a single-view checkpoint, --cameras image,image2 "
            "for a two-view one"
        )
    return cameras


def read_stats(path: Path) -> dict[str, dict[str, torch.Tensor]]:
    """State and action stats from either format the authors' code normalises with, told apart by their
    keys: their norm_stats JSON, or the meta/stats.json of the LeRobot dataset they trained on."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--norm-stats {path} cannot be read as JSON ({e}): expected {STATS_FORMATS}") from e
    data = data if isinstance(data, dict) else {}
    authors = data.get("norm_stats")
    if isinstance(authors, dict) and {"state", "actions"} <= authors.keys():
        state, action = authors["state"], authors["actions"]
    elif {"observation.state", "action"} <= data.keys():
        state, action = data["observation.state"], data["action"]
    else:
        raise ValueError(
            f"{path} is not a stats file the converter takes (top-level keys {sorted(data)[:8]}): expected "
            f"{STATS_FORMATS}"
        )

    def pick(s):
        return {k: torch.tensor(s[k], dtype=torch.float32) for k in ("mean", "std", "q01", "q99") if k in s}

    return {"observation.state": pick(state), "action": pick(action)}


def convert(
    checkpoint: str, norm_stats: str, out_dir: str, vlm: str = DEFAULT_VLM, cameras: str | None = None
) -> Path:
    """`cameras`: `--cameras` (e.g. "image"); None assumes the release's two views and says so."""
    src = resolve_checkpoint_dir(checkpoint)
    if Path(out_dir).resolve() == src.resolve():
        raise ValueError(f"--out {out_dir} is the authors' checkpoint itself: choose a new directory")
    views = TWO_VIEWS if cameras is None else parse_cameras(cameras)
    stats = read_stats(Path(norm_stats))
    config = upstream_config_to_ours(json.loads((src / "config.json").read_text()), vlm, cameras=views)
    if cameras is None:
        print(
            "assumed two views (image, image2), as in the authors' release: their checkpoints do not record "
            "their camera mode; convert a single-view one with --cameras image"
        )
    policy = SimVLAPolicy(config)  # VLM architecture + tokenizer from `vlm`; weights come from the checkpoint
    weights = renamed(load_file(src / "model.safetensors"), KEY_MAP, DROPPED)
    return land_and_save(policy, weights, src / "model.safetensors", stats, out_dir)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description="Convert an authors' SimVLA LIBERO checkpoint, or a SimVLA 2.0 one, for lerobot-eval."
    )
    parser.add_argument("checkpoint", help="upstream checkpoint dir or hub id, e.g. YuankaiLuo/SimVLA-LIBERO")
    parser.add_argument(
        "--norm-stats",
        help="the authors' norm_stats/libero_norm.json, or the training dataset's meta/stats.json (SimVLA: "
        "required; SimVLA 2.0: default, the norm_stats.json beside its model.safetensors)",
    )
    parser.add_argument(
        "--cameras",
        help="cameras in view-slot order, e.g. 'image' (single view) or 'image,image2' (SimVLA 2.0: any "
        "camera keys; default from its action space)",
    )
    parser.add_argument("--out", required=True, help="output directory (a lerobot_policy_simvla checkpoint)")
    parser.add_argument("--vlm", default=DEFAULT_VLM, help="VLM config + tokenizer source (hub id or dir)")
    parser.add_argument("--vision", help="SimVLA 2.0: the SigLIP tower's source in place of its config's")
    parser.add_argument("--tokenizer", help="SimVLA 2.0: the tokenizer's source in place of its config's")
    parser.add_argument(
        "--text-mask", action="store_true", help="SimVLA 2.0: it was trained with TEXT_ATTN_MASK=1"
    )
    args = parser.parse_args(argv)
    src = resolve_checkpoint_dir(args.checkpoint)
    if json.loads((src / "config.json").read_text()).get("model_type") == "simvla2":
        if Path(args.out).resolve() == src.resolve():
            raise ValueError(f"--out {args.out} is the authors' checkpoint itself: choose a new directory")
        cameras = args.cameras and [
            c if c.startswith("observation.") else f"observation.images.{c}" for c in args.cameras.split(",")
        ]
        out = convert_simvla2(
            src, args.out, args.norm_stats, args.vision, args.tokenizer, cameras, args.text_mask
        )
        print(f"wrote {out} (type simvla2)")
        return
    if args.norm_stats is None:
        parser.error("--norm-stats is required for a SimVLA checkpoint")
    out = convert(args.checkpoint, args.norm_stats, args.out, args.vlm, args.cameras)
    print(
        f"wrote {out}\nevaluate: lerobot-eval --policy.path={out} --env.type=libero --env.task=libero_spatial"
    )


if __name__ == "__main__":
    main()
