"""The cached MoDE denoiser as one ONNX graph: D(x; sigma_step) with the step as an input.

Built from the torch backend's folds (TorchCachedDenoiser), so the graph computes what
compile_cached computes. The route table is baked in as a per-step gate of every expert, and
each expert runs inside an If on its gate: one copy of the weights serves every step and only
the routed experts compute. (torch 2.13's exporter fails on torch.cond, InternalTorchDynamoError,
and without a conditional the exporter could only gather the routed experts' weights, a copy of
every routed expert at every step; so the graph is written here with onnx.helper, op by op.)

Graph inputs: x [batch, chunk, action_dim], goal [batch, goal_dim], obs [batch, n_obs, obs_dim]
(absent without observation tokens), step (int64 scalar); output: denoised, like x.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..nn import MoDE
from .folds import TorchCachedDenoiser
from .route_table import RouteTable

OPSET = 18


def _numpy(t: Tensor) -> np.ndarray:
    return t.detach().to(torch.float32).contiguous().numpy()


class GraphBuilder:
    """Nodes and initializers of one (sub)graph, with names unique across the whole model."""

    def __init__(self, counter: list[int] | None = None):
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self._counter = counter if counter is not None else [0]

    def sub(self) -> "GraphBuilder":
        return GraphBuilder(self._counter)

    def name(self, hint: str) -> str:
        self._counter[0] += 1
        return f"{hint}_{self._counter[0]}"

    def const(self, array: Any, hint: str = "c") -> str:
        from onnx import numpy_helper
        name = self.name(hint)
        self.inits.append(numpy_helper.from_array(np.array(array, order="C"), name))  # 0-d stays 0-d
        return name

    def op(self, op_type: str, *inputs: str, n_out: int = 1, hint: str | None = None,
           out: str | None = None, **attrs: Any) -> Any:
        """The output name(s) of a new node; `out` names a single output exactly."""
        from onnx import helper
        outs = [out] if out is not None else [self.name(hint or op_type.lower())
                                              for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, **attrs))
        return outs[0] if n_out == 1 else outs

    def graph(self, name: str, inputs: list[Any], outputs: list[Any]) -> Any:
        from onnx import helper
        return helper.make_graph(self.nodes, name, inputs, outputs, initializer=self.inits)


class DenoiserGraph:
    """Writes the ops of the cached denoiser into a GraphBuilder (see the module docstring)."""

    def __init__(self, model: MoDE, table: RouteTable):
        self.cfg = cfg = model.cfg
        self.den = TorchCachedDenoiser(model, table, torch.float32)
        self.g = GraphBuilder()
        S, L, E = table.steps, cfg.n_layers, cfg.n_experts
        self.gates = np.zeros((S, L, E), np.float32)      # route weight of expert e, 0 = unrouted
        for i in range(S):
            for l in range(L):
                for e, w in self.den.routes[i][l]:
                    self.gates[i, l, e] += w
        self.n_tokens = self.den.pos.shape[0] + int(cfg.has_noise_token)

    def buf(self, name: str) -> Tensor:
        return getattr(self.den, name)

    def rms(self, g: GraphBuilder, x: str) -> str:
        eps2 = g.const(np.array(self.cfg.norm_eps ** 2, np.float32), "eps2")
        ms = g.op("ReduceMean", g.op("Mul", x, x), g.const(np.array([-1], np.int64)), keepdims=1)
        return g.op("Mul", x, g.op("Reciprocal", g.op("Sqrt", g.op("Max", ms, eps2))))

    def linear(self, g: GraphBuilder, x: str, w: Tensor, b: Tensor | None = None,
               hint: str = "w") -> str:
        y = g.op("MatMul", x, self.g.const(_numpy(w).T, hint))      # weights: outer graph
        return y if b is None else g.op("Add", y, self.g.const(_numpy(b), hint + "_b"))

    def per_step(self, table: Tensor | np.ndarray, step: str, hint: str) -> str:
        array = table if isinstance(table, np.ndarray) else _numpy(table)
        return self.g.op("Gather", self.g.const(array, hint), step, axis=0)

    def expert(self, l: int, prefix: str, e: int, m: str, gate: str | None) -> Any:
        """SwiGLU expert e of layer l on m, times its gate; inside an If when gated."""
        g = self.g.sub() if gate is not None else self.g
        names = ("w_in", "b_in", "w_out") if prefix == "" else ("s_in", "s_b", "s_out")
        w_in, b_in, w_out = (self.buf(f"l{l}_{n}")[e] for n in names)
        value, gate_h = g.op("Split", self.linear(g, m, w_in, b_in, f"l{l}{prefix}e{e}_in"),
                             n_out=2, axis=-1, num_outputs=2)
        hidden = g.op("Mul", value, g.op("Mul", gate_h, g.op("Sigmoid", gate_h)))
        y = self.linear(g, hidden, w_out, None, f"l{l}{prefix}e{e}_out")
        if gate is None:
            return y
        from onnx import TensorProto, helper
        y = g.op("Mul", y, gate)
        then = g.graph(f"l{l}_expert{e}", [], [helper.make_tensor_value_info(y, TensorProto.FLOAT,
                                                                             None)])
        z = self.g.sub()
        zeros = z.op("ConstantOfShape", z.op("Shape", m),
                     value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0]))
        other = z.graph(f"l{l}_skip{e}", [], [helper.make_tensor_value_info(
            zeros, TensorProto.FLOAT, None)])
        routed = self.g.op("Not", self.g.op("Equal", gate, self.g.const(np.array(0, np.float32))))
        return self.g.op("If", routed, then_branch=then, else_branch=other)

    def block(self, l: int, h: str, step: str) -> str:
        g, cfg, b = self.g, self.cfg, lambda n: self.buf(f"l{l}_{n}")  # noqa: E731
        H, hd, D = cfg.n_heads, cfg.head_dim, cfg.embed_dim
        a = g.op("Mul", self.rms(g, h), self.per_step(b("attn_gain"), step, f"l{l}_attn_gain"))
        qkv = g.op("Add", self.linear(g, a, b("qkv_w"), None, f"l{l}_qkv"),
                   self.per_step(b("qkv_bias"), step, f"l{l}_qkv_bias"))
        qkv = g.op("Reshape", qkv, g.const(np.array([0, 0, 3, H, hd], np.int64)))
        q, k, v = (g.op("Gather", qkv, g.const(np.array(i, np.int64)), axis=2) for i in range(3))
        q = g.op("Mul", self.rms(g, q), g.const(_numpy(b("q_gain")), f"l{l}_q_gain"))
        k = g.op("Mul", self.rms(g, k), g.const(_numpy(b("k_gain")), f"l{l}_k_gain"))
        scores = g.op("MatMul", g.op("Transpose", q, perm=[0, 2, 1, 3]),
                      g.op("Transpose", k, perm=[0, 2, 3, 1]))              # [B, H, N, N]
        N = self.n_tokens
        causal = np.triu(np.full((N, N), -np.inf, np.float32), k=1)
        scores = g.op("Add", g.op("Mul", scores, g.const(np.array(1 / math.sqrt(hd), np.float32))),
                      g.const(causal, "causal"))
        y = g.op("MatMul", g.op("Softmax", scores, axis=-1), g.op("Transpose", v, perm=[0, 2, 1, 3]))
        y = g.op("Reshape", g.op("Transpose", y, perm=[0, 2, 1, 3]),
                 g.const(np.array([0, 0, D], np.int64)))
        h = g.op("Add", h, self.linear(g, y, b("proj_w"), None, f"l{l}_proj"))
        m = g.op("Mul", self.rms(g, h), self.per_step(b("mlp_gain"), step, f"l{l}_mlp_gain"))
        if b("mlp_shift") is not None:
            m = g.op("Add", m, self.per_step(b("mlp_shift"), step, f"l{l}_mlp_shift"))
        gates = self.per_step(self.gates[:, l], step, f"l{l}_gates")          # [E]
        outs = [self.expert(l, "", e, m, g.op("Gather", gates, g.const(np.array(e, np.int64)),
                                               axis=0))
                for e in range(cfg.n_experts) if self.gates[:, l, e].any()]
        if self.den.has_shared[l]:
            outs.append(self.expert(l, "s", 0, m, None))
        out = outs[0]
        for o in outs[1:]:
            out = g.op("Add", out, o)
        return g.op("Add", h if cfg.block_style == "prenorm" else m, out)

    def build(self) -> Any:
        """The onnx.ModelProto."""
        from onnx import TensorProto, helper
        g, cfg, den = self.g, self.cfg, self.den
        T, A = cfg.action_horizon, cfg.action_dim
        inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", T, A]),
                  helper.make_tensor_value_info("goal", TensorProto.FLOAT, ["batch", cfg.goal_dim])]
        if den.obs_w is not None:
            inputs.append(helper.make_tensor_value_info(
                "obs", TensorProto.FLOAT, ["batch", cfg.n_obs_tokens, cfg.obs_dim]))
        inputs.append(helper.make_tensor_value_info("step", TensorProto.INT64, []))
        scale = self.per_step(np.array(den.scalings, np.float32), "step", "scalings")   # [3]
        c_skip, c_out, c_in = (g.op("Gather", scale, g.const(np.array(i, np.int64)), axis=0)
                               for i in range(3))
        tokens = [g.op("Unsqueeze", self.linear(g, "goal", den.goal_w, None, "goal_w"),
                       g.const(np.array([1], np.int64)))]
        if den.obs_w is not None:
            tokens.append(self.linear(g, "obs", den.obs_w, None, "obs_w"))
        n_cond = 1 + (cfg.n_obs_tokens if den.obs_w is not None else 0)
        cond = g.op("Add", g.op("Concat", *tokens, axis=1),
                    g.const(_numpy(den.pos[:n_cond]), "pos_cond"))
        act = g.op("Add", self.linear(g, g.op("Mul", "x", c_in), den.action_w, None, "action_w"),
                   g.const(_numpy(den.pos[n_cond:]), "pos_action"))
        parts = [cond, act]
        if cfg.has_noise_token:
            token = g.op("Reshape", self.per_step(den.noise_token, "step", "noise_token"),
                         g.const(np.array([1, 1, cfg.embed_dim], np.int64)))
            batch = g.op("Slice", g.op("Shape", "x"), g.const(np.array([0], np.int64)),
                         g.const(np.array([1], np.int64)))
            shape = g.op("Concat", batch, g.const(np.array([1, cfg.embed_dim], np.int64)), axis=0)
            parts.insert(0, g.op("Expand", token, shape))
        h = g.op("Concat", *parts, axis=1)
        for l in range(cfg.n_layers):
            h = self.block(l, h, "step")
        h = g.op("Slice", h, g.const(np.array([-T], np.int64)),
                 g.const(np.array([self.n_tokens], np.int64)), g.const(np.array([1], np.int64)))
        h = g.op("Mul", self.rms(g, h), g.const(_numpy(den.norm_gain), "norm_gain"))
        out = self.linear(g, h, den.head_w, den.head_b, "head")
        g.op("Add", g.op("Mul", "x", c_skip), g.op("Mul", out, c_out), out="denoised")
        graph = g.graph("mode_cached_denoiser", inputs, [helper.make_tensor_value_info(
            "denoised", TensorProto.FLOAT, ["batch", T, A])])
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                                 producer_name="mode")
