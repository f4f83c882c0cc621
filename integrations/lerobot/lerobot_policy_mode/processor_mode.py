"""make_mode_pre_post_processors: LeRobot's processor pipelines for policy type "mode".

mode normalises inside the policy (its NormStats, from the dataset's statistics), so the input
pipeline only renames, adds the batch dimension and moves tensors to the policy's device, and
the output pipeline moves actions back to the CPU (they leave the policy un-normalised). Both
also carry LeRobot's (un)normalizer step with the IDENTITY mode for every feature
(ModeConfig.normalization_mapping): it changes nothing, and `lerobot-train --resume` overrides
those steps by name, so a pipeline without them cannot be resumed.
"""

from __future__ import annotations

from typing import Any

from lerobot.processor import (AddBatchDimensionProcessorStep, DeviceProcessorStep,
                               NormalizerProcessorStep, PolicyAction, PolicyProcessorPipeline,
                               RenameObservationsProcessorStep, UnnormalizerProcessorStep)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_mode import ModeConfig


def make_mode_pre_post_processors(config: ModeConfig, dataset_stats: dict | None = None
                                  ) -> tuple[Any, Any]:
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
               DeviceProcessorStep(device=config.device),
               NormalizerProcessorStep(features={**config.input_features,
                                                 **config.output_features},
                                       norm_map=config.normalization_mapping, stats=dataset_stats)],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME)
    post = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=[UnnormalizerProcessorStep(features=config.output_features,
                                         norm_map=config.normalization_mapping,
                                         stats=dataset_stats),
               DeviceProcessorStep(device="cpu")], name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
    return pre, post
