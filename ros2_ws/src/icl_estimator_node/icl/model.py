"""The paper's estimator: a small decoder-only transformer, one readable file (nanoGPT style).

Pre-LayerNorm blocks without biases, causal self-attention over the last `context` steps, and a
linear head on the last token (optionally plus the fed-back estimate: `residual_feedback`). Reference configuration: 8 layers, 4 heads, d_model 16, MLP 64,
context 10, 5 inputs (i_alpha, i_beta, v_alpha, v_beta, previous estimate) -> ~25k parameters.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class ModelConfig:
    n_in: int = 5
    n_out: int = 1
    n_layer: int = 8
    n_head: int = 4
    d_model: int = 16
    d_mlp: int = 64
    context: int = 10
    # True: the head predicts the correction to the fed-back estimate (last token's 5th input), so a
    # small model keeps full precision at high speed where the target spans 0-4000 rpm; the paper's = False
    residual_feedback: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


class LayerNorm(nn.Module):
    """LayerNorm with a weight and no bias (the paper's blocks carry no biases)."""

    def __init__(self, d: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(d))

    def forward(self, x):
        return F.layer_norm(x, self.weight.shape, self.weight, None, 1e-5)


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        assert cfg.d_model % cfg.n_head == 0
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=False)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model, bias=False)
        self.register_buffer("mask", torch.triu(torch.full((cfg.context, cfg.context), float("-inf")), 1),
                             persistent=False)
        self.fused = True  # fused kernel for training; the explicit form exports to a leaner ONNX graph

    def forward(self, x):
        b, t, d = x.shape
        hd = d // self.n_head
        q, k, v = self.qkv(x).split(d, dim=2)
        q, k, v = (z.view(b, t, self.n_head, hd).transpose(1, 2) for z in (q, k, v))
        if self.fused:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        else:
            att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(hd)) + self.mask[:t, :t]
            y = torch.softmax(att, dim=-1) @ v
        return self.proj(y.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln1 = LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln2 = LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_mlp, bias=False), nn.GELU(),
                                 nn.Linear(cfg.d_mlp, cfg.d_model, bias=False))

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class SpeedTransformer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.embed = nn.Linear(cfg.n_in, cfg.d_model)
        self.pos = nn.Parameter(torch.zeros(cfg.context, cfg.d_model))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, cfg.n_out)
        self.apply(self._init)
        for name, p in self.named_parameters():
            if name.endswith("proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * cfg.n_layer))

    @staticmethod
    def _init(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.02 * 5)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, x):
        """x: (batch, t <= context, n_in) normalised inputs -> (batch, n_out) for the last token."""
        t = x.shape[1]
        h = self.embed(x) + self.pos[-t:]
        for blk in self.blocks:
            h = blk(h)
        y = self.head(self.ln_f(h[:, -1]))
        return y + x[:, -1, -1:] if self.cfg.residual_feedback else y

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
