"""Every check of what a user gives SimVLA, in one place; each failure names the problem and the fix
(docs/reliability.md lists them all, with their messages).

Entry points:
  check_config        every field, by what it declares it accepts (config_fields.py), when a config is built
  check_features      the dataset's or env's features, when a policy is built
  check_batch         a batch's structure, once per layout; check_values, its values, every batch
  check_same_model    what a loaded checkpoint's config may not change
  check_stats         normalisation stats, wherever processors are built (processor_simvla runs it on a
                      checkpoint's files before LeRobot's loader does: check_saved_processors)
  check_weight_names  a checkpoint's weights against the model (checkpoint.load_weights)

What a batch *is* (its keys, shapes, dtypes and device, `batch_layout`) is checked on the host once per
layout (`check_batch`): an episode sends the same layout every chunk. What its values are (NaN, the pixel
range) is computed on the device and read back once per batch (`check_values`), so a GPU stalls once per
chunk, not once per check. An instruction is checked when it is first tokenised (`check_tasks`,
`instruction_text`).
"""

import logging
from dataclasses import fields

import torch
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
from torch import Tensor

logger = logging.getLogger(__name__)
PIXEL_TOLERANCE = 1e-3  # resampling may overshoot [0, 1] by rounding; 0-255 pixels are far outside


# --- the config ------------------------------------------------------------------------------------------
FLOAT16 = (
    "dtype='float16' is not a policy precision: fp16 trains with a loss scaler, which only accelerate "
    "provides. Keep --policy.dtype=auto and open accelerate's fp16 autocast, which the policy honours: "
    "--accelerator.mixed_precision=fp16 on LeRobot main, `accelerate launch --mixed_precision fp16` on 0.6.1"
)


def broken_rule_between_fields(c) -> str | None:
    """The first rule between fields that `c` breaks, as its message; None if it breaks none."""
    hidden, _, heads = c.head_dims
    lacks = sorted({"VISUAL", "STATE", "ACTION"} - set(c.normalization_mapping))
    horizon = c.rtc_config.execution_horizon if c.rtc_enabled else 0  # Real-Time Chunking's
    rules = {  # message: broken?
        f"n_obs_steps={c.n_obs_steps} is invalid: SimVLA conditions on one observation o_t (§3.1), so it "
        "must be 1": c.n_obs_steps != 1,
        f"n_action_steps={c.n_action_steps} is invalid: at most chunk_size={c.chunk_size}": (
            c.n_action_steps > c.chunk_size
        ),
        f"head_hidden_size={hidden} is invalid: not divisible by head_num_heads={heads}; set "
        "--policy.head_hidden_size / --policy.head_num_heads so it is": hidden % heads != 0,
        f"head_max_len={c.head_max_len} is invalid: the head's sequence holds chunk_size={c.chunk_size} "
        "action tokens plus the VLM tokens, so it must exceed chunk_size": c.head_max_len <= c.chunk_size,
        "prefix_cache=True is invalid here: it only applies to conditioning='concat'": (
            c.prefix_cache and c.conditioning != "concat"
        ),
        f"normalization_mapping={c.normalization_mapping} is invalid: it lacks {lacks} (give every feature "
        "type a mode; IDENTITY turns normalization off on purpose)": bool(lacks),
        "cuda_graph and compile_model are alternatives: pick one (torch.compile with mode='reduce-overhead' "
        "would capture CUDA graphs itself)": c.cuda_graph and c.compile_model,
        "runtime='onnxruntime' runs the exported fp32 (or int8) graphs, so torch's fast paths do not apply: "
        "leave --policy.compile_model, --policy.cuda_graph and --policy.inference_bf16 off": (
            c.runtime == "onnxruntime" and (c.compile_model or c.cuda_graph or c.inference_bf16)
        ),
        f"RTC execution_horizon={horizon} exceeds chunk_size={c.chunk_size}: the previous chunk's leftover "
        f"is cut to the horizon and must fit in one chunk; set --inference.rtc.execution_horizon="
        f"{c.chunk_size} or less": horizon > c.chunk_size,
        "cuda_graph=True cannot run with Real-Time Chunking (the graphed Euler step has no RTC guidance, and "
        "it is unverified without a GPU): leave --policy.cuda_graph off, or use --inference.type=sync": (
            c.cuda_graph and c.rtc_enabled
        ),
        "runtime='onnxruntime' cannot run Real-Time Chunking: RTC's guidance differentiates through the head "
        "(autograd), which the exported graphs do not have: use --inference.type=sync, or "
        "--policy.runtime=torch": c.runtime == "onnxruntime" and c.rtc_config is not None,
    }
    return next((message for message, broken in rules.items() if broken), None)


