"""The fast inference path of the DiT policy: one denoising chunk with as little per-step work as possible.

What the plain path (`Policy.predict_action_chunk(..., fast=False)`: the trunk's modules called through the
objective's sampler) repeats in every denoising step, and what this one does instead:
    cross-attention keys/values   LayerNorm + kv projection of the whole context, in every block and step
                                  -> once per chunk (`DiT.context_kv`); they depend on neither x_t nor t
    module calls                  ~25 nn.Module __call__s per block and step -> the same trunk code
                                  (`DiT.step`, `DiTBlock.run`) with its Linear layers and FFN run by
                                  `FastOps` on the same weights
    sampler                       diffusers' DDIMScheduler.step (config look-ups, variance, Python per step)
                                  -> its coefficients precomputed per chunk as the same 0-d tensors; the
                                  same tensor ops in the same order (eta = 0, x0 clipped)
    step-time tensors             `torch.full` of t per step -> built once (`SamplingPlan`, cached per batch)
    time conditioning             t embedding, AdaLN modulations per step -> all K steps' in one batched
                                  matmul per layer (`TimeConditioning`)
    masked attention              a context mask that masks nothing (batch 1) -> no mask
Every numeric op is the one the plain path runs, on the same shapes and in the same order, except that matmuls
run on transposed weight copies and batched over steps, so on one machine the two paths agree to float
rounding (tested to 1e-5) and evaluation results do not move. MoE blocks call their own `mlp` (routing cache
and all). An objective other than ddpm/flow is sampled by its own `sample` with the fast model function.

`policy.compile_inference` (off by default) runs the whole chunk, all K steps, through torch.compile as one
graph (`denoise`): inductor fuses the elementwise ops and the per-step Python is gone. The first chunk
compiles it (~40 s on a 2-core CPU, reused from inductor's on-disk cache by later processes); a new batch
size compiles once more with a dynamic batch. The instruction tokens are padded to max_tokens so that the
context's shape is fixed. MoE trunks stay eager.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from dit_policy.diffusion import DDPM, Objective, RectifiedFlow, start_noise
from dit_policy.models.dit import MODULES, DiT, Modules
from dit_policy.models.moe import RoutingCache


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


class FastOps(Modules):
    """The trunk's Linear layers and FFNs on `wc`'s transposed weight copies (`Modules`' three methods, the
    same products): self-attention's q and kv in one matmul, the dense FFN without its module calls."""

    def __init__(self, wc: WeightCache):
        self.wc = wc

    def linear(self, x: torch.Tensor, layer: torch.nn.Module) -> torch.Tensor:
        return linear(x, layer, self.wc)

    def qkv(self, x: torch.Tensor, attn: torch.nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        if not (plain_linear(attn.q) and plain_linear(attn.kv)):
            return super().qkv(x, attn)
        out = fused_linear(x, (attn.q, attn.kv), self.wc)  # (B, N, 3D): q | k | v
        d = attn.q.out_features
        return out[..., :d], out[..., d:]  # (B, N, D), (B, N, 2D)

    def mlp(self, x: torch.Tensor, mlp: torch.nn.Module) -> torch.Tensor:
        return self.linear(mlp.norm(mlp.act(self.linear(x, mlp.fc1))), mlp.fc2)  # timm Mlp at eval, drop = 0


def trunk_ops(wc: WeightCache | None) -> Modules:
    """FastOps on `wc`, or the plain module calls when there is none."""
    return MODULES if wc is None else FastOps(wc)


class TimeConditioning:
    """Everything of a denoising step that depends only on (t, cond), for all the chunk's steps at once.

    Per step the trunk needs c = t_embed(t) + cond, SiLU(c), every block's AdaLN modulations and the final
    layer's shift/scale: ~6 + depth + 1 small matmuls on B rows. They do not depend on x_t, so this runs
    `DiT.conditioning` once on the K*B rows of all K steps (a few matmuls in all); `steps[k]` is step k's
    share, what `DiT.step` takes as `pre`: (route_in (B, D), per block (B, 1, 9D), final (B, 1, 2D)).
    """

    def __init__(self, trunk: DiT, ts: list[torch.Tensor], cond: torch.Tensor, wc: WeightCache | None):
        k, b = len(ts), cond.shape[0]
        route_in, mods, final = trunk.conditioning(torch.cat(ts), cond.repeat(k, 1), trunk_ops(wc))  # K*B rows
        route_in, final = route_in.view(k, b, -1), final.view(k, b, 1, -1)  # (K, B, D), (K, B, 1, 2D)
        mods = [m.view(k, b, 1, -1) for m in mods]  # (K, B, 1, 9D) each
        self.steps = [(route_in[i], [m[i] for m in mods], final[i]) for i in range(k)]  # chunked per step


def trunk_step(trunk: DiT, tokens: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
               ctx_kv: list[tuple[torch.Tensor, torch.Tensor]], ctx_mask: torch.Tensor | None,
               moe_cache: RoutingCache | None = None, wc: WeightCache | None = None,
               pre: tuple | None = None) -> torch.Tensor:
    """`DiT.step` (the trunk at inference with precomputed context keys and values): tokens (B, H, D), t (B,),
    cond (B, D) -> (B, H, D). `wc` (a WeightCache): matmuls on transposed weight copies, self-attention q
    and kv fused; `pre` (this step's `TimeConditioning.steps[k]`): the step's time conditioning precomputed.
    Without them the ops are the plain path's. `ctx_mask` None: every context token is attended to."""
    ops = trunk_ops(wc)
    return trunk.step(tokens, t, pre if pre is not None else trunk.conditioning(t, cond, ops), ctx_kv, ctx_mask,
                      moe_cache, ops)


class SamplingPlan:
    """The sampler's per-step constants for (objective, steps, batch, device), built once and reused.

    ddpm: DDIM (eta = 0) exactly as diffusers' DDIMScheduler.step computes it, with the same 0-d coefficient
    tensors: x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t), clipped; x <- sqrt(a_prev) x0 + sqrt(1 - a_prev) eps.
    flow: Euler on t_k = 1 - k/K, x <- x + (t_{k+1} - t_k) v, as RectifiedFlow.sample.
    `t[k]` (batch,) is step k's time input to the trunk (batch: the trunk's rows, 2B with guidance).
    """

    def __init__(self, objective: Objective, steps: int, batch: int, device: torch.device | str):
        self.kind = objective.name if isinstance(objective, (DDPM, RectifiedFlow)) else "other"
        self.t: list[torch.Tensor] = []  # per step, the trunk's time input (batch,)
        self.coef: list[tuple] = []
        self.clip = None
        if isinstance(objective, DDPM):
            sched = objective.sample_scheduler
            sched.set_timesteps(steps, device=device)
            ratio = sched.config.num_train_timesteps // sched.num_inference_steps
            self.clip = sched.config.clip_sample_range if sched.config.clip_sample else None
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

    def run(self, fn: Callable[[torch.Tensor, int], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """Integrate from the start noise x (B, H, A) to x0, calling fn(x_t, k) once per step k."""
        if self.kind == "ddpm":
            for k, (sq_beta, sq_a, sq_a_prev, sq_dir) in enumerate(self.coef):
                eps = fn(x, k)
                x0 = (x - sq_beta * eps) / sq_a
                if self.clip is not None:
                    x0 = x0.clamp(-self.clip, self.clip)
                x = sq_a_prev * x0 + sq_dir * eps
            return x
        for k, (dt,) in enumerate(self.coef):
            x = x + dt * fn(x, k)
        return x


def denoise(trunk: DiT, adapter: torch.nn.Module, plan: SamplingPlan, x: torch.Tensor, cond: torch.Tensor,
            ctx: torch.Tensor, ctx_mask: torch.Tensor | None, guidance: float | None,
            wc: WeightCache | None = None, moe_cache: RoutingCache | None = None) -> torch.Tensor:
    """One chunk from its encodings: start noise x (B, H, A) -> x0 (B, H, A) in the plan's K steps.

    cond (B', D), ctx (B', M, D) and ctx_mask (B', M) are the chunk's encodings, with B' = 2B under
    classifier-free guidance (conditional rows first, then unconditional; `guidance` = w) and B' = B without
    (`guidance` None). The context's keys/values and the K steps' time conditioning are computed once, here,
    before the steps. This whole function is what `policy.compile_inference` compiles (one graph per chunk,
    not one per step), so it holds no Python state.
    """
    kv = trunk.context_kv(ctx)  # per block (B', h, M, d) x 2: once per chunk, not per step
    pre = TimeConditioning(trunk, plan.t, cond, wc).steps  # all K steps' conditioning, batched

    def model(x_t: torch.Tensor, k: int) -> torch.Tensor:
        return model_output(trunk, adapter, x_t, plan.t[k], cond, kv, ctx_mask, guidance, wc, moe_cache, pre[k])

    return plan.run(model, x)


def model_output(trunk: DiT, adapter: torch.nn.Module, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
                 kv: list[tuple[torch.Tensor, torch.Tensor]], ctx_mask: torch.Tensor | None,
                 guidance: float | None, wc: WeightCache | None, moe_cache: RoutingCache | None,
                 pre: tuple | None = None) -> torch.Tensor:
    """The denoiser's output (epsilon or velocity) for x_t (B, H, A) at the trunk's time input t (B',):
    the action adapter around one `trunk_step`, with classifier-free guidance w when `guidance` is set."""
    x_in = x_t if guidance is None else x_t.repeat(2, 1, 1)  # (B', H, A)
    tokens = linear(x_in, adapter.action_in, wc)  # (B', H, D)
    feat = trunk_step(trunk, tokens, t, cond, kv, ctx_mask, moe_cache, wc, pre)  # (B', H, D)
    out = linear(feat, adapter.action_out, wc)  # (B', H, A)
    if guidance is None:
        return out
    out_c, out_u = out.chunk(2)  # 2 x (B, H, A)
    # guidance is linear in the model output, so it is the same for epsilon and for velocity
    return out_u + guidance * (out_c - out_u)


class FastSampler:
    """A policy's fast-path state: the transposed weight copies, the sampling plans, the compiled chunk."""

    def __init__(self) -> None:
        self.wc = WeightCache()
        self._plans: dict[tuple, SamplingPlan] = {}
        self._compiled: Callable | None = None

    def plan(self, objective: Objective, steps: int, batch: int, device: torch.device | str) -> SamplingPlan:
        key = (id(objective), steps, batch, str(device))
        if key not in self._plans:
            self._plans[key] = SamplingPlan(objective, steps, batch, device)
        return self._plans[key]

    def sample(self, trunk: DiT, adapter: torch.nn.Module, objective: Objective, steps: int,
               shape: tuple[int, int, int], device: torch.device | str, generator, cond: torch.Tensor,
               ctx: torch.Tensor, ctx_mask: torch.Tensor | None, guidance: float | None,
               moe_cache: RoutingCache | None = None, compile: bool = False) -> torch.Tensor:
        """One chunk (B, H, A) from the encodings (cond (B', D), ctx (B', M, D), ctx_mask (B', M)).

        `compile`: run `denoise` through torch.compile (a trunk with MoE layers stays eager: its routing is
        data-dependent Python). The context mask is dropped when it masks nothing (batch 1, say), which
        saves the masked attention's extra ops; the compiled graph keeps a fixed-size mask (the caller pads
        the context) so that instructions of other lengths do not recompile it.
        """
        compile = compile and trunk.moe is None
        if ctx_mask is not None and not compile and bool(ctx_mask.all()):
            ctx_mask = None
        plan = self.plan(objective, steps, cond.shape[0], device)
        if plan.kind == "other":  # an objective without a fast plan: its own sampler, the fast trunk step
            kv = trunk.context_kv(ctx)

            def model_fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:  # t (B,): the sampler's
                t_in = t if guidance is None else t.repeat(2)
                return model_output(trunk, adapter, x_t, t_in, cond, kv, ctx_mask, guidance, self.wc, moe_cache)

            return objective.sample(model_fn, shape, device, generator, steps)
        x = start_noise(shape, device, generator)  # (B, H, A)
        if not compile:
            return denoise(trunk, adapter, plan, x, cond, ctx, ctx_mask, guidance, self.wc, moe_cache)
        if self._compiled is None:
            self._compiled = torch.compile(denoise)  # static shapes first; a new batch size makes B dynamic
        return self._compiled(trunk, adapter, plan, x, cond, ctx, ctx_mask, guidance)
