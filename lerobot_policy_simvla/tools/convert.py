"""Convert the authors' released checkpoint (YuankaiLuo/SimVLA-LIBERO) into a lerobot_policy_simvla
checkpoint.

Upstream keeps the norm stats in a separate JSON and rebuilds preprocessing in its serving script; both are
common sources of silent 0 % success. The converted checkpoint carries the stats inside its processors and
the authors' inference settings in its config, so `lerobot-eval --policy.path=<out> --env.type=libero` runs
it as the authors did. Anything our model cannot express exactly is refused with the reason.
"""

import argparse
import json
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from safetensors.torch import load_file

from ..checkpoint import resolve_checkpoint_dir
from ..checks import check_weight_names
from ..configuration_simvla import SimVLAConfig
from ..modeling_simvla import SimVLAPolicy
from ..processor_simvla import make_simvla_pre_post_processors

DEFAULT_VLM = "HuggingFaceTB/SmolVLM-500M-Instruct"
# upstream prefix -> ours; every upstream key must match one of these or be listed in DROPPED
KEY_MAP = [
    ("vlm.model.", "model.vlm.model."),
    ("transformer.vlm_proj.", "model.head.context_proj."),
    ("transformer.", "model.head."),
]
DROPPED = {"vlm.lm_head.weight"}  # the LM head is never used: Z_t is the LM's last hidden state
LIBERO_FEATURES = {  # what LeRobot's LIBERO env + LiberoProcessorStep deliver
    "input": {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    },
    "output": {"action": PolicyFeature(FeatureType.ACTION, (7,))},
}


def upstream_config_to_ours(up: dict, vlm: str, device: str = "cpu") -> SimVLAConfig:
    """Map the upstream config.json onto SimVLAConfig with the authors' inference settings; refuse the
    rest."""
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
    return SimVLAConfig(
        device=device,
        vlm_model_name=vlm,
        load_vlm_weights=False,
        input_features=dict(LIBERO_FEATURES["input"]),
        output_features=dict(LIBERO_FEATURES["output"]),
        head_hidden_size=up["hidden_size"],
        head_depth=up["depth"],
        head_num_heads=up["num_heads"],
        head_mlp_ratio=up.get("mlp_ratio", 4.0),
        head_time_dim=up.get("dim_time", 32),
        head_max_len=up.get("max_len_seq", 512),
        chunk_size=up.get("num_actions", 10),
        image_size=up.get("image_size", 384),
        conditioning="concat",
        # the authors' preprocessing and inference (docs/paper_to_code.md)
        mask_padding=False,
        normalization_eps=1e-6,
        num_inference_steps=10,
        n_action_steps=5,
        resize_interpolation="bilinear",
        authors_resize_via=224,  # their LIBERO client resizes to 224, their server to image_size
        action_target_offset=1,
    )


def convert_state_dict(upstream: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    ours = {}
    for key, tensor in upstream.items():
        if key in DROPPED:
            continue
        for old, new in KEY_MAP:
            if key.startswith(old):
                ours[new + key[len(old) :]] = tensor
                break
        else:
            raise ValueError(
                f"upstream weight {key!r} has no place in our model; refusing a partial conversion"
            )
    return ours


def upstream_stats(norm_json: Path) -> dict[str, dict[str, torch.Tensor]]:
    stats = json.loads(Path(norm_json).read_text()).get("norm_stats")
    if not stats or "state" not in stats or "actions" not in stats:
        raise ValueError(
            f"{norm_json} is not an upstream stats file: "
            "expected {'norm_stats': {'state': …, 'actions': …}}"
        )

    def pick(s):
        return {k: torch.tensor(s[k], dtype=torch.float32) for k in ("mean", "std", "q01", "q99") if k in s}

    return {"observation.state": pick(stats["state"]), "action": pick(stats["actions"])}


def convert(checkpoint: str, norm_stats: str, out_dir: str, vlm: str = DEFAULT_VLM) -> Path:
    src = resolve_checkpoint_dir(checkpoint)
    if Path(out_dir).resolve() == src.resolve():
        raise ValueError(f"--out {out_dir} is the authors' checkpoint itself: choose a new directory")
    config = upstream_config_to_ours(json.loads((src / "config.json").read_text()), vlm)
    stats = upstream_stats(Path(norm_stats))
    policy = SimVLAPolicy(config)  # VLM architecture + tokenizer from `vlm`; weights come from the checkpoint
    weights = convert_state_dict(load_file(src / "model.safetensors"))
    weights["training_forward_passes"] = torch.zeros((), dtype=torch.long)
    try:
        missing, unexpected = policy.load_state_dict(weights, strict=False)
    except RuntimeError as e:
        raise ValueError(f"upstream weights do not fit the configured shapes: {e}") from e
    check_weight_names(
        missing, unexpected, str(src / "model.safetensors")
    )  # every weight lands, every slot is filled
    out = Path(out_dir)
    policy.save_pretrained(out)
    pre, post = make_simvla_pre_post_processors(config, stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(
        description="Convert the authors' SimVLA-LIBERO checkpoint for lerobot-eval."
    )
    parser.add_argument("checkpoint", help="upstream checkpoint dir or hub id, e.g. YuankaiLuo/SimVLA-LIBERO")
    parser.add_argument("--norm-stats", required=True, help="upstream norm_stats/libero_norm.json")
    parser.add_argument("--out", required=True, help="output directory (a lerobot_policy_simvla checkpoint)")
    parser.add_argument("--vlm", default=DEFAULT_VLM, help="VLM config + tokenizer source (hub id or dir)")
    args = parser.parse_args(argv)
    out = convert(args.checkpoint, args.norm_stats, args.out, args.vlm)
    print(
        f"wrote {out}\nevaluate: lerobot-eval --policy.path={out} --env.type=libero --env.task=libero_spatial"
    )


if __name__ == "__main__":
    main()
