"""The DiT denoiser trunk over action tokens, with AdaLN-Zero conditioning and cross-attention.

Size presets are named factories in a registry (`dit_tiny`, `dit_s`, `dit_b`, `dit_l`); `dit_dims` picks
one by name and applies per-field overrides. A duplicate registration is an error. `DiTConfig` is the trunk's
config schema (`policy.dit`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from einops import rearrange
from timm.layers import Mlp
from torch import nn

from dit_policy.models.moe import MoEConfig, MoEFFN, MoEStats, RoutingCache, expert_hidden
from dit_policy.registry import Registry
from dit_policy.schema import check as _check

DIT_PRESETS = Registry("DiT size")  # name -> () -> {"width", "depth", "heads"}


def register_dit(name: str):
    """Decorator: register a DiT size preset under `name` (a second one of that name is an error)."""
    return DIT_PRESETS.register(name)


@register_dit("tiny")
def dit_tiny() -> dict:
    return {"width": 32, "depth": 2, "heads": 2}


@register_dit("s")
def dit_s() -> dict:
    return {"width": 128, "depth": 4, "heads": 4}


@register_dit("b")
def dit_b() -> dict:
    return {"width": 256, "depth": 8, "heads": 8}


@register_dit("l")
def dit_l() -> dict:
    return {"width": 512, "depth": 12, "heads": 8}


def dit_dims(size: str, width: int | None = None, depth: int | None = None, heads: int | None = None) -> dict:
    """Preset dims for `size`, with non-None overrides applied."""
    dims = DIT_PRESETS.build(size)
    dims.update({k: v for k, v in {"width": width, "depth": depth, "heads": heads}.items() if v is not None})
    if dims["width"] % dims["heads"]:
        raise ValueError(f"DiT width {dims['width']} is not divisible by heads {dims['heads']}")
    return dims


@dataclass
class DiTConfig:
    """Denoiser trunk. `size` picks a named preset; non-null fields override it.

    Args:
        size: preset name registered in dit_policy.models.dit (tiny | s | b | l).
        width: token width d (null = preset).
        depth: number of DiT blocks (null = preset).
        heads: attention heads (null = preset).
        mlp_ratio: FFN hidden width / d.
        dropout: attention/FFN dropout.
        moe: the optional mixture-of-experts FFN (off by default).
    """

    size: str = "s"
    width: int | None = None
    depth: int | None = None
    heads: int | None = None
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    moe: MoEConfig = field(default_factory=MoEConfig)

    def __post_init__(self) -> None:
        if not self.moe.enabled:
            return
        if self.size in DIT_PRESETS:  # an unknown size is reported by the model with the valid names
            depth = dit_dims(self.size, depth=self.depth)["depth"]
            _check(self.moe.every <= depth, "policy.dit.moe.every",
                   f"{self.moe.every} leaves no MoE layer in a {depth}-block trunk (must be <= depth)")


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift  # x (B, N, D), shift/scale (B, 1, D)


class Attention(nn.Module):
    """Multi-head attention (self when `ctx` is None, else cross) on scaled_dot_product_attention."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def project_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context (B, M, D) -> keys, values (B, h, M, d) each."""
        k, v = rearrange(self.kv(ctx), "b m (two h d) -> two b h m d", two=2, h=self.heads)  # (B, h, M, d)
        return k, v

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None):
        """`kv`: keys and values already projected from the context (`project_kv`), e.g. once per chunk."""
        q = rearrange(self.q(x), "b n (h d) -> b h n d", h=self.heads)  # (B, h, N, d)
        k, v = kv if kv is not None else self.project_kv(x if ctx is None else ctx)  # (B, h, M, d)
        attn_mask = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, M), True = attend
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))  # (B, N, D)


