"""The fast inference path of the DiT policy: one denoising chunk with as little per-step work as possible.

What the plain path (`Policy.predict_action_chunk(..., fast=False)`: the trunk's modules called through the
objective's sampler) repeats in every denoising step, and what this one does instead:
    cross-attention keys/values   LayerNorm + kv projection of the whole context, in every block and step
                                  -> once per chunk (`DiT.context_kv`); they depend on neither x_t nor t
    module calls                  ~25 nn.Module __call__s and 5 einops parses per block and step
                                  -> the same torch functions called directly on the same weights
    sampler                       diffusers' DDIMScheduler.step (config look-ups, variance, Python per step)
                                  -> its coefficients precomputed per chunk as the same 0-d tensors; the
                                  same tensor ops in the same order (eta = 0, x0 clipped)
    step-time tensors             `torch.full` of t per step -> built once per chunk
Every numeric op is the one the plain path runs, on the same shapes and in the same order, so on one machine
the two paths agree to float rounding (tested to 1e-5; in practice bit for bit) and evaluation results do not
move. MoE blocks call their own `mlp` (routing cache and all). An objective other than ddpm/flow is sampled by
its own `sample` with the fast model function. `compile=True` wraps the trunk step in `torch.compile`
(`policy.compile_inference`, off by default; it recompiles per batch size).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from dit_policy.diffusion import DDPM, Objective, RectifiedFlow, start_noise
from dit_policy.models.dit import DiT
from dit_policy.models.moe import MoEFFN, RoutingCache


def linear(x: torch.Tensor, layer: torch.nn.Module) -> torch.Tensor:
    """nn.Linear.forward without the module call; any other layer (a peft LoRA wrapper of a fine-tune, whose
    `weight` is only the base weight) is called as a module."""
    if type(layer) is torch.nn.Linear:
        return F.linear(x, layer.weight, layer.bias)
    return layer(x)


def _heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)  # (B, h, N, d), the layout einops gives


def trunk_step(trunk: DiT, tokens: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
               ctx_kv: list[tuple[torch.Tensor, torch.Tensor]], ctx_mask: torch.Tensor | None,
               moe_cache: RoutingCache | None = None) -> torch.Tensor:
    """`DiT.forward` at inference (eval mode, no padding, no MoE statistics) with precomputed context keys and
    values, written with direct torch calls. tokens (B, H, D), t (B,), cond (B, D) -> (B, H, D)."""
    x = tokens + trunk.pos[:, : tokens.shape[1]]  # (B, H, D)
    te = trunk.t_embed
    temb = linear(te.act(linear(trunk.t_proj(t).to(cond.dtype), te.linear_1)), te.linear_2)  # (B, D)
    c = temb + cond  # (B, D)
    silu_c = F.silu(c)
    route_in = c if trunk.moe is not None and trunk.moe.router_cond else temb
    step = moe_cache.begin(t) if moe_cache is not None and trunk.noise_routed else None
    attn_mask = None if ctx_mask is None else ctx_mask[:, None, None, :]  # (B, 1, 1, M)
    b, n, d = x.shape
    for block, (k_c, v_c) in zip(trunk.blocks, ctx_kv):
        heads = block.attn.heads
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = linear(silu_c, block.adaLN[-1])[:, None].chunk(9, dim=-1)
        # self-attention over the action tokens
        h = F.layer_norm(x, (d,), None, None, block.norm1.eps) * (1 + sc1) + sh1
        q = _heads(linear(h, block.attn.q), heads)  # (B, h, H, d)
        k, v = linear(h, block.attn.kv).view(b, n, 2, heads, d // heads).permute(2, 0, 3, 1, 4)  # (B, h, H, d)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=None, dropout_p=0.0)
        x = x + g1 * linear(out.transpose(1, 2).reshape(b, n, d), block.attn.proj)
        # cross-attention to the context (keys/values computed once per chunk)
        h = F.layer_norm(x, (d,), None, None, block.norm2.eps) * (1 + sc2) + sh2
        q = _heads(linear(h, block.cross.q), heads)
        out = F.scaled_dot_product_attention(q, k_c, v_c, attn_mask=attn_mask, dropout_p=0.0)
        x = x + g2 * linear(out.transpose(1, 2).reshape(b, n, d), block.cross.proj)
        # FFN
        h = F.layer_norm(x, (d,), None, None, block.norm3.eps) * (1 + sc3) + sh3
        if isinstance(block.mlp, MoEFFN):
            x = x + g3 * block.mlp(h, route_in, None, step)
        else:
            mlp = block.mlp
            x = x + g3 * linear(mlp.norm(mlp.act(linear(h, mlp.fc1))), mlp.fc2)
    shift, scale = linear(silu_c, trunk.final_adaLN[-1])[:, None].chunk(2, dim=-1)  # 2 x (B, 1, D)
    return F.layer_norm(x, (d,), None, None, trunk.final_norm.eps) * (1 + scale) + shift  # (B, H, D)


class SamplingPlan:
    """The sampler's per-step constants for (objective, steps, batch, device), built once per chunk.

    ddpm: DDIM (eta = 0) exactly as diffusers' DDIMScheduler.step computes it, with the same 0-d coefficient
    tensors: x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t), clipped; x <- sqrt(a_prev) x0 + sqrt(1 - a_prev) eps.
    flow: Euler on t_k = 1 - k/K, x <- x + (t_{k+1} - t_k) v, as RectifiedFlow.sample.
    """

    def __init__(self, objective: Objective, steps: int, batch: int, device: torch.device | str):
        self.kind = objective.name if isinstance(objective, (DDPM, RectifiedFlow)) else "other"
        self.t: list[torch.Tensor] = []  # per step, the trunk's time input (B,)
        self.coef: list[tuple] = []
        if isinstance(objective, DDPM):
            sched = objective.sample_scheduler
            sched.set_timesteps(steps, device=device)
            ratio = sched.config.num_train_timesteps // sched.num_inference_steps
            clip = sched.config.clip_sample_range if sched.config.clip_sample else None
            self.clip = clip
            for t in sched.timesteps:
                t = int(t)
                prev = t - ratio
                a_t = sched.alphas_cumprod[t]
                a_prev = sched.alphas_cumprod[prev] if prev >= 0 else sched.final_alpha_cumprod
                beta_t = 1 - a_t
                # diffusers: (1 - a_prev - std_dev_t ** 2) ** 0.5 with std_dev_t = eta * ... = 0
                self.coef.append((beta_t ** 0.5, a_t ** 0.5, a_prev ** 0.5, (1 - a_prev) ** 0.5))
                self.t.append(torch.full((batch,), t, device=device, dtype=torch.long))
        elif isinstance(objective, RectifiedFlow):
            ts = torch.linspace(1.0, 0.0, steps + 1)
            for t, t_next in zip(ts[:-1].tolist(), ts[1:].tolist()):
                self.t.append(torch.full((batch,), t * objective.time_scale, device=device, dtype=torch.float32))
                self.coef.append((t_next - t,))

    def run(self, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """Integrate from the start noise x (B, H, A) to x0, calling fn(x_t, t) once per step."""
        if self.kind == "ddpm":
            for t, (sq_beta, sq_a, sq_a_prev, sq_dir) in zip(self.t, self.coef):
                eps = fn(x, t)
                x0 = (x - sq_beta * eps) / sq_a
                if self.clip is not None:
                    x0 = x0.clamp(-self.clip, self.clip)
                x = sq_a_prev * x0 + sq_dir * eps
            return x
        for t, (dt,) in zip(self.t, self.coef):
            x = x + dt * fn(x, t)
        return x


def sample_chunk(objective: Objective, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                 shape: tuple[int, int, int], device: torch.device | str, generator, steps: int) -> torch.Tensor:
    """objective.sample(fn, shape, device, generator, steps) with the per-step Python removed (ddpm, flow)."""
    plan = SamplingPlan(objective, steps, shape[0], device)
    if plan.kind == "other":
        return objective.sample(fn, shape, device, generator, steps)
    return plan.run(fn, start_noise(shape, device, generator))
