"""Convert a SimVLA 2.0 checkpoint of the authors' layout (config.json with model_type "simvla2",
model.safetensors, norm_stats.json beside them) into a `simvla2` LeRobot checkpoint that loads offline.

Their stats rules carry over, inside the processors: z-score with their std + 1e-6 (normalization_eps), and
quantile with their q99 − q01 + 1e-6 folded into the saved q99 (LeRobot divides by q99 − q01). Bridge
normalises its action with the *state* stats: its targets are absolute end-effector poses, so a converted
Bridge checkpoint predicts poses, not an env's deltas, and `simpler_widowx` refuses it
(`absolute_pose_actions`). Fractal's targets are poses too (xyz from the chunk's start, absolute rotations),
and its model reads an all-zero proprio, which the conversion folds into the weights. Their text mask
(`TEXT_ATTN_MASK=1`) is an environment variable, not saved: `--text-mask` says it. Anything our model cannot
express is refused, and every weight lands or nothing is written.
"""

import json
from pathlib import Path
from typing import NamedTuple

import torch
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
from safetensors.torch import load_file

from ..configuration_simvla2 import SimVLA2Config
from ..modeling_simvla2 import SimVLA2Policy
from .conversion import head_fields, land_and_save, renamed

KEY_MAP = [  # theirs -> ours; every key of theirs must match one
    ("vision_model.", "model.vlm.vision_model."),
    ("text_embedding.", "model.vlm.text_embedding."),
    ("transformer.vlm_proj.", "model.head.context_proj."),
    ("transformer.", "model.head."),
]
EPS = 1e-6  # models/action_hub.py


class Space(NamedTuple):
    """One of their action spaces as their servers and clients run it, with its stats rule (action_hub.py)."""

    state_dim: int
    action_dim: int
    cameras: list[str]  # the default --cameras: their checkpoints do not record them
    n_action_steps: int | None  # executed per chunk; None: the whole chunk
    steps: int  # Euler steps (their server's --flow_steps)
    action_keys: tuple[str, ...]  # the action's stats: the first of these keys in norm_stats.json
    state_from_action: bool = False  # no `state` stats: the action's
    action_from_state: bool = False  # no action stats: the state's
    zero_proprio: bool = False  # their model reads an all-zero proprio
    absolute_poses: bool = False  # its actions are poses, not an env's per-step deltas


SPACES = {
    "libero": Space(
        8, 7, ["observation.images.image", "observation.images.image2"], 5, 10, ("actions", "action")
    ),
    # absolute end-effector poses, normalised with the state's stats; their client executes the whole chunk
    "bridge": Space(
        7, 7, ["observation.images.image_0"], None, 30, (), action_from_state=True, absolute_poses=True
    ),
    # fractal_rlds.py: xyz from the chunk's start, absolute Euler angles and gripper, an all-zero proprio;
    # fractal_client.py executes 20 of the 30; the camera configs/simvla_google_robot.json names
    "fractal": Space(
        *(7, 7, ["observation.images.image"], 20, 30, ("action",)),
        state_from_action=True,
        action_from_state=True,
        zero_proprio=True,
        absolute_poses=True,
    ),
}
REFUSED = {"calvin": "its 20-d two-arm rot6d actions have no env or dataset layout here"}


def read_stats(path: Path, mode: str) -> dict[str, dict[str, torch.Tensor]]:
    """State and action stats by their space's rule (`Space`): LIBERO's action `actions` (else `action`);
    Bridge's action the state's (absolute poses); Fractal's `action`, each of the two falling back to the
    other. Sliced to the dims, as theirs."""
    data = json.loads(Path(path).read_text())
    data = data.get("norm_stats", data)
    space = SPACES[mode]
    action = next((data[k] for k in space.action_keys if k in data), None)
    state = data.get("state") or (action if space.state_from_action else None)
    action = action or (state if space.action_from_state else None)
    if state is None or action is None:
        raise ValueError(
            f"{path}: no {mode} state and action stats ('state' and one of {list(space.action_keys)}; "
            f"keys {sorted(data)[:8]})"
        )

    def pick(entry, dim):
        return {k: torch.tensor(entry[k][:dim], dtype=torch.float32) for k in ("mean", "std", "q01", "q99")}

    return {"observation.state": pick(state, space.state_dim), "action": pick(action, space.action_dim)}


def lerobot_stats(stats: dict, quantile: bool) -> dict:
    """Their epsilon in LeRobot's quantile rule: q99 + 1e-6, so q99 − q01 is their denominator."""
    return {k: s | {"q99": s["q99"] + EPS} if quantile else s for k, s in stats.items()}


