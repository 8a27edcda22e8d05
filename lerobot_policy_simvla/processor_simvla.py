"""Pre/post-processors: LeRobot's default pipeline pair, with the stats checked wherever they load.

LeRobot's normalizer silently passes a feature through when its stats are missing; a SimVLA trained
or evaluated that way produces numbers that mean nothing (users of the authors' code report 0 % success
from exactly that), so here a normalised feature without usable stats is an error: at build time, each
time a saved pipeline is loaded, by any caller, and at the first call of a step that never got stats.
"""

import json
import logging
from pathlib import Path
from typing import Any

import torch
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    UnnormalizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME
from safetensors import SafetensorError
from safetensors.torch import load_file

from .checks import check_stats
from .compat import install_lerobot_patches
from .configuration_simvla import SimVLAConfig

logger = logging.getLogger(__name__)


class _CheckedStats:
    """LeRobot's (un)normalizer, saved as LeRobot saves it (the stats in the step's safetensors state file),
    with the stats checked wherever they come from: given to the constructor (the dataset's, lerobot-train's
    fine-tuning override, or the pipeline JSON of a checkpoint saved before they moved to the state file), or
    loaded from the state file by LeRobot's loader. That loader wraps a constructor's error after the step's
    whole config but passes on `load_state_dict`'s as it is, so a bad state file's message leads with its
    reason. The subclasses bear the names LeRobot registers its steps under: lerobot-train's override keys,
    and LeRobot keys an unregistered step by its class name."""

    _registry_name = None  # saved as "class": <module>.<class>, so loading imports it without the plugin
    _stats_checked = False

    def __post_init__(self):
        super().__post_init__()
        install_lerobot_patches()  # before LeRobot's loader reads the state file: its errors name it
        if self.stats:  # else a saved pipeline's step, whose stats come next, from its state file
            self._check_stats(self.pipeline_file)

    def state_file_error(self, file, error: Exception) -> Exception:
        """What LeRobot's loader raises when this step's state file (its stats) is missing, empty or
        truncated (compat.load_step_state_naming_the_file): the file and the fix, as the policy's load."""
        return stats_file_error(file, error, f"the stats of {self.pipeline_file}'s {type(self).__name__}")

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self._check_stats(f"the stats file of {self.pipeline_file}'s {type(self).__name__}")

    def _check_stats(self, source: str) -> None:
        check_stats(self.features, self.norm_map, self._tensor_stats, source)
        self._stats_checked = True

    def __call__(self, transition):
        if not self._stats_checked:  # built without stats and none loaded (no state file named in the JSON)
            self._check_stats(f"{self.pipeline_file} (its {type(self).__name__} loaded no stats)")
        return super().__call__(transition)

    def _apply_transform(self, tensor: torch.Tensor, key: str, feature_type, *, inverse: bool = False):
        """In float32: LeRobot casts its stats to the input's dtype, so int stats would scale an int state."""
        if not tensor.is_floating_point() and self.norm_map.get(feature_type, "IDENTITY") != "IDENTITY":
            tensor = tensor.float()  # an IDENTITY feature (a uint8 frame) passes as given, as LeRobot's does
        return super()._apply_transform(tensor, key, feature_type, inverse=inverse)


class normalizer_processor(_CheckedStats, NormalizerProcessorStep):  # noqa: N801 (see _CheckedStats)
    pipeline_file = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"


class unnormalizer_processor(_CheckedStats, UnnormalizerProcessorStep):  # noqa: N801 (see _CheckedStats)
    pipeline_file = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"


def stats_file_error(file, error: Exception, what: str = "") -> Exception:
    """A stats file that is missing (FileNotFoundError) or does not parse (empty, truncated), named, with the
    fix; `what` says whose stats it holds."""
    about = f" ({what})" if what else ""
    if isinstance(error, FileNotFoundError):
        return FileNotFoundError(f"{file}{about} is missing: re-download it")
    return ValueError(f"{file}{about} is truncated or corrupt ({error}): re-download or re-save it")


def load_stats_file(file: Path) -> dict[str, dict]:
    """A saved (un)normalizer state file as {feature: {stat: tensor}} (it stores "observation.state.mean")."""
    try:
        flat = load_file(file)
    except SafetensorError as e:
        raise stats_file_error(file, e) from e
    stats: dict[str, dict] = {}
    for name, tensor in flat.items():
        key, stat = name.rsplit(".", 1)
        stats.setdefault(key, {})[stat] = tensor
    return stats


def saved_stats(spec_file: Path, step: dict) -> tuple[dict, str]:
    """A saved (un)normalizer step's stats and the file they are in: its state file, or the pipeline JSON of
    a checkpoint saved while the checked steps kept them there."""
    if "stats" in step.get("config", {}):
        return step["config"]["stats"], str(spec_file)
    if "state_file" not in step:
        raise ValueError(f"{spec_file}: its (un)normalizer step names no stats file: re-download it")
    stats_file = spec_file.parent / step["state_file"]
    if not stats_file.is_file():
        raise stats_file_error(stats_file, FileNotFoundError(), f"{spec_file.name}'s stats")
    return load_stats_file(stats_file), str(stats_file)


def check_saved_processors(directory: Path, config: SimVLAConfig) -> None:
    """The saved processors' stats, checked when the policy loads from `directory`, before LeRobot's loader
    builds the steps (lerobot-eval, lerobot-rollout, the policy server and a resume load the policy first),
    naming the file they are in. A checkpoint saved before the checked steps holds LeRobot's own
    (un)normalizer, which loads its state file unchecked: it is checked the same way."""
    features = {**config.input_features, **config.output_features}
    names = (normalizer_processor.__name__, unnormalizer_processor.__name__)  # LeRobot's registry names too
    for pipeline in (POLICY_PREPROCESSOR_DEFAULT_NAME, POLICY_POSTPROCESSOR_DEFAULT_NAME):
        spec_file = Path(directory) / f"{pipeline}.json"
        if not spec_file.is_file():
            continue  # weights saved without processors (e.g. policy.save_pretrained alone)
        try:
            steps = json.loads(spec_file.read_text())["steps"]
        except (json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"{spec_file} is not a processor pipeline file ({e}): re-download it") from e
        for step in steps:
            if (step.get("registry_name") or step.get("class", "").rsplit(".", 1)[-1]) not in names:
                continue  # a step with no stats
            saved = step.get("config", {})
            stats, source = saved_stats(spec_file, step)
            own = {k: features[k] for k in saved.get("features", features) if k in features}
            check_stats(own, saved.get("norm_map", config.normalization_mapping), stats, source)


def make_simvla_pre_post_processors(
    config: SimVLAConfig, dataset_stats: dict[str, dict[str, Any]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's rename → batch → device → normalize and unnormalize → cpu, the (un)normalizer checked."""
    features = {**config.input_features, **config.output_features}
    check_stats(features, config.normalization_mapping, dataset_stats)
    s = make_default_policy_processor_steps(config, dataset_stats)
    norm = dict(norm_map=config.normalization_mapping, stats=dataset_stats, eps=config.normalization_eps)
    pre = [s.rename_observations, s.add_batch_dim, s.to_device, normalizer_processor(features, **norm)]
    post = [unnormalizer_processor(config.output_features, **norm), s.to_cpu]
    return make_policy_processor_pipelines(input_steps=pre, output_steps=post)