class DiTBlock(nn.Module):
    """Self-attention over action tokens, cross-attention to context tokens, FFN; each AdaLN-Zero gated.

    With `moe` the FFN is a mixture of experts (`MoEFFN`, still named `mlp`), so the block stays the FSDP wrap
    unit and its expert Linears keep LoRA-targetable names (mlp.experts.<i>.fc1 / fc2, mlp.shared.fc1 / fc2).
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0,
                 moe: MoEConfig | None = None, index: int = 0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ctx_norm = nn.LayerNorm(dim, eps=1e-6)
        self.cross = Attention(dim, heads, dropout)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        if moe is not None:
            self.mlp = MoEFFN(dim, expert_hidden(dim, mlp_ratio, moe), moe, dropout, layer=index)
        else:
            self.mlp = Mlp(dim, int(dim * mlp_ratio), act_layer=lambda: nn.GELU(approximate="tanh"), drop=dropout)
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim))

    def forward(self, x: torch.Tensor, c: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor | None,
                x_mask: torch.Tensor | None = None, route_in: torch.Tensor | None = None,
                moe_stats: MoEStats | None = None, moe_cache: RoutingCache | None = None,
                ctx_kv: tuple[torch.Tensor, torch.Tensor] | None = None):
        # x (B, H, D) action tokens; c (B, D) condition; ctx (B, M, D) context tokens; ctx_mask (B, M);
        # ctx_kv: this block's cross-attention keys/values of ctx (`context_kv`), computed once per chunk;
        # x_mask (B, H) True = an action token other action tokens may attend to (None = all);
        # route_in (B, D) what a noise router reads; moe_stats / moe_cache: see MoEFFN.forward
        mods = self.adaLN(c)[:, None].chunk(9, dim=-1)  # 9 x (B, 1, D)
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mods
        x = x + g1 * self.attn(modulate(self.norm1(x), sh1, sc1), mask=x_mask)
        if ctx_kv is None:
            x = x + g2 * self.cross(modulate(self.norm2(x), sh2, sc2), self.ctx_norm(ctx), ctx_mask)
        else:
            x = x + g2 * self.cross(modulate(self.norm2(x), sh2, sc2), None, ctx_mask, kv=ctx_kv)
        h = modulate(self.norm3(x), sh3, sc3)
        if isinstance(self.mlp, MoEFFN):
            return x + g3 * self.mlp(h, route_in, moe_stats, moe_cache)
        return x + g3 * self.mlp(h)

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context tokens (B, M, D) -> this block's cross-attention keys, values (B, h, M, d): they depend
        on neither the noisy actions nor the time, so inference computes them once per chunk."""
        return self.cross.project_kv(self.ctx_norm(ctx))


