"""`--policy.runtime=onnxruntime`: the policy's tensors-to-actions function run by ONNX Runtime, on the two
graphs `simvla-export` writes into a checkpoint's onnx/ folder.

    encoder.onnx    what `SimVLA.observe` computes: views + instruction ids + state → the head's context
    velocity.onnx   one Euler step's velocity, v(context, x_t, t), which `SimVLA.sample_actions`'s loop calls

Everything before (the batch checks, the tokenizer, the authors' pixel path, the noise) and after (the action
queue, the processors) is the torch policy's own, and so are the Euler loop and its times: only
`SimVLAPolicy.sample_actions` is replaced, by `OnnxChunk`. The views are resized here, by the torch path's
own function, and normalised inside the graph. The manifest records what the graphs bake in (the weights'
hash, the config fields of GRAPH_FIELDS), so an export that no longer matches its checkpoint is refused.
"""

import hashlib
import json
import logging
import shutil
from pathlib import Path

import torch
from torch import Tensor

from .vlm import views_to_pixels

logger = logging.getLogger(__name__)
EXPORT_DIR, MANIFEST = "onnx", "manifest.json"
INSTALL = "pip install 'lerobot_policy_simvla[onnx]'"
# Config fields the graphs bake in that a loaded checkpoint's config could change without its weights.
GRAPH_FIELDS = (
    "type",
    "cameras",
    "empty_cameras",
    "image_size",
    "image_mean",
    "image_std",
    "tokenizer_max_length",
    "mask_padding",
    "conditioning",
    "prefix_cache",
    "num_inference_steps",
    "chunk_size",
)
NO_NORMALISATION = torch.zeros(1, 1, 3, 1, 1), torch.ones(1, 1, 3, 1, 1)  # views_to_pixels: resize only


