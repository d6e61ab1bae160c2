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


class WeightCache:
    """Contiguous transposed copies W^T (in, out) of Linear weights, for `torch.addmm(bias, x, W^T)`.

    At the trunk's sizes (16 action tokens at batch 1) F.linear's x @ W^T on the stored (out, in) weight runs
    ~1.5-2x slower on this CPU's BLAS than the same product on a contiguous (in, out) copy. A copy is made on
    first use and made again whenever its weight changes: each entry keeps the weight itself (no id reuse), its
    storage pointer and its version counter, which every in-place write bumps (optimizer steps,
    load_state_dict, EMA copies). `fused` concatenates several layers' copies along the output (self-attention
    q and kv: one matmul instead of two).
    """

    def __init__(self) -> None:
        self._entries: dict[tuple[int, ...], tuple] = {}

    @staticmethod
    def _stamp(weights: tuple[torch.Tensor, ...]) -> tuple:
        return tuple((w._version, w.data_ptr()) for w in weights)

    def fused(self, layers: tuple[torch.nn.Linear, ...]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> (W^T (in, sum of outs), bias (sum of outs,) or None) of the layers, side by side."""
        weights = tuple(layer.weight for layer in layers)
        key = tuple(id(w) for w in weights)
        hit = self._entries.get(key)
        stamp = self._stamp(weights)
        if hit is None or any(a is not b for a, b in zip(hit[0], weights)) or hit[1] != stamp:
            wt = torch.cat([w.detach().t() for w in weights], dim=1).contiguous()  # (in, out)
            biases = [layer.bias for layer in layers]
            bias = None if any(b is None for b in biases) else torch.cat([b.detach() for b in biases])
            hit = (weights, stamp, wt, bias)
            self._entries[key] = hit
        return hit[2], hit[3]


def plain_linear(layer: torch.nn.Module) -> bool:
    return type(layer) is torch.nn.Linear


def linear(x: torch.Tensor, layer: torch.nn.Module, wc: WeightCache | None = None) -> torch.Tensor:
    """nn.Linear.forward without the module call (through `wc`'s transposed weight when given); any other
    layer (a peft LoRA wrapper of a fine-tune, whose `weight` is only the base weight) is called as a module."""
    if not plain_linear(layer):
        return layer(x)
    if wc is None:
        return F.linear(x, layer.weight, layer.bias)
    return fused_linear(x, (layer,), wc)


def fused_linear(x: torch.Tensor, layers: tuple[torch.nn.Linear, ...], wc: WeightCache) -> torch.Tensor:
    """x (..., in) -> the layers' outputs side by side (..., sum of outs), one addmm on W^T copies."""
    wt, bias = wc.fused(layers)
    x2 = x.reshape(-1, x.shape[-1])  # (N, in)
    y = torch.addmm(bias, x2, wt) if bias is not None else x2 @ wt  # (N, out)
    return y.view(*x.shape[:-1], wt.shape[1])


class TimeConditioning:
    """Everything of a denoising step that depends only on (t, cond), for all the chunk's steps at once.

    Per step the trunk needs c = t_embed(t) + cond, SiLU(c), every block's AdaLN modulations and the final
    layer's shift/scale: ~6 + depth + 1 small matmuls on B rows. They do not depend on x_t, so `prepare` runs
    them once on the K*B rows of all K steps (a few matmuls in all); `get(t)` returns a step's share by its
    time value (the sampler's t is one value per step, shared by the batch).
    """

    def __init__(self, trunk: DiT, ts: list[torch.Tensor], cond: torch.Tensor, wc: WeightCache | None):
        k, b = len(ts), cond.shape[0]
        t_all = torch.cat(ts)  # (K*B,)
        te = trunk.t_embed
        temb = linear(te.act(linear(trunk.t_proj(t_all).to(cond.dtype), te.linear_1, wc)), te.linear_2, wc)
        c = temb + cond.repeat(k, 1)  # (K*B, D)
        silu_c = F.silu(c)
        route_in = c if trunk.moe is not None and trunk.moe.router_cond else temb
        mods = [linear(silu_c, block.adaLN[-1], wc).view(k, b, 1, -1) for block in trunk.blocks]  # (K, B, 1, 9D)
        final = linear(silu_c, trunk.final_adaLN[-1], wc).view(k, b, 1, -1)  # (K, B, 1, 2D)
        route_in = route_in.view(k, b, -1)
        self.index = {float(t[0]): i for i, t in enumerate(ts)}
        self.steps = [(route_in[i], [m[i].chunk(9, dim=-1) for m in mods], final[i].chunk(2, dim=-1))
                      for i in range(k)]

    def get(self, t: torch.Tensor):
        i = self.index.get(float(t[0]))
        return None if i is None else self.steps[i]


def _heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)  # (B, h, N, d), the layout einops gives


def trunk_step(trunk: DiT, tokens: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
               ctx_kv: list[tuple[torch.Tensor, torch.Tensor]], ctx_mask: torch.Tensor | None,
               moe_cache: RoutingCache | None = None, wc: WeightCache | None = None,
               tc: TimeConditioning | None = None) -> torch.Tensor:
    """`DiT.forward` at inference (eval mode, no padding, no MoE statistics) with precomputed context keys and
    values, written with direct torch calls. tokens (B, H, D), t (B,), cond (B, D) -> (B, H, D).

    `wc` (a WeightCache): matmuls on transposed weight copies, self-attention q and kv fused; `tc` (a
    TimeConditioning of this chunk): the step's time conditioning precomputed. Without them the ops are
    exactly the plain path's."""
    x = tokens + trunk.pos[:, : tokens.shape[1]]  # (B, H, D)
    pre = None if tc is None else tc.get(t)
    if pre is None:
        te = trunk.t_embed
        temb = linear(te.act(linear(trunk.t_proj(t).to(cond.dtype), te.linear_1, wc)), te.linear_2, wc)  # (B, D)
        c = temb + cond  # (B, D)
        silu_c = F.silu(c)
        route_in = c if trunk.moe is not None and trunk.moe.router_cond else temb
        mods = [linear(silu_c, block.adaLN[-1], wc)[:, None].chunk(9, dim=-1) for block in trunk.blocks]
        shift, scale = linear(silu_c, trunk.final_adaLN[-1], wc)[:, None].chunk(2, dim=-1)  # 2 x (B, 1, D)
    else:
        route_in, mods, (shift, scale) = pre
    step = moe_cache.begin(t) if moe_cache is not None and trunk.noise_routed else None
    attn_mask = None if ctx_mask is None else ctx_mask[:, None, None, :]  # (B, 1, 1, M)
    b, n, d = x.shape
    for block, (k_c, v_c), mod in zip(trunk.blocks, ctx_kv, mods):
        heads = block.attn.heads
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mod
        # self-attention over the action tokens
        h = F.layer_norm(x, (d,), None, None, block.norm1.eps) * (1 + sc1) + sh1
        if wc is not None and plain_linear(block.attn.q) and plain_linear(block.attn.kv):
            qkv = fused_linear(h, (block.attn.q, block.attn.kv), wc)  # (B, H, 3D): q | k | v
            q = _heads(qkv[..., :d], heads)  # (B, h, H, d)
            k, v = qkv[..., d:].view(b, n, 2, heads, d // heads).permute(2, 0, 3, 1, 4)  # (B, h, H, d)
        else:
            q = _heads(linear(h, block.attn.q, wc), heads)  # (B, h, H, d)
            k, v = linear(h, block.attn.kv, wc).view(b, n, 2, heads, d // heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=None, dropout_p=0.0)
        x = x + g1 * linear(out.transpose(1, 2).reshape(b, n, d), block.attn.proj, wc)
        # cross-attention to the context (keys/values computed once per chunk)
        h = F.layer_norm(x, (d,), None, None, block.norm2.eps) * (1 + sc2) + sh2
        q = _heads(linear(h, block.cross.q, wc), heads)
        out = F.scaled_dot_product_attention(q, k_c, v_c, attn_mask=attn_mask, dropout_p=0.0)
        x = x + g2 * linear(out.transpose(1, 2).reshape(b, n, d), block.cross.proj, wc)
        # FFN
        h = F.layer_norm(x, (d,), None, None, block.norm3.eps) * (1 + sc3) + sh3
        if isinstance(block.mlp, MoEFFN):
            x = x + g3 * block.mlp(h, route_in, None, step)
        else:
            mlp = block.mlp
            x = x + g3 * linear(mlp.norm(mlp.act(linear(h, mlp.fc1, wc))), mlp.fc2, wc)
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
                 shape: tuple[int, int, int], device: torch.device | str, generator, steps: int,
                 prepare: Callable[[list[torch.Tensor]], None] | None = None) -> torch.Tensor:
    """objective.sample(fn, shape, device, generator, steps) with the per-step Python removed (ddpm, flow).
    `prepare` gets the steps' time tensors [(B,)] before the first step (e.g. to build a TimeConditioning)."""
    plan = SamplingPlan(objective, steps, shape[0], device)
    if plan.kind == "other":
        return objective.sample(fn, shape, device, generator, steps)
    if prepare is not None:
        prepare(plan.t)
    return plan.run(fn, start_noise(shape, device, generator))
