"""Test-only probe: what reaches the VLM of a SimVLA policy in this process.

Imported by `lerobot-eval --discover_packages_path=simvla_view_probe` (tests/plugins on PYTHONPATH), it
wraps two methods and changes nothing they compute: each chunk appends one JSON line to $SIMVLA_VIEW_PROBE
with the camera keys of the policy's batch and the view slots and image mask the VLM receives.
"""

import json
import os

from lerobot_policy_simvla.modeling_simvla import SimVLAPolicy
from lerobot_policy_simvla.vlm import VLMBackbone

_prepare_inputs, _vlm_forward = SimVLAPolicy.prepare_inputs, VLMBackbone.forward
_batch_cameras: list[str] = []


def prepare_inputs(self, batch, targets=False):
    _batch_cameras[:] = sorted(k for k in batch if k.startswith("observation.images."))
    return _prepare_inputs(self, batch, targets)


def vlm_forward(self, images, image_mask, input_ids, text_mask, shown=None):
    record = {
        "batch_cameras": list(_batch_cameras),
        "vlm_views": images.shape[1],  # (B, V, 3, S, S): the views the vision tower encodes
        "image_mask": None if image_mask is None else image_mask.tolist(),
        "shown": None if shown is None else list(shown),  # the view slots they fill; None: every slot
    }
    with open(os.environ["SIMVLA_VIEW_PROBE"], "a") as log:
        log.write(json.dumps(record) + "\n")
    return _vlm_forward(self, images, image_mask, input_ids, text_mask, shown)


SimVLAPolicy.prepare_inputs, VLMBackbone.forward = prepare_inputs, vlm_forward
