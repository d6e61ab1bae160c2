"""The optional mixture-of-experts FFN of the DiT trunk (`policy.dit.moe`).

An MoE layer replaces a block's dense FFN with `experts` MLPs (timm `Mlp`, so fc1 / fc2 are plain nn.Linear
that peft LoRA can target), a linear router and optionally a shared expert that every token goes through.

Routing (`router`):
    token  Switch / Mixtral: softmax over experts of router(token) per token, its top-k, the k weights
           renormalized to sum to 1.
    noise  MoDE: the router reads the diffusion-time embedding (plus the pooled condition with `router_cond`),
           one decision per sample; all H action tokens of a sample follow it. At one denoising step of a
           chunk every sample has the same t, so without `router_cond` the whole batch shares its k experts.
Compute: assignments are sorted by expert, the rows of each expert are gathered with one index_select and
each expert runs one matmul pair on its rows; outputs are weighted and scattered back with index_add. A
Python loop runs over experts, never over tokens. In training every expert is called, on zero rows if it got
none: its weights then get a (zero) gradient, so DDP sees every parameter reach the loss without
find_unused_parameters, whatever the batch routes.
Losses (averaged over MoE layers by the policy, added with their coefficients to the training loss):
    load balancing  E * sum_i f_i * P_i, f_i = fraction of the routed assignments that went to expert i,
                    P_i = mean over tokens of the FULL softmax probability of expert i (1 when uniform).
    z-loss          mean over tokens of logsumexp(logits)^2 (keeps router logits small).
Inference with the noise router (`cache`): `RoutingCache` holds the routing of one predict_action_chunk call,
keyed by t and filled on first use: each layer routes once per denoising step, per sample (or once for the
whole batch when all samples share t and the router sees only t), and the chosen experts run on the whole
batch with no gather / scatter, weighted by the router. It equals the uncached dispatch to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from timm.layers import Mlp
from torch import nn

from dit_policy.schema import check as _check

ROUTERS = ("token", "noise")


@dataclass
class MoEConfig:
    """The optional mixture-of-experts FFN of the DiT (`policy.dit.moe`); off unless `experts` > 0.

    Args:
        experts: routed experts per MoE layer (0 = off: every block keeps its dense FFN).
        top_k: experts each token (token router) or sample (noise router) goes to; their softmax weights are
            renormalized over the chosen k (with top_k = 1 the weight is 1, so the router then learns from
            the balancing and z losses only).
        every: the FFN of every `every`-th block is an MoE layer: blocks whose index i (from 0) has
            i % every == every - 1 (every = 1: all blocks; every = 2 of 4 blocks: blocks 1 and 3).
        router: token (Switch / Mixtral: a softmax over experts per token, from the token) | noise (MoDE: from
            the diffusion-time embedding, so all tokens of a sample at one denoising step share their experts,
            and inference computes the routing once per sample and step; see `cache`).
        router_cond: noise router only: it sees the time embedding plus the pooled condition (the AdaLN input)
            instead of the time embedding alone.
        shared_expert: add a dense expert that every token always goes through (DeepSeek-MoE style).
        expert_hidden: hidden width of each expert's MLP (null = int(width * mlp_ratio) // (top_k +
            shared_expert), so the active FFN parameters per token equal the dense FFN's, up to the extra
            output biases and the router).
        aux_loss_coef: weight of the load-balancing loss E * sum_i f_i * P_i in the training loss.
        z_loss_coef: weight of the router z-loss mean(logsumexp(logits)^2) in the training loss.
        cache: noise router at inference: route once per sample and denoising step and run the chosen
            experts densely on the whole batch (false = the generic per-token dispatch; same numbers).
    """

    experts: int = 0
    top_k: int = 2
    every: int = 2
    router: str = "token"
    router_cond: bool = False
    shared_expert: bool = False
    expert_hidden: int | None = None
    aux_loss_coef: float = 0.01
    z_loss_coef: float = 1e-3
    cache: bool = True

    def __post_init__(self) -> None:
        key = "policy.dit.moe"
        _check(self.experts == 0 or self.experts >= 2, f"{key}.experts", "must be 0 (off) or >= 2")
        _check(self.router in ROUTERS, f"{key}.router", f"must be one of {ROUTERS}")
        if self.experts == 0:
            return
        _check(1 <= self.top_k <= self.experts, f"{key}.top_k", f"must be in [1, experts={self.experts}]")
        _check(self.every >= 1, f"{key}.every", "must be >= 1")
        _check(not self.router_cond or self.router == "noise", f"{key}.router_cond",
               "only applies to router=noise (a token router already sees the token)")
        _check(self.expert_hidden is None or self.expert_hidden >= 1, f"{key}.expert_hidden", "must be >= 1")
        _check(self.aux_loss_coef >= 0, f"{key}.aux_loss_coef", "must be >= 0")
        _check(self.z_loss_coef >= 0, f"{key}.z_loss_coef", "must be >= 0")

    @property
    def enabled(self) -> bool:
        return self.experts > 0


def expert_hidden(dim: int, mlp_ratio: float, cfg: MoEConfig) -> int:
    """Each expert's hidden width: `cfg.expert_hidden`, else the dense FFN's hidden width divided by the number
    of experts a token runs (top_k routed + the shared one), so the active parameters per token stay equal."""
    if cfg.expert_hidden is not None:
        return cfg.expert_hidden
    return max(1, int(dim * mlp_ratio) // (cfg.top_k + int(cfg.shared_expert)))


def route(logits: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Router logits (N, E) -> weights (N, k) renormalized over the chosen experts, expert ids (N, k), and the
    full softmax (N, E)."""
    probs = logits.float().softmax(dim=-1)  # (N, E)
    top, idx = probs.topk(k, dim=-1)  # (N, k), (N, k)
    return top / top.sum(dim=-1, keepdim=True), idx, probs


