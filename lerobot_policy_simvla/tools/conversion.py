"""What converting the authors' SimVLA and SimVLA 2.0 checkpoints has in common: their action transformer's
config and weight names, and the rule that every weight lands before anything is saved."""

from pathlib import Path

import torch

from ..checks import check_weight_names
from ..processor_simvla import make_simvla_pre_post_processors


def head_fields(up: dict) -> dict:
    """Our head's fields from the authors' config: SimVLA's and SimVLA 2.0's action transformer alike."""
    return dict(
        head_hidden_size=up["hidden_size"],
        head_depth=up["depth"],
        head_num_heads=up["num_heads"],
        head_mlp_ratio=up.get("mlp_ratio", 4.0),
        head_time_dim=up.get("dim_time", 32),
        head_max_len=up.get("max_len_seq", 512),
    )


def renamed(theirs: dict[str, torch.Tensor], key_map, dropped=frozenset()) -> dict[str, torch.Tensor]:
    """The authors' weights under our names (`key_map`: their prefix → ours, first match); a weight with no
    place in our model refuses the conversion, unless `dropped` names it."""
    ours = {}
    for key, tensor in theirs.items():
        if key in dropped:
            continue
        new = next((n + key[len(o) :] for o, n in key_map if key.startswith(o)), None)
        if new is None:
            raise ValueError(
                f"the authors' weight {key!r} has no place in our model; refusing a partial conversion"
            )
        ours[new] = tensor
    return ours


def land_and_save(policy, weights: dict[str, torch.Tensor], source: Path, stats: dict, out_dir) -> Path:
    """Every weight lands and every slot is filled (else the conversion is refused), then the policy and its
    processors, with `stats`, are saved to `out_dir`."""
    weights["training_forward_passes"] = torch.zeros((), dtype=torch.long)
    try:
        missing, unexpected = policy.load_state_dict(weights, strict=False)
    except RuntimeError as e:
        raise ValueError(f"the authors' weights do not fit the configured shapes: {e}") from e
    check_weight_names(missing, unexpected, str(source))
    out = Path(out_dir)
    policy.save_pretrained(out)
    for pipeline in make_simvla_pre_post_processors(policy.config, stats):
        pipeline.save_pretrained(out)
    return out
