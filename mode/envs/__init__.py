"""Simulated benchmarks: Meta-World tasks and experts, demonstration collection, episode workers."""

from .metaworld import INSTRUCTIONS, MT10, MT50, MetaWorldTask, ScriptedExpert, resolve_tasks

__all__ = ["INSTRUCTIONS", "MT10", "MT50", "MetaWorldTask", "ScriptedExpert", "resolve_tasks"]