def check_config(c) -> None:
    """Every field of a SimVLAConfig, by what its metadata accepts, then the rules between fields: when a
    config is built, and again when lerobot-rollout sets Real-Time Chunking's rtc_config on a loaded policy.
    A bad flag fails before any model is built, naming the field, the value and what is accepted."""
    if c.dtype == "float16":
        raise ValueError(FLOAT16)
    for f in fields(c):
        accepts = f.metadata.get("accepts")
        if accepts is not None and not accepts(getattr(c, f.name)):
            raise ValueError(f"{f.name}={getattr(c, f.name)!r} is invalid: expected {accepts.expected}")
    broken = broken_rule_between_fields(c)
    if broken:
        raise ValueError(broken)


def check_features(c) -> None:
    """The input and output features (the dataset's or env's) give SimVLA what it needs; the message names
    what is missing and how to fix it."""
    visual = [k for k in c.image_features if k not in c.empty_camera_keys]
    if not visual:
        raise ValueError(
            "SimVLA needs at least one camera (a VISUAL input feature); the dataset/env has none"
        )
    for cam in c.cameras:
        if cam not in visual:
            raise ValueError(
                f"camera_keys lists {cam!r}, which is not a camera input feature; available: "
                f"{visual}. Fix --policy.camera_keys or map names with --rename_map"
            )
    if c.state_key not in c.input_features:
        states = [k for k, ft in c.input_features.items() if ft.type is FeatureType.STATE]
        raise ValueError(
            f"state feature {c.state_key!r} not found in input features (state features: {states}). "
            "For datasets with several state/action keys (e.g. Galaxea) first run `simvla-merge-keys`, "
            "or set --policy.state_key"
        )
    if "action" not in c.output_features:
        raise ValueError(
            f"SimVLA predicts the feature 'action'; output features are {list(c.output_features)}."
            " Merge per-key actions with `simvla-merge-keys`"
        )
    if c.action_layout is not None and sum(d for _, d in c.action_layout) != c.action_dim:
        raise ValueError(f"action_layout {c.action_layout} does not add up to the action dim {c.action_dim}")
    for key in [c.state_key, "action"]:
        ft = {**c.input_features, **c.output_features}[key]
        if len(ft.shape) != 1:
            raise ValueError(f"{key} must be a 1-D vector, got shape {ft.shape}")


# --- a batch -------------------------------------------------------------------------------------------


def batch_layout(batch: dict, targets: bool) -> tuple:
    """The structure `check_batch` checks: a batch with the same layout passes it again."""
    keys = [
        (k, v.shape, v.dtype, v.device) if isinstance(v, Tensor) else (k, type(v)) for k, v in batch.items()
    ]
    return targets, tuple(keys)


