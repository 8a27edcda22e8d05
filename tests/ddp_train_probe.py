"""Test helper (not a test): one rank of a multi-process `lerobot-train`, dumping what that rank trained.

    torchrun --standalone --nproc_per_node=2 tests/ddp_train_probe.py --probe_out=DIR [--probe_no_grad_sync] \
        [--probe_dump_before=0,2] <lerobot-train flags>

Runs LeRobot's own `lerobot_train.main()` in this process, unchanged, with two read-only hooks:
  * `make_policy` (every rank calls it once) is wrapped to keep the policy object and to record the
    dataset `index` of every sample the policy's forward sees and the loss it returns;
  * `--probe_dump_before=K,...`: before the forward of step K (so after K optimizer steps), the rank's state
    dict goes to DIR/rank<R>_step<K>.safetensors;
  * `Accelerator.end_training` (every rank calls it as the last line of training) is wrapped to write
    this rank's full state dict to DIR/rank<R>.safetensors and the indices/step count to DIR/rank<R>.json.
`--probe_no_grad_sync` is the negative control: after `Accelerator.prepare`, DDP's gradient all-reduce
is switched off (`require_backward_grad_sync = False`, what `DDP.no_sync()` does), so each rank steps
on its own gradients and the ranks' parameters must drift apart.
"""

import json
import os
import sys
from pathlib import Path


def main() -> None:
    out, no_sync, dump_before, rest = None, False, set(), []
    for arg in sys.argv[1:]:
        if arg.startswith("--probe_out="):
            out = Path(arg.split("=", 1)[1])
        elif arg.startswith("--probe_dump_before="):
            dump_before = {int(k) for k in arg.split("=", 1)[1].split(",")}
        elif arg == "--probe_no_grad_sync":
            no_sync = True
        else:
            rest.append(arg)
    if out is None:
        raise SystemExit("--probe_out=DIR is required")
    sys.argv = [sys.argv[0], *rest]  # what lerobot-train's parser sees

    import torch
    from accelerate import Accelerator
    from lerobot.scripts import lerobot_train

    captured: dict = {"indices": [], "losses": []}
    make_policy = lerobot_train.make_policy

    def capturing_make_policy(*args, **kwargs):
        policy = make_policy(*args, **kwargs)
        forward = policy.forward

        def recording_forward(batch, *f_args, **f_kwargs):
            if len(captured["losses"]) in dump_before:
                save_state(policy, out / f"rank{rank()}_step{len(captured['losses'])}.safetensors")
            if "index" in batch:
                captured["indices"].append([int(i) for i in batch["index"].flatten()])
            loss, info = forward(batch, *f_args, **f_kwargs)
            captured["losses"].append(loss.item())
            return loss, info

        policy.forward = recording_forward  # DDP calls module(...) -> this instance attribute
        captured["policy"] = policy
        if torch.distributed.is_initialized():
            captured["backend"] = torch.distributed.get_backend()
        return policy

    lerobot_train.make_policy = capturing_make_policy

    if no_sync:
        prepare = Accelerator.prepare

        def prepare_without_grad_sync(self, *objects, **kwargs):
            prepared = prepare(self, *objects, **kwargs)
            for obj in prepared if isinstance(prepared, tuple) else (prepared,):
                if isinstance(obj, torch.nn.parallel.DistributedDataParallel):
                    obj.require_backward_grad_sync = False
                    captured["ddp_sync_disabled"] = True
            return prepared

        Accelerator.prepare = prepare_without_grad_sync

    end_training = Accelerator.end_training

    def dump_then_end_training(self):
        """Every rank calls this as train()'s last line, after the last optimizer step."""
        captured["distributed_type"] = str(self.distributed_type)
        dump(out, captured)
        end_training(self)
        # Seen here (torch 2.11, gloo, ~1 run in 10): when train() returns, freeing the DDP reducer hangs for
        # ever in ~ProcessGroupGloo (a worker-thread join). Nothing of lerobot-train runs after end_training,
        # so leave now, without that teardown.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)

    Accelerator.end_training = dump_then_end_training
    lerobot_train.main()
    raise SystemExit("lerobot-train returned without calling Accelerator.end_training")


def rank() -> int:
    import torch

    return torch.distributed.get_rank() if torch.distributed.is_initialized() else 0


def save_state(policy, path: Path) -> None:
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().clone().contiguous() for k, v in policy.state_dict().items()}, str(path))


def dump(out: Path, captured: dict) -> None:
    import torch

    world = torch.distributed.get_world_size() if torch.distributed.is_initialized() else 1
    policy = captured["policy"]
    save_state(policy, out / f"rank{rank()}.safetensors")
    (out / f"rank{rank()}.json").write_text(
        json.dumps(
            {
                "rank": rank(),
                "world_size": world,
                "indices": captured["indices"],
                "losses": captured["losses"],
                "training_forward_passes": int(policy.training_forward_passes)
                if hasattr(policy, "training_forward_passes")
                else None,
                "ddp_sync_disabled": captured.get("ddp_sync_disabled", False),
                "backend": captured.get("backend"),
                "distributed_type": captured.get("distributed_type"),
            }
        )
    )


if __name__ == "__main__":
    main()
