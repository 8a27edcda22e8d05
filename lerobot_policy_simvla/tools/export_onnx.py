"""`simvla-export CKPT [--out DIR] [--int8]`: a checkpoint's ONNX graphs, for `--policy.runtime=onnxruntime`.

    encoder.onnx    `SimVLA.observe`: views (resized, in [0, 1]) + instruction ids (+ masks) + state → the
                    head's context (concat: the projected VLM tokens, their mask, the state)
    velocity.onnx   the head's velocity v(context, x_t, t): one Euler step; the loop stays the model's own
                    (SimVLA.sample_actions). Against ten steps in one graph (docs/onnx_export.json): no slower
                    a chunk, a fraction of the export time

Both are traced from the policy itself (torch.onnx's dynamo exporter), so whatever backbone `observe` runs
and whatever head `step_velocity` runs export the same way; the batch is dynamic. The tokenizer, the resize
and the noise stay outside, in the policy (onnx_runtime.py). `--int8` quantises the velocity graph's weight
matmuls with ONNX Runtime's dynamic quantisation (8-bit weights, activations quantised per call); the encoder
stays fp32. The export is checked before its manifest is kept: onnx.checker, then the chunk of an example
batch against the torch policy's from the same noise (fp32: within 1e-4 × max(1, max |chunk|), or it fails).
"""

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import torch
from lerobot.policies.factory import get_policy_class
from torch import nn

from ..action_head import ObservationContext
from ..checkpoint import load_config, resolve_checkpoint_dir
from ..modeling_simvla import ModelInputs
from ..onnx_runtime import (
    EXPORT_DIR,
    MANIFEST,
    OnnxChunk,
    encoder_feed,
    graph_config,
    import_onnxruntime,
    parity,
    weights_digest,
)

GRAPHS = {"encoder": "encoder.onnx", "velocity": "velocity.onnx"}
INT8_VELOCITY = "velocity_int8.onnx"
INTEGER_MATMULS = ("MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat")
EXAMPLE_BATCH = 2  # not 1: torch.export would specialise the batch dimension to a constant 1
# The oldest torch whose exporter writes both graphs (pyproject's onnx extra): 2.7 refuses dynamic_shapes, 2.9
# guards the batch to != 1, 2.10 has no ONNX function for the invoke_subgraph node of the velocity's
# nested_compile_region (action_head.py); 2.8 was not tried.
TORCH_FLOOR = (2, 11)


def context_tensors(ctx: ObservationContext) -> dict[str, torch.Tensor]:
    """The context's tensors by name (a prefix cache's per-layer (k, v) as prefix_kv.<layer>.<0|1>)."""
    out = {}
    for f in dataclasses.fields(ctx):
        value = getattr(ctx, f.name)
        if isinstance(value, torch.Tensor):
            out[f.name] = value
        elif value is not None:
            out |= {f"{f.name}.{i}.{j}": t for i, kv in enumerate(value) for j, t in enumerate(kv)}
    return out


def context_from(names: list[str], tensors: list[torch.Tensor]) -> ObservationContext:
    """`context_tensors` inverted: the fields named, the others None."""
    values, layers = dict.fromkeys(f.name for f in dataclasses.fields(ObservationContext)), {}
    for name, tensor in zip(names, tensors, strict=True):
        field, *index = name.split(".")
        if index:
            layers.setdefault(int(index[0]), []).append(tensor)
        else:
            values[field] = tensor
    if layers:
        values["prefix_kv"] = [tuple(layers[i]) for i in sorted(layers)]
    return ObservationContext(**values)


class Encoder(nn.Module):
    """`SimVLA.observe` on the graph's inputs: the cameras' views (B, C, 3, S, S), the empty-camera slots
    after them as the torch path has them (None)."""

    def __init__(self, model, empty_slots: int):
        super().__init__()
        self.model, self.empty_slots = model, empty_slots

    def forward(self, views, input_ids, state, image_mask=None, text_mask=None):
        slots = (*views.unbind(1), *[None] * self.empty_slots)
        ctx = self.model.observe(ModelInputs(slots, image_mask, input_ids, text_mask, state))
        return tuple(context_tensors(ctx).values())


