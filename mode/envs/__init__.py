"""Simulator adapters: Meta-World and LIBERO tasks, scripted experts, collection, episode workers."""

from .metaworld import INSTRUCTIONS, MT10, MT50, MetaWorldTask, ScriptedExpert, resolve_tasks

__all__ = ["INSTRUCTIONS", "MT10", "MT50", "MetaWorldTask", "ScriptedExpert", "resolve_tasks"]
