"""MoDE as a LeRobot policy plugin: importing it registers --policy.type=mode."""

from .configuration_mode import ModeConfig
from .modeling_mode import ModePolicy
from .processor_mode import make_mode_pre_post_processors

__all__ = ["ModeConfig", "ModePolicy", "make_mode_pre_post_processors"]