def check_batch(config, batch: dict, targets: bool) -> None:
    """The batch's keys, types, shapes and device fit the policy: state (B, d_s), every camera known and
    enough of them present, images (B, 3, H, W), and with `targets` the action chunk (B, H, d_a)."""
    key = config.state_key
    if key not in batch:
        raise KeyError(f"batch has no {key!r}; keys: {sorted(batch)}")
    state = float_tensor(key, batch[key])
    if state.dim() != 2 or state.shape[1] != config.state_dim:
        raise ValueError(
            f"{key} has shape {tuple(state.shape)}, expected (B, {config.state_dim}) as in "
            "the checkpoint's input features"
        )
    check_cameras(config, batch)
    for key in [k for k in config.view_keys if k in batch]:
        image = float_tensor(key, batch[key])
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"{key} must be a float (B, 3, H, W) image in [0, 1], got {tuple(image.shape)}")
        if image.shape[0] != state.shape[0]:
            raise ValueError(f"{key} has batch size {image.shape[0]}, state has {state.shape[0]}")
    if targets:
        check_targets(config, batch, state.shape[0])
    if config.cuda_graph and state.device.type != "cuda":
        raise ValueError(
            f"cuda_graph=True needs the policy on a CUDA device, but the inputs are on {state.device}: "
            "set --policy.device=cuda or leave --policy.cuda_graph off"
        )


def check_cameras(config, batch: dict) -> None:
    """Every camera key of the batch is one the policy knows, and enough of its cameras are present."""
    known = config.image_features  # every camera input feature, used by the policy or not
    cameras_given = [k for k in batch if k.startswith("observation.image") and not k.endswith("_is_pad")]
    unknown = sorted(k for k in cameras_given if k not in known)
    if unknown:
        raise KeyError(
            f"unknown camera(s) {unknown}: this policy was trained with {sorted(known)}. Map names "
            'with --rename_map=\'{"<env key>": "<policy key>"}\' or drop the extra camera'
        )
    cameras = config.cameras
    missing = [c for c in cameras if c not in batch]
    if len(missing) > config.empty_cameras or len(missing) == len(cameras):
        given = sorted(k for k in batch if k.startswith("observation.image"))
        allow = (
            "at least one camera must be present"
            if len(missing) == len(cameras)
            else f"or train with --policy.empty_cameras={len(missing)} to let that many cameras be missing"
        )
        raise KeyError(
            f"camera(s) {missing} expected by the policy are missing from the observation (cameras "
            f'present: {given}). Map names with --rename_map=\'{{"<env key>": "{missing[0]}"}}\', {allow}'
        )


def check_targets(config, batch: dict, batch_size: int) -> None:
    """The training target: the normalised action chunk (B, H, d_a) and its padding flags (B, H) or none."""
    if "action" not in batch:
        raise KeyError(f"batch has no 'action' (the training target); keys: {sorted(batch)}")
    actions = float_tensor("action", batch["action"])
    expected = (batch_size, config.chunk_size, config.action_dim)
    if tuple(actions.shape) != expected:
        raise ValueError(
            f"batch['action'] has shape {tuple(actions.shape)}, expected {expected} = (batch size of the "
            "observation, chunk_size, action dim of the checkpoint's features)"
        )
    is_pad = batch.get("action_is_pad")
    if is_pad is not None and (not isinstance(is_pad, Tensor) or tuple(is_pad.shape) != expected[:2]):
        shape = tuple(is_pad.shape) if isinstance(is_pad, Tensor) else type(is_pad).__name__
        raise ValueError(
            f"batch['action_is_pad'] has shape {shape}, expected {expected[:2]} = (batch, "
            "chunk_size): one flag per action of the chunk, True past the episode end"
        )


def check_values(values: dict[str, Tensor], images: dict[str, Tensor]) -> None:
    """No NaN or inf in any tensor, images in [0, 1]: one device-side result, read on the host once."""
    checks = [~torch.isfinite(x).all() for x in [*values.values(), *images.values()]]
    checks += [(x.amin() < -PIXEL_TOLERANCE) | (x.amax() > 1 + PIXEL_TOLERANCE) for x in images.values()]
    if not torch.stack(checks).any():  # the one host sync
        return
    for name, x in {**values, **images}.items():  # something is wrong: find it (more syncs, but only now)
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf; check the sensor data / dataset frames")
    for name, img in images.items():
        lo, hi = img.aminmax()
        if lo < -PIXEL_TOLERANCE or hi > 1 + PIXEL_TOLERANCE:
            raise ValueError(
                f"{name} has values in [{lo:.3g}, {hi:.3g}], expected [0, 1]: divide 0-255 pixels by 255; "
                "normalisation happens inside the policy (LeRobot's processors deliver [0, 1])"
            )


