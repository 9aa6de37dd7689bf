"""NWM's CDiT written in PyTorch, for side-by-side timing only (`pip install -e ".[bench]"`).

The architecture and state_dict key names are NWM's (docs/design.md §2): timm-style self-attention
(`attn.qkv`, `attn.proj`, computed with `F.scaled_dot_product_attention` as timm's fused path
does), `nn.MultiheadAttention(add_bias_kv=True, batch_first=True)` for the cross-attention
(`cttn.*`), `adaLN_modulation = Sequential(SiLU, Linear)`, `mlp.fc1/fc2` with tanh GELU. Tensors are
NCHW as in NWM. `experiments/bench_vs_torch.py` proves it equal to NWM's forward on the fixture
`cdit_io.npz` before timing it. The library never imports this module.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

FREQ_DIM = 256


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class TimestepEmbedder(nn.Module):
    """Sinusoid (cosines first) -> Linear -> SiLU -> Linear; keys mlp.0, mlp.2."""

    def __init__(self, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(FREQ_DIM, dim), nn.SiLU(), nn.Linear(dim, dim))

    @staticmethod
    def timestep_embedding(t, dim=FREQ_DIM, max_period=10000.0):
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
        args = t.float()[:, None] * freqs[None]
        return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)

    def forward(self, t):
        return self.mlp(self.timestep_embedding(t))


class ActionEmbedder(nn.Module):
    def __init__(self, h: int):
        super().__init__()
        self.x_emb = TimestepEmbedder(h // 3)
        self.y_emb = TimestepEmbedder(h // 3)
        self.angle_emb = TimestepEmbedder(h - 2 * (h // 3))

    def forward(self, y):
        return torch.cat([self.x_emb(y[:, 0]), self.y_emb(y[:, 1]), self.angle_emb(y[:, 2])], dim=-1)


class PatchEmbed(nn.Module):
    def __init__(self, p: int, c: int, h: int):
        super().__init__()
        self.proj = nn.Conv2d(c, h, kernel_size=p, stride=p)

    def forward(self, x):  # (B, C, H, W) -> (B, N, h)
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, h: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(h, 3 * h)
        self.proj = nn.Linear(h, h)

    def forward(self, x):
        b, n, h = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, h // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, h))


class Mlp(nn.Module):
    def __init__(self, h: int, mh: int):
        super().__init__()
        self.fc1 = nn.Linear(h, mh)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(mh, h)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class CDiTBlock(nn.Module):
    def __init__(self, h: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(h, heads)
        self.norm2 = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.norm_cond = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.cttn = nn.MultiheadAttention(h, heads, add_bias_kv=True, bias=True, batch_first=True)
        self.norm3 = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(h, 11 * h))
        self.mlp = Mlp(h, int(h * mlp_ratio))

    def forward(self, x, c, x_cond):
        (shift_msa, scale_msa, gate_msa, shift_cx, scale_cx, shift_ca, scale_ca, gate_ca, shift_mlp, scale_mlp,
         gate_mlp) = self.adaLN_modulation(c).chunk(11, dim=1)
        x = x + gate_msa.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift_msa, scale_msa))
        xc = modulate(self.norm_cond(x_cond), shift_cx, scale_cx)
        q = modulate(self.norm2(x), shift_ca, scale_ca)
        x = x + gate_ca.unsqueeze(1) * self.cttn(query=q, key=xc, value=xc, need_weights=False)[0]
        return x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm3(x), shift_mlp, scale_mlp))


class FinalLayer(nn.Module):
    def __init__(self, h: int, p: int, c_out: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(h, p * p * c_out)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(h, 2 * h))

    def forward(self, x, c):
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class CDiT(nn.Module):
    """forward(x (B, C, H, W), t (B,), y (B, 3), x_cond (B, ctx, C, H, W), rel_t (B,)) -> (B, C_out, H, W)."""

    def __init__(self, input_size=28, patch_size=2, in_channels=4, hidden_size=1152, depth=28, num_heads=16,
                 mlp_ratio=4.0, context_size=4, learn_sigma=True):
        super().__init__()
        h, p = hidden_size, patch_size
        self.p, self.c_out, self.ctx = p, in_channels * (2 if learn_sigma else 1), context_size
        n = (input_size // p) ** 2
        self.x_embedder = PatchEmbed(p, in_channels, h)
        self.t_embedder = TimestepEmbedder(h)
        self.y_embedder = ActionEmbedder(h)
        self.pos_embed = nn.Parameter(torch.zeros(context_size + 1, n, h))
        self.blocks = nn.ModuleList([CDiTBlock(h, num_heads, mlp_ratio) for _ in range(depth)])
        self.final_layer = FinalLayer(h, p, self.c_out)
        self.time_embedder = TimestepEmbedder(h)  # registered last, as in NWM's state_dict order

    def unpatchify(self, x):
        b, n, _ = x.shape
        g, p, c = int(math.isqrt(n)), self.p, self.c_out
        x = x.reshape(b, g, g, p, p, c)
        return torch.einsum("nhwpqc->nchpwq", x).reshape(b, c, g * p, g * p)

    def forward(self, x, t, y, x_cond, rel_t):
        b = x.shape[0]
        x = self.x_embedder(x) + self.pos_embed[self.ctx:]
        xc = self.x_embedder(x_cond.flatten(0, 1)).unflatten(0, (b, self.ctx)) + self.pos_embed[: self.ctx]
        xc = xc.flatten(1, 2)
        c = self.t_embedder(t) + self.time_embedder(rel_t) + self.y_embedder(y)
        for block in self.blocks:
            x = block(x, c, xc)
        return self.unpatchify(self.final_layer(x, c))
