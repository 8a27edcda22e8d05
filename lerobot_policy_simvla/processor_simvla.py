"""Pre/post-processors: LeRobot's default pipeline pair, with the stats checked before anything runs.

LeRobot's normalizer silently passes a feature through when its stats are missing; a SimVLA trained
or evaluated that way produces numbers that mean nothing (users of the authors' code report 0 % success
from exactly that), so here a normalised feature without usable stats is an error.
"""

import logging
from typing import Any

import torch
from lerobot.configs import FeatureType, NormalizationMode
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    UnnormalizerProcessorStep,
)
from lerobot.processor.factory import make_default_pre_post_processors

from .configuration_simvla import SimVLAConfig

logger = logging.getLogger(__name__)
REQUIRED_STATS = {
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
}


def check_stats(config: SimVLAConfig, stats: dict[str, dict[str, Any]] | None) -> None:
    """Every feature with a non-identity normalization needs finite stats of the right shape; a negative
    spread is corrupt, and a constant state dimension would blow up at eval (a constant action is fine)."""
    features = {**config.input_features, **config.output_features}
    for key, ft in features.items():
        mode = config.normalization_mapping.get(ft.type.value, NormalizationMode.IDENTITY)
        if mode is NormalizationMode.IDENTITY:
            continue
        names = REQUIRED_STATS[mode]
        entry = (stats or {}).get(key)
        if entry is None or any(n not in entry for n in names):
            raise ValueError(
                f"normalization stats {names} for {key!r} ({mode.value}) are missing. Train from a LeRobot "
                "dataset (its meta/stats.json), load a checkpoint whose processors hold them, or set "
                f"--policy.normalization_mapping to IDENTITY for {ft.type.value} on purpose"
            )
        lo, hi = (torch.as_tensor(entry[n], dtype=torch.float64) for n in names)
        if lo.shape != ft.shape or hi.shape != ft.shape:
            raise ValueError(f"stats for {key!r} have shape {tuple(lo.shape)}, the feature has {ft.shape}")
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ValueError(f"stats for {key!r} contain NaN or inf: recompute the dataset stats")
        spread = hi if mode is NormalizationMode.MEAN_STD else hi - lo
        if (spread < 0).any():
            raise ValueError(
                f"stats for {key!r} have a negative {'std' if names[1] == 'std' else 'range'} in dims "
                f"{(spread < 0).nonzero().flatten().tolist()}: the stats are corrupt, recompute them"
            )
        constant = (spread == 0).nonzero().flatten().tolist()
        if constant and ft.type is FeatureType.STATE:
            raise ValueError(
                f"stats for {key!r} have zero spread in dims {constant}: any eval value off the training "
                "constant would be divided by ~eps. Remove those dims from the state, or use IDENTITY"
            )
        if (
            constant
        ):  # an action dim that never moved (e.g. a scripted expert's rotation): predicted as the constant
            logger.warning(
                "action dims %s of %r are constant in the dataset; the policy will output that constant",
                constant,
                key,
            )


def make_simvla_pre_post_processors(
    config: SimVLAConfig, dataset_stats: dict[str, dict[str, Any]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's rename → batch → device → normalize and unnormalize → cpu, at `normalization_eps`."""
    check_stats(config, dataset_stats)
    preprocessor, postprocessor = make_default_pre_post_processors(config, dataset_stats)
    for step in preprocessor.steps + postprocessor.steps:
        if isinstance(step, NormalizerProcessorStep | UnnormalizerProcessorStep):
            step.eps = config.normalization_eps  # read at call time; the factory leaves LeRobot's 1e-8
    return preprocessor, postprocessor
