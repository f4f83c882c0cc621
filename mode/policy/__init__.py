"""Policies: config, modeling (MoDEPolicy), checkpoints and language encoders."""

from .checkpoint import CheckpointError
from .config import FORMAT_VERSION, GOALS, PolicyConfig
from .language import FrozenTextEncoder, TaskTable
from .modeling import MoDEPolicy

__all__ = ["FORMAT_VERSION", "GOALS", "CheckpointError", "FrozenTextEncoder", "MoDEPolicy",
           "PolicyConfig", "TaskTable"]