class DiT(nn.Module):
    """Diffusion-transformer trunk over H action tokens.

    Token sequence and attention:
        action tokens  a_1..a_H (B, H, D): embedded noisy actions + learned position embedding;
                       they self-attend to each other (no causal mask) in every block. Padded steps
                       (`action_pad`, True past the end of a demonstration in training) are masked out as
                       keys, so they cannot influence the real steps' outputs; a padded step's query still
                       attends to the real steps (no all-masked row), and its output is left to the loss
                       mask. A sample whose steps are all padded keeps all its keys (nothing to protect).
        context tokens (B, M, D): language tokens and observation tokens, projected to D by the policy;
                       action tokens cross-attend to them in every block; they are not updated.
        condition c    (B, D) = timestep embedding + pooled observation/language embedding; it drives the
                       AdaLN-Zero shift/scale/gate of every sub-layer and of the final norm.
    With `moe` enabled, the FFN of blocks i with i % moe.every == moe.every - 1 is a mixture of experts
    routed per token (router=token) or per sample from the timestep embedding (router=noise; + c with
    router_cond); see dit_policy.models.moe.
    Input and output projections belong to the embodiment adapters (in the policy), so the trunk is
    shared across robots. With AdaLN-Zero init every block is the identity and the output is zero.
    """

    def __init__(self, width: int, depth: int, heads: int, horizon: int, mlp_ratio: float = 4.0,
                 dropout: float = 0.0, moe: MoEConfig | None = None):
        super().__init__()
        self.width, self.horizon = width, horizon
        self.moe = moe if moe is not None and moe.enabled else None
        self.pos = nn.Parameter(torch.zeros(1, horizon, width))
        self.t_proj = Timesteps(width, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.t_embed = TimestepEmbedding(width, width)
        self.blocks = nn.ModuleList(
            DiTBlock(width, heads, mlp_ratio, dropout, self.moe if self.is_moe_block(i) else None, index=i)
            for i in range(depth))
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_adaLN = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.initialize_weights()

    def is_moe_block(self, i: int) -> bool:
        return self.moe is not None and i % self.moe.every == self.moe.every - 1

    @property
    def noise_routed(self) -> bool:
        """Whether the trunk has MoE layers with the noise router (whose inference can use a RoutingCache)."""
        return self.moe is not None and self.moe.router == "noise"

    def initialize_weights(self) -> None:
        """All trunk init in one place."""

        def _basic(m: nn.Module) -> None:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

        self.apply(_basic)
        nn.init.normal_(self.pos, std=0.02)
        for lin in (self.t_embed.linear_1, self.t_embed.linear_2):
            nn.init.normal_(lin.weight, std=0.02)
        # AdaLN-Zero: modulation starts at zero, so every gate is 0 and each block is the identity at init;
        # training then opens the residual branches gradually, which keeps deep stacks stable.
        for block in self.blocks:
            nn.init.zeros_(block.adaLN[-1].weight)
            nn.init.zeros_(block.adaLN[-1].bias)
        nn.init.zeros_(self.final_adaLN[-1].weight)
        nn.init.zeros_(self.final_adaLN[-1].bias)
        # MoE routers start near uniform (small logits, as in Switch / Mixtral) so no expert wins by its init
        for block in self.blocks:
            if isinstance(block.mlp, MoEFFN):
                nn.init.normal_(block.mlp.router.weight, std=0.02)
                nn.init.zeros_(block.mlp.router.bias)

    def forward(self, tokens: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, ctx: torch.Tensor,
                ctx_mask: torch.Tensor | None = None, action_pad: torch.Tensor | None = None,
                moe_stats: MoEStats | None = None, moe_cache: RoutingCache | None = None,
                ctx_kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
        """tokens (B, H, D) embedded noisy actions, t (B,) timesteps, cond (B, D), ctx (B, M, D) -> (B, H, D).

        `ctx_mask` (B, M): True = a context token to attend to. `action_pad` (B, H): True = a padded action
        step, which no action token attends to (None: no padding, as at inference).
        `moe_stats` collects each MoE layer's losses and usage; `moe_cache` (a RoutingCache) makes
        noise-routed MoE layers route once per t and run their chosen experts densely (inference).
        `ctx_kv` (from `context_kv`): every block's cross-attention keys/values, precomputed once per chunk.
        """
        x = tokens + self.pos[:, : tokens.shape[1]]  # (B, H, D)
        temb = self.t_embed(self.t_proj(t).to(cond.dtype))  # (B, D)
        c = temb + cond  # (B, D)
        route_in = c if self.moe is not None and self.moe.router_cond else temb  # what a noise router reads
        step = moe_cache.begin(t) if moe_cache is not None and self.noise_routed else None
        x_mask = None
        if action_pad is not None:  # keys to attend to; an all-padded sample keeps them all (no empty row)
            x_mask = ~action_pad | action_pad.all(dim=1, keepdim=True)  # (B, H)
        for i, block in enumerate(self.blocks):
            x = block(x, c, ctx, ctx_mask, x_mask, route_in, moe_stats, step, None if ctx_kv is None else ctx_kv[i])
        shift, scale = self.final_adaLN(c)[:, None].chunk(2, dim=-1)  # 2 x (B, 1, D)
        return modulate(self.final_norm(x), shift, scale)  # (B, H, D)

    def context_kv(self, ctx: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every block's cross-attention keys/values of the context (B, M, D): [(B, h, M, d) x 2] per block."""
        return [block.context_kv(ctx) for block in self.blocks]
