"""Helpers below every layer: config validation, atomic writes, per-sample draws, progress."""