def check_noise(noise, shape: tuple[int, ...]) -> None:
    if not isinstance(noise, Tensor) or tuple(noise.shape) != shape or not noise.is_floating_point():
        got = f"{tuple(noise.shape)} {noise.dtype}" if isinstance(noise, Tensor) else type(noise).__name__
        raise ValueError(
            f"noise is {got}, expected a float tensor of shape {shape} = (batch, chunk_size, "
            "action_dim): one standard-normal sample per action of the chunk"
        )


def check_tasks(config, tasks, batch_size: int) -> list[str]:
    """One instruction string per sample (a single string is every sample's; none is default_task's)."""
    if tasks is None and config.default_task:
        tasks = config.default_task
    if tasks is None:
        raise KeyError(
            "batch has no 'task' (the instruction); LeRobot datasets and envs provide it, or set "
            "--policy.default_task"
        )
    if isinstance(tasks, str):
        tasks = [tasks] * batch_size
    if len(tasks) != batch_size:
        raise ValueError(f"got {len(tasks)} task strings for a batch of {batch_size}")
    not_text = next((i for i, t in enumerate(tasks) if not isinstance(t, str)), None)
    if not_text is not None:
        raise ValueError(
            f"task[{not_text}] is {tasks[not_text]!r}, not a string: every sample needs its instruction "
            "(for samples that have none, pass --policy.default_task's text in their place)"
        )
    return list(tasks)


def instruction_text(config, task: str) -> str:
    """The text of a task string the VLM reads: its `task_segment` ('@'-separated), else default_task."""
    segments = task.split("@")
    if config.task_segment is not None and not -len(segments) <= config.task_segment < len(segments):
        raise ValueError(
            f"task_segment={config.task_segment} is out of range for task {task!r}, which has "
            f"{len(segments)} '@'-separated segment(s): use e.g. -1 for the last"
        )
    text = task if config.task_segment is None else segments[config.task_segment]
    if not text.strip() and config.default_task:
        text = config.default_task
    if not text.strip():
        raise ValueError(
            f"empty instruction (task={task!r}); SimVLA is language-conditioned: give the "
            "dataset/env an instruction or set --policy.default_task"
        )
    return text


def float_tensor(name: str, x) -> Tensor:
    """A float tensor (the model casts it to float32); else an error. Its values: `check_values`."""
    if not isinstance(x, Tensor):
        raise ValueError(
            f"{name} is a {type(x).__name__}, not a torch.Tensor: send observations through the policy's "
            "preprocessor (lerobot.policies.factory.make_pre_post_processors): it converts and batches them"
        )
    if not x.is_floating_point():
        how = (
            "images as float (B, 3, H, W) in [0, 1]; from uint8 (B, H, W, 3) frames that is "
            "frames.permute(0, 3, 1, 2).float() / 255 (LeRobot's datasets and env observation processing "
            "do it; the saved preprocessor does not)"
            if x.dtype == torch.uint8
            else "convert it to float32"
        )
        raise ValueError(f"{name} has dtype {x.dtype}; SimVLA takes float tensors: {how}")
    return x


# --- a checkpoint's files -------------------------------------------------------------------------------
def check_same_model(config, saved, fine_tune: bool) -> None:
    """What a loaded checkpoint cannot change: its backbone (its weights are in the checkpoint) and, except
    in a fine-tune, its chunk_size (the context's position embeddings follow the H action positions)."""
    if config.vlm_model_name != saved.vlm_model_name:
        raise ValueError(
            f"vlm_model_name={config.vlm_model_name!r}, but this checkpoint's VLM is "
            f"{saved.vlm_model_name!r} (its weights are in the checkpoint): drop --policy.vlm_model_name, or "
            "train another backbone from scratch with --policy.type=simvla"
        )
    if not fine_tune and config.chunk_size != saved.chunk_size:
        raise ValueError(
            f"chunk_size={config.chunk_size}, but this checkpoint was trained with {saved.chunk_size}: its "
            "position embeddings fit that horizon. Change --policy.n_action_steps instead, or fine-tune "
            "with lerobot-train --policy.path=<checkpoint> --policy.chunk_size=N"
        )


