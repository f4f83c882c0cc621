"""Inference: the route table, the exact folds, compile_cached and the native kernels' wrappers.

Never imports mode.policy, mode.train, mode.eval or mode.envs: a policy reaches compile_cached
through the small ChunkPolicy protocol (compile.py).
"""

from .action_queue import ActionQueue
from .async_policy import AsyncPolicy, AsyncPolicyError
from .compile import (WEIGHT_FORMATS, CachedMoDE, CachedPolicy, ChunkPolicy, compile_cached,
                      resolve_weights)
from .route_table import NotCacheableError, RouteTable, check_cacheable

__all__ = ["WEIGHT_FORMATS", "ActionQueue", "AsyncPolicy", "AsyncPolicyError", "CachedMoDE",
           "CachedPolicy", "ChunkPolicy",
           "NotCacheableError", "RouteTable", "check_cacheable", "compile_cached",
           "resolve_weights"]