def load_balancing_loss(probs: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """E * sum_i f_i * P_i for full softmax probs (N, E) and chosen ids (N, k); 1 for a perfectly even router."""
    experts = probs.shape[-1]
    f = F.one_hot(idx, experts).sum(dim=(0, 1)).float() / idx.numel()  # (E,) share of the assignments
    p = probs.mean(dim=0)  # (E,) mean full-softmax probability
    return experts * (f * p).sum()


def router_z_loss(logits: torch.Tensor) -> torch.Tensor:
    """mean over rows of logsumexp(logits)^2, logits (N, E)."""
    return torch.logsumexp(logits.float(), dim=-1).pow(2).mean()


def dispatch(x: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor, experts: nn.ModuleList,
             call_all: bool) -> torch.Tensor:
    """sum_j weights[n, j] * experts[idx[n, j]](x[n]) for rows x (N, ...), by expert-sorted gather / scatter.

    `call_all` calls experts that got no row too (on zero rows), so that they join the autograd graph.
    """
    n, k = idx.shape
    flat = idx.flatten()  # (N * k,) expert of each assignment
    order = flat.argsort(stable=True)  # assignments grouped by expert
    rows = order // k  # (N * k,) the row of each sorted assignment
    counts = torch.bincount(flat, minlength=len(experts)).tolist()
    parts = x.index_select(0, rows).split(counts)  # per expert: (n_e, ...)
    outs = [expert(part) for expert, part, c in zip(experts, parts, counts) if c or call_all]
    ys = torch.cat(outs)  # (N * k, ...) in the experts' dtype (bf16 under autocast / FSDP mixed precision)
    ys = ys * weights.flatten()[order].view(-1, *([1] * (x.dim() - 1))).to(ys.dtype)  # weighted
    return ys.new_zeros((n, *ys.shape[1:])).index_add(0, rows, ys)  # (N, ...)


class MoEStats:
    """Collects each MoE layer's losses and usage during one training forward (`MoEFFN._stats` dicts).

    A plain object, not a list: FSDP / DDP hooks rebuild list and dict arguments, but pass objects as they are.
    """

    def __init__(self) -> None:
        self.layers: list[dict] = []


class RoutingCache:
    """Noise-router decisions of one predict_action_chunk call: {t of the batch: {layer: routing}}.

    Made fresh per chunk (the condition, which a `router_cond` router reads, changes between chunks, and so may
    the weights), so it never serves stale routing. The trunk calls `begin(t)` before its blocks.
    """

    def __init__(self) -> None:
        self.steps: dict[tuple, dict] = {}
        self.current: dict = {}
        self.same_t = False

    def begin(self, t: torch.Tensor) -> RoutingCache:
        key = tuple(t.tolist())
        self.current = self.steps.setdefault(key, {})  # layer -> routing at this t
        self.same_t = len(set(key)) == 1  # every sample of the batch is at the same denoising step
        return self


class MoEFFN(nn.Module):
    """A block's FFN as a mixture of experts; x (B, H, D) -> (B, H, D) (see the module doc).

    Args:
        dim: token width D.
        hidden: hidden width of each expert (and of the shared expert).
        cfg: policy.dit.moe.
        dropout: MLP dropout.
        layer: the block index (names the layer in metrics and in the routing cache).
    """

    def __init__(self, dim: int, hidden: int, cfg: MoEConfig, dropout: float = 0.0, layer: int = 0):
        super().__init__()
        self.num_experts, self.top_k, self.layer = cfg.experts, cfg.top_k, layer
        self.noise, self.reads_cond = cfg.router == "noise", cfg.router_cond
        self.router = nn.Linear(dim, cfg.experts)
        act = lambda: nn.GELU(approximate="tanh")  # noqa: E731 - the dense FFN's activation
        self.experts = nn.ModuleList(Mlp(dim, hidden, act_layer=act, drop=dropout) for _ in range(cfg.experts))
        self.shared = Mlp(dim, hidden, act_layer=act, drop=dropout) if cfg.shared_expert else None

    def forward(self, x: torch.Tensor, route_in: torch.Tensor | None = None, stats: MoEStats | None = None,
                cache: RoutingCache | None = None) -> torch.Tensor:
        """x (B, H, D) tokens; route_in (B, D) what the noise router reads; `stats` receives this layer's
        losses and usage; `cache` (begun at this t) switches the noise router to cached inference."""
        b, h, _ = x.shape
        if self.noise and cache is not None:
            y = self._cached(x, route_in, cache.current, cache.same_t)
        elif self.noise:  # one routing per sample; its H tokens ride along
            logits = self.router(route_in).float()  # (B, E)
            weights, idx, probs = route(logits, self.top_k)  # (B, k), (B, k), (B, E)
            y = dispatch(x, idx, weights, self.experts, torch.is_grad_enabled())  # (B, H, D)
            if stats is not None:
                stats.layers.append(self._stats(logits, probs, idx, tokens_per_row=h))
        else:
            tokens = rearrange(x, "b h d -> (b h) d")
            logits = self.router(tokens).float()  # (B * H, E)
            weights, idx, probs = route(logits, self.top_k)  # (B * H, k), ...
            y = rearrange(dispatch(tokens, idx, weights, self.experts, torch.is_grad_enabled()),
                          "(b h) d -> b h d", b=b)
            if stats is not None:
                stats.layers.append(self._stats(logits, probs, idx, tokens_per_row=1))
        if self.shared is not None:
            y = y + self.shared(x)
        return y

    def _cached(self, x: torch.Tensor, route_in: torch.Tensor, store: dict, same_t: bool) -> torch.Tensor:
        entry = store.get(self.layer)
        if entry is None:  # first use at this t: route once, at sample level
            if same_t and not self.reads_cond:  # the router sees only t: one row decides
                weights, idx, _ = route(self.router(route_in[:1]).float(), self.top_k)  # (1, k)
                entry = ("batch", idx[0].tolist(), weights[0])
            else:
                weights, idx, _ = route(self.router(route_in).float(), self.top_k)  # (B, k)
                entry = ("rows", idx, weights)
            store[self.layer] = entry
        kind, idx, weights = entry
        if kind == "rows":
            return dispatch(x, idx, weights, self.experts, call_all=False)  # (B, H, D)
        y = weights[0].to(x.dtype) * self.experts[idx[0]](x)  # (B, H, D)
        for j in range(1, self.top_k):
            y = y + weights[j].to(x.dtype) * self.experts[idx[j]](x)
        return y

    def _stats(self, logits, probs, idx, tokens_per_row: int) -> dict:
        """Losses (with grad) and detached usage sums of one routing; rows are tokens or samples (x H tokens)."""
        ent = -(probs * probs.clamp_min(1e-12).log()).sum(dim=-1)  # (N,) router entropy per row, nats
        counts = F.one_hot(idx, self.num_experts).sum(dim=(0, 1)).float() * tokens_per_row  # (E,) per token
        return {"layer": self.layer, "aux": load_balancing_loss(probs, idx), "z": router_z_loss(logits),
                "counts": counts.detach(), "entropy_sum": (ent.sum() * tokens_per_row).detach(),
                "tokens": torch.tensor(float(idx.shape[0] * tokens_per_row), device=logits.device)}


def moe_stats_metrics(stats: MoEStats) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Per-layer stats -> (mean aux loss, mean z-loss, metrics): moe/aux_loss, moe/z_loss and, per layer,
    moe/block<i>/{counts (E,), entropy_sum, tokens} (sums, so the training loop can add them over steps and
    ranks before it turns them into load fractions, mean entropy and dead experts)."""
    aux = torch.stack([s["aux"] for s in stats.layers]).mean()
    z = torch.stack([s["z"] for s in stats.layers]).mean()
    metrics = {"moe/aux_loss": aux.detach(), "moe/z_loss": z.detach()}
    for s in stats.layers:
        for key in ("counts", "entropy_sum", "tokens"):
            metrics[f"moe/block{s['layer']}/{key}"] = s[key]
    return aux, z, metrics


# --- usage accounting of a training run (the training loop's logging window) -----------------------------

def accumulate_moe(acc: dict[str, torch.Tensor], metrics: dict) -> None:
    """Add one micro-batch's MoE sums (moe/block<i>/counts, entropy_sum, tokens) and losses into `acc`."""
    for key, value in metrics.items():
        if key.startswith("moe/"):
            value = value.detach().float()
            acc[key] = acc[key] + value if key in acc else value.clone()
    if acc:
        acc["micro_batches"] = acc.get("micro_batches", 0) + 1


def reduce_moe(acc: dict[str, torch.Tensor], accelerator) -> dict:
    """The MoE usage of a logging window, summed over all ranks (one all-reduce through `accelerator.reduce`;
    every rank must call it).

    Returns {"aux_loss", "z_loss" (means over micro-batches and ranks), "blocks": {"block<i>": {"load" (share
    of the routed assignments per expert), "entropy" (mean router entropy per token, nats), "dead" (experts
    that got no token in the window), "assignments"}}}.
    """
    keys = sorted(k for k in acc if k != "micro_batches")
    sizes = [acc[k].numel() for k in keys]
    flat = torch.cat([acc[k].reshape(-1) for k in keys] + [torch.tensor([float(acc["micro_batches"])])
                                                           .to(acc[keys[0]].device)])
    flat = accelerator.reduce(flat.to(accelerator.device), reduction="sum").cpu()
    total = dict(zip(keys, flat[:-1].split(sizes)))
    n = float(flat[-1])
    out = {"aux_loss": float(total["moe/aux_loss"]) / n, "z_loss": float(total["moe/z_loss"]) / n, "blocks": {}}
    for key in keys:
        if key.endswith("/counts"):
            block = key.split("/")[1]
            counts = total[key]
            out["blocks"][block] = {
                "load": [round(float(c), 6) for c in counts / counts.sum().clamp(min=1.0)],
                "entropy": float(total[f"moe/{block}/entropy_sum"]) / max(float(total[f"moe/{block}/tokens"]), 1.0),
                "dead": int((counts == 0).sum()), "assignments": int(counts.sum())}
    return out


def moe_logs(moe: dict) -> dict:
    """reduce_moe's figures as flat tracker keys (moe/aux_loss, moe/block<i>/load_e<j>, .../entropy, .../dead)."""
    logs = {"moe/aux_loss": moe["aux_loss"], "moe/z_loss": moe["z_loss"]}
    for block, fig in moe["blocks"].items():
        logs |= {f"moe/{block}/load_e{j}": v for j, v in enumerate(fig["load"])}
        logs |= {f"moe/{block}/entropy": fig["entropy"], f"moe/{block}/dead_experts": fig["dead"]}
    return logs