class Velocity(nn.Module):
    """`SimVLA.step_velocity`: x_t (B, H, d_a), t (B,) and the encoder's outputs (by name) → v (B, H, d_a)."""

    def __init__(self, model, names: list[str]):
        super().__init__()
        self.model, self.names = model, names

    def forward(self, x, t, context):
        return self.model.step_velocity(context_from(self.names, context), x, t)


def example_batch(config, batch_size: int = EXAMPLE_BATCH) -> dict:
    """A batch of the checkpoint's features (random views in [0, 1], its state) and an instruction."""
    g = torch.Generator().manual_seed(0)
    batch = {
        key: torch.rand(batch_size, *config.input_features[key].shape, generator=g) for key in config.cameras
    }
    batch[config.state_key] = torch.randn(batch_size, config.state_dim, generator=g)
    return batch | {"task": ["pick up the object and place it in the basket"] * batch_size}


def export_graph(module: nn.Module, kwargs: dict, input_names: list[str], output_names, file: Path) -> None:
    """One graph, batch dynamic in every input; weights over 2 GB go to an external-data file beside it."""
    import onnx

    batch = torch.export.Dim("batch", min=1)
    dynamic = {
        k: {0: batch} if isinstance(v, torch.Tensor) else [{0: batch}] * len(v) for k, v in kwargs.items()
    }
    program = torch.onnx.export(
        module, (), kwargs=kwargs, input_names=input_names, output_names=output_names, dynamic_shapes=dynamic
    )
    program.save(str(file))
    onnx.checker.check_model(str(file))  # the path, not the proto: it reads external data too


