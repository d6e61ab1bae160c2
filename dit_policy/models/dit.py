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


def layer_norm(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """nn.LayerNorm.forward without the module call (the same F.layer_norm)."""
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


class Modules:
    """How the trunk applies its Linear layers and FFNs: as module calls, what training (autograd, FSDP's
    hooks on the blocks, peft's LoRA wrappers) and the plain inference path run. The fast inference path
    (`dit_policy.models.fast.FastOps`) passes an object with the same three methods that runs the same
    products on transposed weight copies; everything else of the trunk is this file's code in both."""

    def linear(self, x: torch.Tensor, layer: nn.Module) -> torch.Tensor:
        return layer(x)

    def qkv(self, x: torch.Tensor, attn: Attention) -> tuple[torch.Tensor, torch.Tensor]:
        """Self-attention's projections of x (B, N, D): q (B, N, D), kv (B, N, 2D)."""
        return self.linear(x, attn.q), self.linear(x, attn.kv)

    def mlp(self, x: torch.Tensor, mlp: nn.Module) -> torch.Tensor:
        return mlp(x)


MODULES = Modules()


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)  # (B, N, h*d) -> (B, h, N, d)


def split_kv(kv: torch.Tensor, heads: int) -> tuple[torch.Tensor, torch.Tensor]:
    b, m, d2 = kv.shape
    k, v = kv.view(b, m, 2, heads, d2 // (2 * heads)).permute(2, 0, 3, 1, 4)  # (B, M, 2*h*d) -> 2 x (B, h, M, d)
    return k, v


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
        return split_kv(self.kv(ctx), self.heads)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None, ops: Modules = MODULES) -> torch.Tensor:
        """x (B, N, D) queries -> (B, N, D). Keys/values: from x (self-attention: `ctx` and `kv` None), from
        `ctx` (B, M, D), or `kv` already projected from the context (`project_kv`, e.g. once per chunk).
        `mask` (B, M): True = a key to attend to."""
        if kv is None and ctx is None:
            q, kv_x = ops.qkv(x, self)  # (B, N, D), (B, N, 2D)
            k, v = split_kv(kv_x, self.heads)  # (B, h, N, d)
        else:
            q = ops.linear(x, self.q)  # (B, N, D)
            k, v = kv if kv is not None else self.project_kv(ctx)  # (B, h, M, d)
        attn_mask = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, M), True = attend
        out = F.scaled_dot_product_attention(split_heads(q, self.heads), k, v, attn_mask=attn_mask,
                                             dropout_p=self.dropout if self.training else 0.0)  # (B, h, N, d)
        b, _, n, _ = out.shape
        return ops.linear(out.transpose(1, 2).reshape(b, n, -1), self.proj)  # (B, N, D)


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
        # x (B, H, D) action tokens; c (B, D) condition -> its 9 modulations (B, 1, 9D), inside the block
        # (the FSDP unit) so that its sharded adaLN weights are gathered; the rest: see `run`
        return self.run(x, self.adaLN(c)[:, None], ctx, ctx_mask, x_mask, route_in, moe_stats, moe_cache, ctx_kv)

    def run(self, x: torch.Tensor, mods: torch.Tensor, ctx: torch.Tensor | None, ctx_mask: torch.Tensor | None,
            x_mask: torch.Tensor | None = None, route_in: torch.Tensor | None = None,
            moe_stats: MoEStats | None = None, moe_cache: RoutingCache | None = None,
            ctx_kv: tuple[torch.Tensor, torch.Tensor] | None = None, ops: Modules = MODULES) -> torch.Tensor:
        """The block given its modulations `mods` (B, 1, 9D) (`forward`'s, or precomputed for a whole chunk by
        the fast path). x (B, H, D) action tokens; ctx (B, M, D) context tokens, or `ctx_kv` this block's
        cross-attention keys/values of them (`context_kv`, once per chunk); ctx_mask (B, M); x_mask (B, H)
        True = an action token other action tokens may attend to (None = all); route_in (B, D) what a noise
        router reads; moe_stats / moe_cache: see MoEFFN.forward; `ops`: how Linear layers run."""
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mods.chunk(9, dim=-1)  # 9 x (B, 1, D)
        x = x + g1 * self.attn.forward(modulate(layer_norm(self.norm1, x), sh1, sc1), mask=x_mask, ops=ops)
        h = modulate(layer_norm(self.norm2, x), sh2, sc2)
        if ctx_kv is None:
            x = x + g2 * self.cross.forward(h, self.ctx_norm(ctx), ctx_mask, ops=ops)
        else:
            x = x + g2 * self.cross.forward(h, None, ctx_mask, kv=ctx_kv, ops=ops)
        h = modulate(layer_norm(self.norm3, x), sh3, sc3)
        if isinstance(self.mlp, MoEFFN):
            return x + g3 * self.mlp(h, route_in, moe_stats, moe_cache)
        return x + g3 * ops.mlp(h, self.mlp)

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
        temb = self.time_embedding(t, cond.dtype)  # (B, D)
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

    def time_embedding(self, t: torch.Tensor, dtype: torch.dtype, ops: Modules = MODULES) -> torch.Tensor:
        """Timesteps t (N,) -> their embedding (N, D) (diffusers' sinusoid, then TimestepEmbedding's MLP)."""
        te = self.t_embed
        return ops.linear(te.act(ops.linear(self.t_proj(t).to(dtype), te.linear_1)), te.linear_2)

    def conditioning(self, t: torch.Tensor, cond: torch.Tensor, ops: Modules = MODULES) -> tuple:
        """Everything of a step that depends only on (t, cond), t (N,), cond (N, D) -> (route_in (N, D),
        [per block its modulations (N, 1, 9D)], the final layer's (N, 1, 2D)): what `forward` computes inside
        the blocks, here for `step` (the fast path runs it once for all of a chunk's steps)."""
        temb = self.time_embedding(t, cond.dtype, ops)  # (N, D)
        c = temb + cond  # (N, D)
        silu_c = F.silu(c)  # the SiLU of every adaLN Sequential, once
        route_in = c if self.moe is not None and self.moe.router_cond else temb
        mods = [ops.linear(silu_c, block.adaLN[-1])[:, None] for block in self.blocks]  # (N, 1, 9D) each
        return route_in, mods, ops.linear(silu_c, self.final_adaLN[-1])[:, None]  # ..., (N, 1, 2D)

    def step(self, tokens: torch.Tensor, t: torch.Tensor, pre: tuple, ctx_kv: list[tuple[torch.Tensor, torch.Tensor]],
             ctx_mask: torch.Tensor | None, moe_cache: RoutingCache | None = None,
             ops: Modules = MODULES) -> torch.Tensor:
        """`forward` at inference (no padding, no MoE statistics) from this step's `conditioning` `pre` and
        every block's context keys/values `ctx_kv` (`context_kv`, once per chunk): tokens (B, H, D) ->
        (B, H, D). `ctx_mask` None: every context token is attended to."""
        x = tokens + self.pos[:, : tokens.shape[1]]  # (B, H, D)
        route_in, mods, final = pre
        step = moe_cache.begin(t) if moe_cache is not None and self.noise_routed else None
        for block, kv, mod in zip(self.blocks, ctx_kv, mods):
            x = block.run(x, mod, None, ctx_mask, None, route_in, None, step, kv, ops)
        shift, scale = final.chunk(2, dim=-1)  # 2 x (B, 1, D)
        return modulate(layer_norm(self.final_norm, x), shift, scale)  # (B, H, D)

    def context_kv(self, ctx: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every block's cross-attention keys/values of the context (B, M, D): [(B, h, M, d) x 2] per block."""
        return [block.context_kv(ctx) for block in self.blocks]