FIX_SAVED_STATS = "re-save the processors from the dataset's stats"
FIX_DATASET_STATS = "recompute the dataset stats"
FIX_CONSTANT_STATE = "drop those dims from the state, or use IDENTITY"
REQUIRED_STATS = {
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
}


def check_stats(
    features: dict[str, PolicyFeature], norm_map: dict, stats: dict | None, source: str = ""
) -> None:
    """Every feature with a non-identity normalization needs finite stats of the feature's shape; a negative
    spread is corrupt, and a constant state dimension would blow up at eval (a constant action is fine).
    `source` names where the stats came from (a saved processor file) in the messages. Each message says
    the file, the feature and the fix first; a list of dims, which can be long, comes last."""
    where = f"{source}: " if source else ""  # pragma: no mutate (message text)
    fix = FIX_SAVED_STATS if source else FIX_DATASET_STATS  # pragma: no mutate (message text)
    for key, ft in features.items():
        mode = NormalizationMode(norm_map.get(ft.type.value, NormalizationMode.IDENTITY))
        if mode is NormalizationMode.IDENTITY:
            continue
        names = REQUIRED_STATS[mode]
        entry = (stats or {}).get(key)
        if entry is None or any(n not in entry for n in names):
            missing = f"{where}normalization stats {names} for {key!r} ({mode.value}) are missing"
            identity = f"--policy.normalization_mapping to IDENTITY for {ft.type.value} on purpose"
            if source:
                raise ValueError(f"{missing}: {FIX_SAVED_STATS}, or set {identity}")
            raise ValueError(
                f"{missing}. Train from a LeRobot dataset (its meta/stats.json), load a checkpoint whose "
                f"processors hold them, or set {identity}"
            )
        # in float32, as LeRobot's (un)normalizer holds them: a std of 1e39 is finite in float64 only
        lo, hi = (torch.as_tensor(entry[n], dtype=torch.float32) for n in names)
        if lo.shape != ft.shape or hi.shape != ft.shape:
            raise ValueError(
                f"{where}stats for {key!r} have shape {tuple(lo.shape)}, the feature has {ft.shape}: {fix}"
            )
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ValueError(f"{where}stats for {key!r} contain NaN or inf: {fix}")
        spread = hi if mode is NormalizationMode.MEAN_STD else hi - lo
        if (spread < 0).any():
            kind = "std" if names[1] == "std" else "range"
            raise ValueError(
                f"{where}stats for {key!r} have a negative {kind}, so they are corrupt: {fix} (negative in "
                f"dims {(spread < 0).nonzero().flatten().tolist()})"
            )
        constant = (spread == 0).nonzero().flatten().tolist()
        if constant and ft.type is FeatureType.STATE:
            raise ValueError(
                f"{where}stats for {key!r} have zero spread: {FIX_CONSTANT_STATE} (any eval value off the "
                f"training constant would be divided by ~eps; zero spread in dims {constant})"
            )
        if constant and not source:  # said once, of the dataset: each checked step re-checks a saved copy
            # an action dim that never moved (e.g. a scripted expert's rotation): output as the constant
            logger.warning("constant action dims %s of %r: the policy outputs that constant", constant, key)


def check_weight_names(missing, unexpected, source: str, strict: bool = True) -> None:
    """Missing or unexpected state-dict entries: an error (strict) or a warning."""
    if missing or unexpected:
        msg = (
            f"{source}: {len(missing)} missing weights {sorted(missing)[:10]}, {len(unexpected)} unexpected "
            f"weights {sorted(unexpected)[:10]}"
        )
        if strict:
            raise ValueError(
                msg + " — the checkpoint does not match this config (pass strict=False to load anyway)"
            )
        logger.warning(msg)