def weights_digest(state_dict: dict[str, Tensor]) -> str:
    """sha256 of every tensor's name, dtype, shape and bytes: the weights an export was made from."""
    digest = hashlib.sha256()
    for name, tensor in sorted(state_dict.items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def graph_config(config) -> dict:
    """The values of GRAPH_FIELDS, as JSON writes them (tuples as lists)."""
    return json.loads(json.dumps({name: getattr(config, name) for name in GRAPH_FIELDS}))


def encoder_feed(inputs, config) -> dict[str, Tensor]:
    """The encoder graph's inputs, by name, from the model's (`ModelInputs`): the cameras' views resized to
    image_size, in [0, 1] (a missing camera as a black view, which its image_mask hides as the torch path
    hides its slot), the masks the torch path has (image_mask only with empty_cameras, text_mask only with
    mask_padding), the instruction ids and the state."""
    cameras = inputs.views[: len(config.cameras)]
    like = next(v for v in cameras if v is not None)
    views = [like.new_zeros(like.shape) if v is None else v for v in cameras]
    feed = {
        "views": views_to_pixels(views, config, *NO_NORMALISATION),
        "input_ids": inputs.input_ids,
        "state": inputs.state,
    }
    masks = {"image_mask": inputs.image_mask, "text_mask": inputs.text_mask}
    return feed | {name: mask for name, mask in masks.items() if mask is not None}


def parity(onnx_chunk: Tensor, torch_chunk: Tensor) -> tuple[float, float]:
    """(max |onnx − torch|, the bound it must stay within: 1e-4 × max(1, max |torch|))."""
    diff = (onnx_chunk.float() - torch_chunk.float()).abs().max().item()
    return diff, 1e-4 * max(1.0, torch_chunk.abs().max().item())


def import_onnxruntime():
    try:
        import onnxruntime
    except ImportError as e:
        raise ImportError(
            f"runtime='onnxruntime' needs onnxruntime: {INSTALL} (onnxruntime-gpu for the CUDA provider), "
            "then export the checkpoint with `simvla-export <checkpoint>`"
        ) from e
    return onnxruntime


def read_manifest(checkpoint: Path) -> dict:
    file = checkpoint / EXPORT_DIR / MANIFEST
    if not file.is_file():
        raise FileNotFoundError(
            f"runtime='onnxruntime' runs the ONNX graphs of an exported checkpoint, and {checkpoint} has no "
            f"{EXPORT_DIR}/{MANIFEST}: run `simvla-export {checkpoint}` ({INSTALL}), or drop "
            "--policy.runtime=onnxruntime"
        )
    return json.loads(file.read_text())


def check_export(manifest: dict, policy, checkpoint: Path) -> None:
    """The export is of this checkpoint's weights and config; else the first difference, and the fix."""
    fix = f"export it again with `simvla-export {checkpoint}`"
    saved, now = manifest["graph_config"], graph_config(policy.config)
    changed = [name for name in GRAPH_FIELDS if saved.get(name) != now[name]]
    if changed:
        name = changed[0]
        raise ValueError(
            f"the ONNX export in {checkpoint / EXPORT_DIR} was made with {name}={saved.get(name)!r}, but the "
            f"policy has {name}={now[name]!r}: drop the --policy.{name} override, or {fix}"
        )
    if manifest["weights_sha256"] != weights_digest(policy.state_dict()):
        raise ValueError(
            f"the ONNX export in {checkpoint / EXPORT_DIR} is stale: it was made from other weights than "
            f"{checkpoint}'s model.safetensors (trained or fine-tuned since?): {fix}"
        )


def providers(onnxruntime, device: str) -> list[str]:
    """The CUDA provider where the policy's device is CUDA and onnxruntime-gpu has it; else the CPU's."""
    if torch.device(device).type == "cuda":
        if "CUDAExecutionProvider" in onnxruntime.get_available_providers():
            return ["CUDAExecutionProvider", "CPUExecutionProvider"]
        logger.warning(
            "policy.device=%s, but this onnxruntime has no CUDA provider (pip install onnxruntime-gpu): the "
            "ONNX graphs run on the CPU",
            device,
        )
    return ["CPUExecutionProvider"]


class OnnxChunk:
    """`SimVLAPolicy.sample_actions` under runtime='onnxruntime': (ModelInputs, noise) → normalised chunk, by
    the encoder graph once, then the model's own Euler loop (SimVLA.sample_actions) on the velocity graph."""

    def __init__(self, checkpoint: Path, policy):
        onnxruntime = import_onnxruntime()
        self.manifest = read_manifest(checkpoint)
        check_export(self.manifest, policy, checkpoint)
        self.directory, self.config, self.model = checkpoint / EXPORT_DIR, policy.config, policy.model
        chosen = providers(onnxruntime, policy.config.device)
        self.encoder, self.step = (
            onnxruntime.InferenceSession(str(self.directory / self.manifest["graphs"][g]), providers=chosen)
            for g in ("encoder", "velocity")
        )
        self.context_names = [o.name for o in self.encoder.get_outputs()]
        logger.info("SimVLA runs %s on %s", ", ".join(self.manifest["graphs"].values()), chosen[0])

    def __call__(self, inputs, noise: Tensor) -> Tensor:
        return self.model.sample_actions(inputs, noise.float(), observe=self.observe, velocity=self.velocity)

    def observe(self, inputs) -> dict:
        feed = {name: x.cpu().numpy() for name, x in encoder_feed(inputs, self.config).items()}
        return dict(zip(self.context_names, self.encoder.run(self.context_names, feed), strict=True))

    def velocity(self, context: dict, x: Tensor, t: Tensor) -> Tensor:
        (v,) = self.step.run(None, {"x": x.cpu().numpy(), "t": t.cpu().numpy(), **context})
        return torch.from_numpy(v).to(x.device)

    def copy_to(self, checkpoint: Path) -> None:
        """Into a checkpoint the policy saves (a hub push saves one first): the graphs it runs."""
        if (checkpoint / EXPORT_DIR).resolve() != self.directory.resolve():
            shutil.copytree(self.directory, checkpoint / EXPORT_DIR, dirs_exist_ok=True)


def runtime_not_loaded(*args, **kwargs):
    """`sample_actions` of a runtime='onnxruntime' policy built without a checkpoint to read graphs from."""
    raise ValueError(
        "runtime='onnxruntime' runs the ONNX graphs `simvla-export` wrote into a checkpoint, and this policy "
        "was built without one: load it with SimVLAPolicy.from_pretrained (--policy.path=<checkpoint>), or "
        "use runtime='torch'"
    )
