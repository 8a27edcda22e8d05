"""Test-only probe: the precision and the random stream a SimVLA training step really computes in, in this
process.

Imported by `lerobot-train --policy.discover_packages_path=simvla_precision_probe` (tests/plugins on
PYTHONPATH), it wraps `SimVLA.loss` and changes nothing it computes: each training loss appends one JSON line
to $SIMVLA_PRECISION_PROBE with the dtypes that the model's Linear layers output during it, and a digest of
the CPU RNG state the loss starts from (read, not drawn from): its noise, flow time and dropout come from it.
"""

import hashlib
import json
import os

import torch

from lerobot_policy_simvla.modeling_simvla import SimVLA

_loss = SimVLA.loss


def loss(self, *args, **kwargs):
    rng = hashlib.sha256(torch.get_rng_state().numpy().tobytes()).hexdigest()[:16]
    dtypes, hooks = set(), []
    for module in self.modules():
        if isinstance(module, torch.nn.Linear):
            hooks.append(module.register_forward_hook(lambda m, i, out: dtypes.add(str(out.dtype))))
    try:
        value = _loss(self, *args, **kwargs)
    finally:
        for hook in hooks:
            hook.remove()
    with open(os.environ["SIMVLA_PRECISION_PROBE"], "a") as log:
        log.write(json.dumps({"linear_outputs": sorted(dtypes), "rng": rng}) + "\n")
    return value


SimVLA.loss = loss