def quantize_int8(source: Path, target: Path) -> int:
    """ONNX Runtime's dynamic quantisation of the matmuls with a weight operand; the integer matmul nodes it
    wrote (an int8 export without one is refused: it would be an fp32 export under another name)."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    large = source.with_name(source.name + ".data").exists()
    quantize_dynamic(
        source,
        target,
        op_types_to_quantize=["MatMul"],
        # uint8 weights (U8U8): int8 weights (U8S8) saturate on x86 CPUs without VNNI (AVX2): 33x the error
        weight_type=QuantType.QUInt8,
        use_external_data_format=large,
    )
    nodes = [n.op_type for n in onnx.load(str(target), load_external_data=False).graph.node]
    integer = sum(op in INTEGER_MATMULS for op in nodes)
    if not integer:
        raise RuntimeError(
            f"--int8: ONNX Runtime quantised no MatMul of {source.name} (ops: {sorted(set(nodes))})"
        )
    return integer


def export(checkpoint: str, out: str | None = None, int8: bool = False) -> Path:
    """Export CKPT's graphs into CKPT/onnx/, or into DIR (a copy of the checkpoint with onnx/ inside);
    returns the checkpoint directory that now holds them."""
    import_onnxruntime()
    if tuple(int(n) for n in torch.__version__.split(".")[:2]) < TORCH_FLOOR:
        raise RuntimeError(
            f"simvla-export needs torch >= {'.'.join(map(str, TORCH_FLOOR))}, and this is torch "
            f"{torch.__version__}: older torch.onnx exporters fail on these graphs. pip install "
            "'lerobot_policy_simvla[onnx]' installs a torch that exports (its graphs then run with any torch)"
        )
    if out is None and not Path(checkpoint).expanduser().is_dir():
        raise ValueError(f"{checkpoint} is a hub checkpoint (its cache is read-only): give --out DIR")
    source = resolve_checkpoint_dir(checkpoint)
    target = source if out is None else Path(out)
    config = load_config(source)
    # traced in fp32 on the CPU from the plain torch path, whatever the checkpoint deploys with
    config.device, config.runtime, config.compile_model, config.cuda_graph = "cpu", "torch", False, False
    config.inference_bf16 = False
    policy = get_policy_class(config.type).from_pretrained(source, config=config)  # simvla, simvla2
    if target.resolve() != source.resolve():
        shutil.copytree(source, target, ignore=shutil.ignore_patterns(EXPORT_DIR), dirs_exist_ok=True)
    folder = target / EXPORT_DIR
    shutil.rmtree(folder, ignore_errors=True)  # an old export never mixes with the new one
    folder.mkdir(parents=True)

    model, inputs = policy.model, policy.prepare_inputs(example_batch(config))
    feed = encoder_feed(inputs, config)
    with torch.no_grad():
        names = list(context_tensors(model.observe(inputs)))
        between = [f"context.{name}" for name in names]  # the encoder's outputs, the denoiser's inputs
        encoder = Encoder(model, len(config.view_keys) - len(config.cameras)).eval()
        export_graph(encoder, feed, list(feed), between, folder / GRAPHS["encoder"])
        noise = torch.randn(inputs.state.shape[0], config.chunk_size, config.action_dim)
        step = {"x": noise, "t": torch.rand(noise.shape[0]), "context": list(encoder(**feed))}
        velocity = Velocity(model, names).eval()
        export_graph(velocity, step, ["x", "t", *between], ["velocity"], folder / GRAPHS["velocity"])
    graphs, integer = dict(GRAPHS), None
    if int8:
        integer = quantize_int8(folder / GRAPHS["velocity"], folder / INT8_VELOCITY)
        for fp32 in folder.glob(GRAPHS["velocity"] + "*"):  # the graph and its external data, if any
            fp32.unlink()
        graphs["velocity"] = INT8_VELOCITY
    write_manifest(folder, policy, graphs, integer)
    check_chunk(target, policy, inputs, noise, int8)
    return target


def write_manifest(folder: Path, policy, graphs: dict, integer_matmuls: int | None) -> None:
    import onnx

    model = onnx.load(str(folder / graphs["encoder"]), load_external_data=False)
    manifest = {
        "exporter": f"torch.onnx (dynamo) {torch.__version__}, onnx {onnx.__version__}",
        "opset": {op.domain or "ai.onnx": op.version for op in model.opset_import},
        "graphs": graphs,
        "int8": integer_matmuls is not None,
        "integer_matmuls": integer_matmuls,
        "weights_sha256": weights_digest(policy.state_dict()),
        "graph_config": graph_config(policy.config),
    }
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=1))


def check_chunk(target: Path, policy, inputs, noise, int8: bool) -> None:
    """The exported chunk of the example batch against the torch policy's from the same noise; an fp32
    export out of parity loses its manifest (never run) and fails."""
    with torch.no_grad():
        expected = policy.model.sample_actions(inputs, noise)
        got = OnnxChunk(target, policy)(inputs, noise)
    diff, bound = parity(got, expected)
    print(f"exported {target / EXPORT_DIR}: max |onnx - torch| = {diff:.2e} (fp32 bound {bound:.2e})")
    if not torch.isfinite(got).all() or (diff > bound and not int8):
        (target / EXPORT_DIR / MANIFEST).unlink()
        raise RuntimeError(f"the exported chunk differs from the torch policy's by {diff:.3g} > {bound:.3g}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a SimVLA checkpoint directory (pretrained_model/) or hub id")
    parser.add_argument(
        "--out", help="write a copy of the checkpoint here, with onnx/ inside (default: into CKPT/onnx/)"
    )
    parser.add_argument("--int8", action="store_true", help="quantise the velocity graph's matmuls (int8)")
    args = parser.parse_args(argv)
    target = export(args.checkpoint, args.out, args.int8)
    print(f"run it: lerobot-eval --policy.path={target} --policy.runtime=onnxruntime ...")


if __name__ == "__main__":
    main()
