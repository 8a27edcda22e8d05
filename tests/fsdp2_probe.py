"""Test helper (not a test): one rank of a 2-process FSDP2 training of a tiny SimVLA on the CPU (gloo).

    torchrun --standalone --nproc_per_node=2 tests/fsdp2_probe.py --vlm=DIR --out=DIR --steps=N \
        [--save_after=K] [--resume_from=CKPT] [--prefix_cache] [--tokenizer=DIR]

The policy is built as the tests build it (conftest.make_config, seeded: every rank starts from the same
weights) and sharded with torch's own `fully_shard` on a gloo CPU mesh: first every module of the classes
`fsdp_wrap_units(policy.model)` names, then the root. Each step every rank takes its half of a global batch
(conftest.make_batch, seeded by the step), with the noise, t and dropout from the global RNG seeded by
(step, rank), so `reference` below can replay the same run unsharded in one process.
`--save_after=K`: after K steps, model and optimizer are saved, sharded, through torch.distributed.checkpoint
(DCP) to DIR/ckpt. `--resume_from=CKPT`: new processes load such a checkpoint and continue from its step.
`--prefix_cache`: the head with prefix_cache=True (its blocks' prefix_forward runs the context).
`--tokenizer=DIR`: a SimVLA 2.0 (conftest.make_simvla2_config) of the SigLIP `--vlm` and this tokenizer.
Each rank writes DIR/rank<R>.json: its losses, the wrapped classes and each parameter's local shard size.
"""

import argparse
import json
import os
import sys
from pathlib import Path

import torch

GLOBAL_BATCH, WORLD = 4, 2
LR = 1e-3


def build_policy(vlm: str, prefix_cache: bool = False, tokenizer: str | None = None):
    from conftest import make_config, make_simvla2_config

    from lerobot_policy_simvla import SimVLA2Policy, SimVLAPolicy

    torch.manual_seed(0)
    flags = dict(dtype="float32", prefix_cache=prefix_cache)  # fp32
    if tokenizer is None:
        policy = SimVLAPolicy(make_config(Path(vlm), **flags)).train()
    else:  # every weight trains from the first step: no freeze window
        config = make_simvla2_config(Path(vlm), Path(tokenizer), vlm_freeze_steps=0, **flags)
        policy = SimVLA2Policy(config).train()
    policy.schedule.seed = None  # the policy keeps the global RNG, which rank_loss seeds
    return policy


def make_optimizer(policy):
    return torch.optim.AdamW(policy.get_optim_params(), lr=LR)  # the policy's two groups (VLM at 0.1 × lr)


def rank_loss(policy, step: int, rank: int):
    from conftest import make_batch

    half = GLOBAL_BATCH // WORLD
    batch = {k: v[rank * half : (rank + 1) * half] for k, v in make_batch(GLOBAL_BATCH, seed=step).items()}
    torch.manual_seed(1000 * step + rank)
    loss, _ = policy(batch)  # module call: FSDP's hooks gather the root's parameters
    return loss


def reference(
    vlm: str, steps: int, start: int = 0, ranks=(0, 1), prefix_cache=False, tokenizer=None
) -> list[list[float]]:
    """Unsharded, in one process: each step the ranks' halves, their gradients averaged as FSDP's
    reduce-scatter does. `ranks=(0,)`: rank 0's gradient only (no averaging), `start`: a fresh policy
    begins at that step (the two negative controls of tests/test_fsdp2.py)."""
    policy = build_policy(vlm, prefix_cache, tokenizer)
    optimizer = make_optimizer(policy)
    losses = [[] for _ in range(WORLD)]
    for step in range(start, steps):
        for rank in range(WORLD):
            loss = rank_loss(policy, step, rank)
            if rank in ranks:
                (loss / len(ranks)).backward()
            losses[rank].append(loss.item())
        optimizer.step()
        optimizer.zero_grad()
    return losses


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--vlm", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--save_after", type=int)
    parser.add_argument("--resume_from")
    parser.add_argument("--prefix_cache", action="store_true")
    parser.add_argument("--tokenizer")
    args = parser.parse_args()

    import torch.distributed as dist
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_state_dict, set_state_dict
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    from lerobot_policy_simvla.modeling_simvla import fsdp_wrap_units

    dist.init_process_group("gloo")
    rank = dist.get_rank()
    mesh = init_device_mesh("cpu", (dist.get_world_size(),))
    policy = build_policy(args.vlm, args.prefix_cache, args.tokenizer)
    units = set(fsdp_wrap_units(policy.model))
    modules = [m for m in policy.modules() if type(m).__name__ in units]
    wrapped = [type(m).__name__ for m in modules]  # before fully_shard, which makes a Block an FSDPBlock
    for module in modules:
        fully_shard(module, mesh=mesh)
    fully_shard(policy, mesh=mesh)
    optimizer = make_optimizer(policy)

    def checkpoint_state(step: int) -> dict:
        model, optim = get_state_dict(policy, optimizer)  # sharded (DTensor) state dicts
        return {"model": model, "optim": optim, "step": torch.tensor(step)}

    start = 0
    if args.resume_from:
        state = checkpoint_state(0)
        dcp.load(state, checkpoint_id=args.resume_from)
        set_state_dict(policy, optimizer, model_state_dict=state["model"], optim_state_dict=state["optim"])
        start = int(state["step"])
    losses = []
    for step in range(start, args.steps):
        if step == args.save_after:
            dcp.save(checkpoint_state(step), checkpoint_id=str(args.out / "ckpt"))
        loss = rank_loss(policy, step, rank)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        losses.append(loss.item())

    shards = {
        name: {"local": p.to_local().numel(), "shape": list(p.shape), "placements": str(p.placements)}
        for name, p in policy.named_parameters()
    }
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"rank": rank, "world_size": dist.get_world_size(), "backend": dist.get_backend(), "start": start}
    meta |= {"losses": losses, "wrapped": wrapped, "units": sorted(units), "shards": shards}
    (args.out / f"rank{rank}.json").write_text(json.dumps(meta))
    dist.barrier()
    # as tests/ddp_train_probe.py: leave without gloo's process-group teardown, which can hang on a CPU
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
