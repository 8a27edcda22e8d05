"""Test instrumentation: log every SimVLAPolicy.predict_action_chunk call of a lerobot-rollout process.

Wraps the method (same signature, same result) and appends one JSON line per call: start time
(time.monotonic(), the clock the fake robot logs actions with), latency, the RTC arguments it got, the
chunk's shape, whether it is finite, and, when a previous chunk's leftover was passed, the mean
|new chunk[:inference_delay] - leftover[:inference_delay]| (normalised actions): the RTC discontinuity.
"""

import functools
import json
import time


def install_chunk_probe(path: str) -> None:
    from lerobot_policy_simvla import SimVLAPolicy

    original = SimVLAPolicy.predict_action_chunk
    if getattr(original, "_simvla_fake_probe", False):
        return

    @functools.wraps(original)
    def predict_action_chunk(self, batch, *args, **kwargs):
        start = time.monotonic()
        chunk = original(self, batch, *args, **kwargs)
        latency = time.monotonic() - start
        delay = kwargs.get("inference_delay")
        prev = kwargs.get("prev_chunk_left_over")
        record = {
            "t": start,
            "latency_s": latency,
            "inference_delay": delay,
            "prev_len": None if prev is None else int(prev.shape[-2]),
            "shape": list(chunk.shape),
            "finite": bool(chunk.isfinite().all()),
            "rtc_enabled": self.config.rtc_enabled,
            "task": batch.get("task"),
        }
        if prev is not None and delay:
            d = min(delay, prev.shape[-2], chunk.shape[-2])
            new = chunk.reshape(-1, *chunk.shape[-2:])[0, :d].float().cpu()
            old = prev.reshape(-1, *prev.shape[-2:])[0, :d].float().cpu()
            record["prefix_gap"] = float((new - old).abs().mean())
        with open(path, "a") as f:
            f.write(json.dumps(record) + "\n")
        return chunk

    def drop_queued_actions(self):  # LeRobot main's hook, called by the rollout when the task changes
        before = len(self._action_queue)
        super(SimVLAPolicy, self).drop_queued_actions()
        with open(path, "a") as f:
            f.write(
                json.dumps(
                    {"event": "drop", "queued_before": before, "queued_after": len(self._action_queue)}
                )
            )
            f.write("\n")

    predict_action_chunk._simvla_fake_probe = True
    SimVLAPolicy.predict_action_chunk = predict_action_chunk
    if hasattr(SimVLAPolicy, "drop_queued_actions"):
        SimVLAPolicy.drop_queued_actions = drop_queued_actions