def simvla2_config(up: dict, vision: str, tokenizer: str, cameras: list[str] | None, text_mask: bool):
    mode = up.get("action_mode", "bridge")
    if mode in REFUSED:
        raise ValueError(f"action_mode {mode!r} is not converted: {REFUSED[mode]}")
    if mode not in SPACES:
        raise ValueError(f"action_mode {mode!r} is unknown; their action spaces are {sorted(SPACES)}")
    space = SPACES[mode]
    cameras = cameras or space.cameras
    if len(cameras) > up.get("num_views", 3):
        raise ValueError(
            f"--cameras gives {len(cameras)} cameras; the checkpoint has {up['num_views']} slots"
        )
    size, chunk = up.get("image_size", 256), up.get("num_actions", 30)
    image = PolicyFeature(FeatureType.VISUAL, (3, size, size))
    norm = NormalizationMode.QUANTILES if up.get("use_quantile_norm") else NormalizationMode.MEAN_STD
    return SimVLA2Config(
        device="cpu",
        vlm_model_name=vision,
        tokenizer_name=tokenizer,
        load_vlm_weights=False,
        input_features=dict.fromkeys(cameras, image)
        | {"observation.state": PolicyFeature(FeatureType.STATE, (space.state_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (space.action_dim,))},
        camera_keys=list(cameras),
        num_views=up.get("num_views", 3),
        **head_fields(up),
        chunk_size=chunk,
        n_action_steps=space.n_action_steps or chunk,
        num_inference_steps=space.steps,
        image_size=size,
        mask_padding=text_mask,
        normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": norm, "ACTION": norm},
        action_target_offset=1,  # their targets are the H steps after the current one
        absolute_pose_actions=space.absolute_poses,
    )


def normalised_zero_state(stats: dict, quantile: bool) -> torch.Tensor:
    """Their normalisation (action_hub.py) of an all-zero proprio, by the state stats."""
    s = stats["observation.state"]
    if quantile:
        return -s["q01"] / (s["q99"] - s["q01"] + EPS) * 2 - 1
    return -s["mean"] / (s["std"] + EPS)


def fold_zero_proprio(weights: dict[str, torch.Tensor], config: SimVLA2Config, state: torch.Tensor) -> None:
    """Their Fractal model reads an all-zero proprio (fractal_rlds.py; fractal_client.py sends zeros), so the
    action encoder's state columns only ever see one normalised vector: their product with it moves into
    the bias and the columns become zeros. The converted policy then ignores observation.state, as theirs
    does, whatever the robot sends (a fine-tune can learn to read it)."""
    w, b = "model.head.action_encoder.weight", "model.head.action_encoder.bias"
    cols = slice(config.action_dim, config.action_dim + config.state_dim)  # its input: [action, state, time]
    weights[b] = weights[b] + weights[w][:, cols] @ state
    weights[w] = weights[w].clone()
    weights[w][:, cols] = 0


def convert(
    src: Path,
    out_dir: str,
    norm_stats: str | None = None,
    vision: str | None = None,
    tokenizer: str | None = None,
    cameras: list[str] | None = None,
    text_mask: bool = False,
) -> Path:
    up = json.loads((src / "config.json").read_text())
    mode = up.get("action_mode", "bridge")
    stats_file = Path(norm_stats) if norm_stats else src / "norm_stats.json"
    if not stats_file.is_file():
        raise FileNotFoundError(f"{stats_file} not found: pass --norm-stats (their norm_stats/<domain>.json)")
    config = simvla2_config(
        up, vision or up["siglip_model_path"], tokenizer or up["tokenizer_name"], cameras, text_mask
    )
    if cameras is None:
        print(
            f"assumed cameras {config.cameras} for action_mode {mode!r}: their checkpoints do not record them"
        )
    if up.get("use_quantile_norm") is None:
        print(
            "use_quantile_norm is not recorded (an older checkpoint): z-score assumed, as their loader does"
        )
    policy = SimVLA2Policy(config)  # the tower's architecture and the tokenizer; the weights come next
    vocab = up.get("vocab_size", 30522)
    if len(policy.instruction_tokens.tokenizer) != vocab:
        raise ValueError(
            f"the tokenizer has {len(policy.instruction_tokens.tokenizer)} tokens, the checkpoint's text "
            f"embedding {vocab} rows: give --tokenizer the one it was trained with"
        )
    quantile = config.normalization_mapping["ACTION"] is NormalizationMode.QUANTILES
    their_stats = read_stats(stats_file, mode)
    weights = renamed(load_file(src / "model.safetensors"), KEY_MAP)
    if SPACES[mode].zero_proprio:
        fold_zero_proprio(weights, config, normalised_zero_state(their_stats, quantile))
    return land_and_save(
        policy, weights, src / "model.safetensors", lerobot_stats(their_stats, quantile), out_dir
    )
