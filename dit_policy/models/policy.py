"""The one Policy class: encoders + embodiment adapters + a DiT diffusion head (or an MLP-BC baseline head).

API
    policy(batch) -> (loss, metrics)                         training, on normalized batches from the stream
    policy.predict_action_chunk(obs, instruction) -> [B,H,A] inference, robot units in and out
    policy.reset() / policy.select_action(obs, instruction) -> [B,A]  robot loops (LeRobot's convention):
                                                             history, action queue and frame features inside
    policy.save_pretrained(dir) / Policy.from_pretrained(dir) safetensors + config.yaml + normalization.json
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dit_policy.config import PolicyConfig
from dit_policy.data.normalize import Normalizer
from dit_policy.diffusion import build_objective
from dit_policy.models.dit import DiT, dit_dims
from dit_policy.models.encoders import StateEncoder, TextEncoder
from dit_policy.models.fast import FastSampler
from dit_policy.models.io import load_weights, read_checkpoint, save_pretrained
from dit_policy.models.moe import MoEStats, RoutingCache, moe_stats_metrics
from dit_policy.models.rollout import FrameFeatureCache, RolloutState
from dit_policy.models.vision import VisionEncoder, camera_presence, embodiment_camera_sets


@functools.lru_cache(maxsize=4)
def get_text_encoder(name: str, max_tokens: int, pooling: str = "tokens") -> TextEncoder:
    """One frozen text encoder (and its instruction cache) per process, name and pooling."""
    return TextEncoder(name, max_tokens, pooling)


@dataclass
class Conditioning:
    """One chunk's encodings (`Policy.encode`), computed once and read by every denoising step.

    Attributes:
        cond: (B, D) pooled state [+ cameras] + pooled language: the AdaLN-Zero condition.
        ctx: (B, L + To [+ N], D) language, state [and camera] tokens the DiT cross-attends to (None: mlp_bc).
        ctx_mask: (B, L + To [+ N]) True = a token to attend to (None: mlp_bc).
        pooled: (B, 2D) [pooled state; pooled language], the MLP-BC head's input.
        groups: [(embodiment, sample indices or None)] the batch's embodiments (`Policy._groups`).
    """

    cond: torch.Tensor
    ctx: torch.Tensor | None
    ctx_mask: torch.Tensor | None
    pooled: torch.Tensor
    groups: list[tuple[str, torch.Tensor | None]]


class EmbodimentAdapter(nn.Module):
    """Per-robot input/output layers around the shared trunk: state encoder, action in/out projections
    (dit) or the action read-out of the MLP head (mlp_bc). A new robot adds one; the trunk is untouched."""

    def __init__(self, state_dim: int, action_dim: int, obs_horizon: int, dim: int, cfg: PolicyConfig):
        super().__init__()
        self.state_dim, self.action_dim = state_dim, action_dim
        self.state_enc = StateEncoder(state_dim, obs_horizon, dim)
        if cfg.type == "dit":
            self.action_in = nn.Linear(action_dim, dim)
            self.action_out = nn.Linear(dim, action_dim)
        else:
            self.head_out = nn.Linear(cfg.mlp_hidden, cfg.action_horizon * action_dim)


class Policy(nn.Module):
    """Language-conditioned diffusion-transformer policy for one or more embodiments.

    Per chunk, the condition is computed once:
        language  instruction -> frozen text encoder tokens (B, L, Dt) -> projected to (B, L, D);
                  mean-pooled sentence embedding -> MLP -> (B, D)
        state     (B, To, S_e) -> the sample's embodiment StateEncoder -> tokens (B, To, D), pooled (B, D)
        cond      pooled state + pooled language (B, D)  -> AdaLN-Zero in every DiT block
        context   [language tokens; state tokens] (B, L + To, D) -> cross-attention keys/values
    Then `dit`: noisy actions (B, H, A_e) -> action_in_e -> shared DiT trunk -> action_out_e -> the objective's
    model output (epsilon for ddpm, velocity for flow; `policy.objective`, dit_policy.diffusion).
    Padded action steps (`action_is_pad`, past the end of a demonstration) are out of the loss and masked
    out of the trunk's self-attention as keys, so their values cannot change the real steps' predictions or
    the loss; at inference nothing is padded.
    `mlp_bc`: [pooled state; pooled language] -> shared MLP -> head_out_e -> actions (B, H, A_e), MSE.
    A batch may mix embodiments (`embodiment_id`); each sample only ever touches its own robot's dims, so
    padded state/action dims of a mixed batch receive no gradient.
    Cameras: `policy.vision.cameras` is the union over robots; each robot has its subset
    (`embodiment_cameras`, recorded in the checkpoint as each embodiment's `vision_cameras`; none = state-only).
    A sample's absent cameras are masked out of the context and the pooled vector (VisionEncoder.masked).
    """

    def __init__(self, cfg: PolicyConfig, embodiments: dict | list[dict],
                 normalizers: Normalizer | dict[str, Normalizer], embodiment_cameras: dict | None = None):
        super().__init__()
        self.cfg = cfg
        embodiments = [embodiments] if isinstance(embodiments, dict) else list(embodiments)
        if isinstance(normalizers, Normalizer):
            normalizers = {normalizers.embodiment: normalizers}
        self.embodiments = {e["name"]: dict(e) for e in embodiments}
        self.embodiment_names = list(self.embodiments)
        if len(self.embodiments) != len(embodiments):
            raise ValueError(f"embodiment names must be unique, got {[e['name'] for e in embodiments]}")
        if any(n not in normalizers for n in self.embodiment_names):
            raise ValueError(f"normalizers are for {sorted(normalizers)} but the embodiments are "
                             f"{self.embodiment_names}")
        self.normalizers = {n: normalizers[n] for n in self.embodiment_names}
        self.active = self.embodiment_names[0]
        dims = dit_dims(cfg.dit.size, cfg.dit.width, cfg.dit.depth, cfg.dit.heads)
        d = dims["width"]
        self.text = get_text_encoder(cfg.text_encoder, cfg.max_tokens, cfg.text_pooling)
        is_dit = cfg.type == "dit"
        # only parameters that reach the loss exist (DDP requires it): language tokens feed the DiT's
        # cross-attention, the null instruction only exists when instructions are dropped in training
        self.lang_proj = nn.Linear(self.text.dim, d) if is_dit else None
        self.lang_pool = nn.Sequential(nn.Linear(self.text.dim, d), nn.SiLU(), nn.Linear(d, d))
        self.null_lang = nn.Parameter(torch.zeros(d)) if cfg.lang_dropout > 0 else None
        # cameras: spatial tokens join the cross-attention context, the pooled vector joins the condition
        self.vision = VisionEncoder(cfg.vision, d, cfg.obs_horizon) if cfg.vision.enabled else None
        self.embodiment_cameras = embodiment_camera_sets(list(cfg.vision.cameras), self.embodiments,
                                                         embodiment_cameras)
        if self.vision is not None:
            for name, cams in self.embodiment_cameras.items():
                self.embodiments[name]["vision_cameras"] = cams  # saved with the checkpoint
            serves = [[c in self.embodiment_cameras[n] for c in self.vision.cameras] for n in self.embodiment_names]
            self.register_buffer("cam_serves", torch.tensor(serves, dtype=torch.bool), persistent=False)  # (E, n)
        self.adapters = nn.ModuleDict({
            n: EmbodimentAdapter(int(e["state_dim"]), int(e["action_dim"]), cfg.obs_horizon, d, cfg)
            for n, e in self.embodiments.items()
        })
        if is_dit:
            self.trunk = DiT(d, dims["depth"], dims["heads"], cfg.action_horizon, cfg.dit.mlp_ratio,
                             cfg.dit.dropout, moe=cfg.dit.moe)
            self.diffusion = build_objective(cfg)  # ddpm | flow: noising, target and sampler
        else:
            layers: list[nn.Module] = []
            width = 2 * d
            for _ in range(cfg.mlp_layers):
                layers += [nn.Linear(width, cfg.mlp_hidden), nn.GELU()]
                width = cfg.mlp_hidden
            self.head = nn.Sequential(*layers)  # shared; each adapter's head_out reads its own actions
        self.initialize_weights()
        self._fast = FastSampler()  # the fast path's weight copies, sampling plans and compiled chunk
        self._rollout: RolloutState | None = None  # select_action's history / queue / features
        self._rollout_generator: torch.Generator | list[torch.Generator] | None = None

    # ---- the active embodiment (what predict_action_chunk serves when none is named) -----------------
    def select_embodiment(self, name: str) -> None:
        if name not in self.embodiments:
            raise ValueError(f"unknown embodiment '{name}', this policy serves {self.embodiment_names}")
        self.active = name

    @property
    def embodiment(self) -> dict:
        return self.embodiments[self.active]

    @property
    def normalizer(self) -> Normalizer:
        return self.normalizers[self.active]

    @property
    def state_dim(self) -> int:
        return int(self.embodiment["state_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.embodiment["action_dim"])

    # ---- contract used by the eval runner -------------------------------------------------------------
    @property
    def obs_horizon(self) -> int:
        return self.cfg.obs_horizon

    @property
    def action_horizon(self) -> int:
        return self.cfg.action_horizon

    @property
    def action_exec(self) -> int:
        return self.cfg.action_exec

    @action_exec.setter
    def action_exec(self, k: int) -> None:
        """Actions executed per chunk before replanning (test-time; 1 <= k <= action_horizon)."""
        if not 1 <= int(k) <= self.action_horizon:
            raise ValueError(f"action_exec must be in [1, action_horizon={self.action_horizon}], got {k}")
        self.cfg.action_exec = int(k)

    @property
    def cameras(self) -> list[str]:
        """The cameras of the active embodiment (what the eval runner renders for it)."""
        return list(self.embodiment_cameras[self.active])

    @property
    def image_size(self) -> int:
        return self.cfg.vision.image_size

    @property
    def num_inference_steps(self) -> int:
        return self.cfg.num_inference_steps

    @num_inference_steps.setter
    def num_inference_steps(self, k: int) -> None:
        self.cfg.num_inference_steps = int(k)

    @property
    def guidance_scale(self) -> float:
        return self.cfg.guidance_scale

    @guidance_scale.setter
    def guidance_scale(self, w: float) -> None:
        """Classifier-free guidance weight at inference (test-time; 1.0 = off, else needs lang_dropout > 0)."""
        if float(w) != 1.0 and (self.cfg.type != "dit" or self.null_lang is None):
            raise ValueError(f"guidance_scale {w} needs a DiT policy trained with lang_dropout > 0 (this one has "
                             f"type={self.cfg.type}, lang_dropout={self.cfg.lang_dropout})")
        self.cfg.guidance_scale = float(w)

    def initialize_weights(self) -> None:
        """Init outside the trunk (the trunk inits itself, AdaLN-Zero)."""
        for adapter in self.adapters.values():
            if hasattr(adapter, "action_out"):
                # zero output projection: the initial epsilon prediction is 0 and the loss starts at E[eps^2]=1
                nn.init.zeros_(adapter.action_out.weight)
                nn.init.zeros_(adapter.action_out.bias)

    # ---- encoding (once per chunk) ---------------------------------------------------------------------
    def _groups(self, emb_ids: torch.Tensor | None, batch: int) -> list[tuple[str, torch.Tensor | None]]:
        """(embodiment, sample indices) per embodiment present; indices None when one embodiment has all."""
        if emb_ids is None:
            return [(self.active, None)]
        present = torch.unique(emb_ids).tolist()
        if len(present) == 1:
            return [(self.embodiment_names[present[0]], None)]
        return [(self.embodiment_names[k], (emb_ids == k).nonzero(as_tuple=True)[0]) for k in present]

    @staticmethod
    def _scatter(parts: list[tuple[torch.Tensor | None, torch.Tensor]], batch: int) -> torch.Tensor:
        """Per-group rows (n_k, ...) back into batch order (B, ...)."""
        if parts[0][0] is None:
            return parts[0][1]
        out = parts[0][1].new_zeros((batch, *parts[0][1].shape[1:]))
        for idx, rows in parts:
            out = out.index_copy(0, idx, rows)
        return out

    def encode(self, state: torch.Tensor, instruction: list[str], emb_ids: torch.Tensor | None = None,
               drop_lang: torch.Tensor | None = None, images: dict[str, torch.Tensor] | None = None,
               image_mask: dict[str, torch.Tensor] | None = None, features: dict[str, torch.Tensor] | None = None,
               *, full_lang: bool = False) -> Conditioning:
        """Normalized state (B, To, S*) + instructions [B] -> the chunk's Conditioning: cond (B, D),
        ctx (B, L+To[+N], D), ctx_mask (B, L+To[+N]), pooled (B, 2D) and the embodiment groups.

        `full_lang`: L = max_tokens always (the padding masked), not the batch's longest instruction, so the
        context's shape does not depend on the instructions (what a compiled chunk needs).

        `features` {camera: (B, To, P, C)}: the vision backbone's per-frame tokens (cached by `dit-data embed`
        or reused across rollout calls), in place of `images`: the backbone is skipped, the rest is the same.

        Each sample's state goes through its own embodiment's encoder, on its own dims only; each sample sees
        only the cameras its embodiment has (and `image_mask`, the stream's padding mask, marks present).
        """
        device, b = state.device, state.shape[0]
        if self.text._table.device != device:
            self.text.to(device)
        groups = self._groups(emb_ids, b)
        tok_parts, pool_parts = [], []
        for name, idx in groups:
            adapter = self.adapters[name]
            rows = state if idx is None else state[idx]
            tok, pool = adapter.state_enc(rows[..., : adapter.state_dim])  # (n, To, D), (n, D)
            tok_parts.append((idx, tok))
            pool_parts.append((idx, pool))
        obs_tok, obs_pool = self._scatter(tok_parts, b), self._scatter(pool_parts, b)  # (B, To, D), (B, D)
        vis_mask = None
        if self.vision is not None:
            ids = emb_ids if emb_ids is not None else torch.full((b,), self.embodiment_names.index(self.active))
            present = camera_presence(self.vision.cameras, self.cam_serves, ids.to(device), image_mask)
            images = images or {}
            if present is None:  # every sample has every camera
                have = features if features is not None else images
                missing = [c for c in self.vision.cameras if c not in have]
                if missing:
                    what = "features" if features is not None else "images"
                    raise ValueError(f"this policy needs camera {what} {missing} in obs['{what}']")
                vis_tok, vis_pool = self.vision(images, features)  # (B, n_cam * To * P, D), (B, D)
            else:
                vis_tok, vis_pool, vis_mask = self.vision.masked(images, present, features)  # ..., (B, N) bool
            obs_tok, obs_pool = torch.cat([obs_tok, vis_tok], dim=1), obs_pool + vis_pool
        lang, lang_mask = self.text.encode(instruction, trim=not full_lang)  # (B, L, Dt), (B, L)
        m = lang_mask[..., None].float()
        sentence = (lang * m).sum(1) / m.sum(1).clamp(min=1.0)  # (B, Dt) mean pooling
        lang_pool = self.lang_pool(sentence)  # (B, D)
        if drop_lang is not None:
            if self.null_lang is None:
                raise ValueError("dropping the instruction (guidance) needs a policy trained with lang_dropout > 0")
            lang_pool = torch.where(drop_lang[:, None], self.null_lang.to(lang_pool.dtype), lang_pool)
            lang_mask = lang_mask & ~drop_lang[:, None]
        cond = obs_pool + lang_pool  # (B, D)
        pooled = torch.cat([obs_pool, lang_pool], dim=-1)  # (B, 2D), the MLP-BC input
        if self.lang_proj is None:
            return Conditioning(cond, None, None, pooled, groups)
        ctx = torch.cat([self.lang_proj(lang), obs_tok], dim=1)  # (B, L + To [+ N], D)
        obs_mask = torch.ones(obs_tok.shape[:2], dtype=torch.bool, device=device)  # (B, To [+ N])
        if vis_mask is not None:  # absent cameras' tokens are never attended to
            obs_mask[:, obs_mask.shape[1] - vis_mask.shape[1]:] = vis_mask
        ctx_mask = torch.cat([lang_mask, obs_mask], 1)  # (B, L + To [+ N])
        return Conditioning(cond, ctx, ctx_mask, pooled, groups)

    def _predict(self, x_t, t, c: Conditioning, action_pad=None,
                 moe_stats: MoEStats | None = None, moe_cache: RoutingCache | None = None) -> list[torch.Tensor]:
        """Per group: the objective's output (dit, from x_t (B, H, A*)) or actions (mlp_bc), (n_k, H, A_k).

        `action_pad` (B, H), True = padded step: masked out of the trunk's self-attention (training only).
        `moe_stats` / `moe_cache` go to the trunk (MoE losses and usage in training; noise-routing cache)."""
        b, groups = c.cond.shape[0], c.groups
        if self.cfg.type != "dit":
            hidden = self.head(c.pooled)  # (B, hidden)
            outs = []
            for name, idx in groups:
                adapter = self.adapters[name]
                rows = hidden if idx is None else hidden[idx]
                outs.append(adapter.head_out(rows).view(rows.shape[0], self.action_horizon, adapter.action_dim))
            return outs
        tok_parts = []
        for name, idx in groups:
            adapter = self.adapters[name]
            rows = x_t if idx is None else x_t[idx]
            tok_parts.append((idx, adapter.action_in(rows[..., : adapter.action_dim])))  # (n, H, D)
        feat = self.trunk(self._scatter(tok_parts, b), t, c.cond, c.ctx, c.ctx_mask, action_pad, moe_stats,
                          moe_cache)  # (B, H, D)
        return [self.adapters[name].action_out(feat if idx is None else feat[idx]) for name, idx in groups]

    # ---- training --------------------------------------------------------------------------------------
    def action_count(self, batch: dict) -> torch.Tensor:
        """The loss's denominator for `batch`: its valid (unpadded) action entries, each sample's valid steps
        times its embodiment's action dim (what forward sums over). () float."""
        valid_steps = (~batch["action_is_pad"]).sum(1)  # (B,)
        dims = torch.tensor([self.adapters[n].action_dim for n in self.embodiment_names], device=valid_steps.device)
        ids = batch.get("embodiment_id")
        per_sample = dims[ids] if ids is not None else dims[self.embodiment_names.index(self.active)]  # (B,) | ()
        return (valid_steps * per_sample).sum().to(batch["action"].dtype)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """(training loss, metrics). metrics["loss"] is this batch's masked denoising (or MLP-BC) error, the mean
        over its valid (unpadded) action entries. The returned loss divides the error's sum by that count, or by
        `batch["loss_norm"]` when the training loop sets it (the whole step's count over ranks and micro-
        batches, scaled so that DDP's and accumulation's averaging give one big batch's mean: training/loop.py).
        With MoE layers it adds aux_loss_coef * moe/aux_loss + z_loss_coef * moe/z_loss (each the mean over MoE
        layers), and metrics carry each layer's usage sums (moe/block<i>/...) for the training loop."""
        state = batch["obs"]["state"]  # (B, To, S*), normalized
        action = batch["action"]  # (B, H, A*), normalized, zero-padded beyond each robot's dims
        b = state.shape[0]
        drop = None
        if self.training and self.cfg.lang_dropout > 0:
            drop = torch.rand(b, device=state.device) < self.cfg.lang_dropout
        c = self.encode(state, batch["instruction"], batch.get("embodiment_id"), drop, batch["obs"].get("images"),
                        batch["obs"].get("image_mask"), batch["obs"].get("features"))
        t = None
        target = action
        if self.cfg.type == "dit":
            x_t, target, t = self.diffusion.add_noise(action)  # target: the noise (ddpm) or velocity (flow)
        else:
            x_t = None
        moe_stats = MoEStats() if self.cfg.type == "dit" and self.trunk.moe is not None else None
        preds = self._predict(x_t, t, c, batch["action_is_pad"], moe_stats)
        err_sum, count = action.new_zeros(()), action.new_zeros(())
        metrics = {}
        for (name, idx), pred in zip(c.groups, preds):
            tgt = (target if idx is None else target[idx])[..., : pred.shape[-1]]  # (n, H, A_k)
            pad = batch["action_is_pad"] if idx is None else batch["action_is_pad"][idx]
            valid = (~pad).to(pred.dtype)[..., None].expand_as(pred)  # (n, H, A_k)
            e, n = ((pred - tgt) ** 2 * valid).sum(), valid.sum()
            err_sum, count = err_sum + e, count + n
            if len(c.groups) > 1:
                metrics[f"loss/{name}"] = (e / n.clamp(min=1.0)).detach()
        own = err_sum / count.clamp(min=1.0)
        norm = batch.get("loss_norm")
        loss = own if norm is None else err_sum / norm
        metrics["loss"] = own.detach()
        if moe_stats is not None and moe_stats.layers:
            aux, z, moe_metrics = moe_stats_metrics(moe_stats)
            loss = loss + self.cfg.dit.moe.aux_loss_coef * aux + self.cfg.dit.moe.z_loss_coef * z
            metrics |= moe_metrics
        return loss, metrics

    # ---- inference -------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, obs: dict, instruction: list[str], embodiment: str | None = None,
                             generator: torch.Generator | list[torch.Generator] | None = None, *,
                             fast: bool | None = None, frame_keys: list[list] | None = None,
                             feature_cache: FrameFeatureCache | None = None) -> torch.Tensor:
        """obs["state"] (B, To, S) in robot units + instructions [B] -> actions (B, H, A) in robot units.

        `generator` draws the sampler's start noise: one for the batch, or one per sample (what the eval runner
        passes, so an episode's actions do not depend on which other episodes share its batch).

        `embodiment` names the robot (default: the active one, see `select_embodiment`); obs["images"] needs
        only that robot's cameras ({cam: (B, To, 3, h, w)}), others are ignored. obs["features"]
        {cam: (B, To, P, C)} (backbone tokens) may replace obs["images"]. With `feature_cache` (a
        FrameFeatureCache) and `frame_keys` [B][To] (stable per-frame keys, e.g. (episode, step)), only frames
        the cache has not seen go through the backbone.

        `fast` (default policy.fast_inference): the context's cross-attention keys/values once per chunk and the
        trunk and sampler without per-step module / scheduler overhead (dit_policy.models.fast); False runs
        the plain modules through the objective's sampler (the reference the fast path is tested against).
        """
        name = embodiment or self.active
        if name not in self.embodiments:
            raise ValueError(f"unknown embodiment '{name}', this policy serves {self.embodiment_names}")
        fast = self.cfg.fast_inference if fast is None else fast
        adapter, normalizer = self.adapters[name], self.normalizers[name]
        device = self.lang_pool[0].weight.device
        raw = obs["state"]
        state = torch.as_tensor(raw if torch.is_tensor(raw) else np.asarray(raw), dtype=torch.float32,
                                device=device)
        if state.ndim != 3 or state.shape[1:] != (self.obs_horizon, adapter.state_dim):
            raise ValueError(f"obs['state'] has shape {tuple(state.shape)}, expected "
                             f"[B, {self.obs_horizon}, {adapter.state_dim}] for '{name}'")
        if len(instruction) != state.shape[0]:
            raise ValueError(f"{len(instruction)} instructions for a batch of {state.shape[0]}")
        was_training = self.training
        if was_training:  # a full eval()/train() walk over every module costs ~2 ms: only when needed
            self.eval()
        state = normalizer.state.normalize(state)
        b, h, a = state.shape[0], self.action_horizon, adapter.action_dim
        guided = self.cfg.type == "dit" and self.cfg.guidance_scale != 1.0
        full_lang = fast and self.cfg.compile_inference  # a compiled chunk sees one context shape
        ids = torch.full((b,), self.embodiment_names.index(name), dtype=torch.long, device=device)
        images = {cam: torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, device=device)
                  for cam, x in (obs.get("images") or {}).items()}  # {cam: (B, To, 3, h, w)}
        features = obs.get("features")
        if features is None and feature_cache is not None and frame_keys is not None and images \
                and self.vision is not None:
            features = feature_cache.features(self.vision, images, frame_keys)  # {cam: (B, To, P, C)}
        if features is not None:
            features = {cam: torch.as_tensor(x, device=device) for cam, x in features.items()}
        if guided:  # conditional and unconditional halves, encoded once for the whole chunk
            drop = torch.cat([torch.zeros(b, dtype=torch.bool), torch.ones(b, dtype=torch.bool)]).to(device)
            images2 = {cam: torch.cat([x, x]) for cam, x in images.items()}
            feats2 = None if features is None else {cam: torch.cat([x, x]) for cam, x in features.items()}
            c = self.encode(state.repeat(2, 1, 1), list(instruction) * 2, ids.repeat(2), drop, images2, None, feats2,
                            full_lang=full_lang)
        else:
            c = self.encode(state, list(instruction), ids, None, images, None, features, full_lang=full_lang)
        if self.cfg.type == "dit":
            w = self.cfg.guidance_scale
            # noise-routed MoE: route once per denoising step of this chunk (the cache dies with the chunk)
            cache = RoutingCache() if self.trunk.noise_routed and self.cfg.dit.moe.cache else None
            if fast:  # inference mode skips autograd's version/view bookkeeping on every op of the loop;
                # the result is cloned outside it so callers get an ordinary tensor
                with torch.inference_mode():
                    action = self._fast.sample(self.trunk, adapter, self.diffusion, self.cfg.num_inference_steps,
                                               (b, h, a), device, generator, c.cond, c.ctx, c.ctx_mask,
                                               w if guided else None, cache, self.cfg.compile_inference)
                action = action.clone()
            else:
                def model_fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                    if not guided:
                        return self._predict(x_t, t, c, moe_cache=cache)[0]
                    out_c, out_u = self._predict(x_t.repeat(2, 1, 1), t.repeat(2), c, moe_cache=cache)[0].chunk(2)
                    # guidance is linear in the model output, so it is the same for epsilon and for velocity
                    return out_u + w * (out_c - out_u)

                action = self.diffusion.sample(model_fn, (b, h, a), device, generator, self.cfg.num_inference_steps)
        else:
            action = self._predict(None, None, c)[0]
        if was_training:
            self.train()
        action = action.float()
        return normalizer.action.unnormalize(action)

    # ---- robot loops (LeRobot's select_action convention) ---------------------------------------------
    def reset(self, generator: torch.Generator | list[torch.Generator] | None = None) -> None:
        """Start a new rollout for `select_action`: empty observation history, action queue and frame
        features. `generator` (optional) draws every chunk's start noise of this rollout."""
        self._rollout = RolloutState(self.obs_horizon, self.action_exec)
        self._rollout_generator = generator

    @torch.no_grad()
    def select_action(self, obs: dict, instruction: list[str] | str, embodiment: str | None = None
                      ) -> torch.Tensor:
        """One control step: the current observation in, one action (B, A) in robot units out.

        obs["state"] (B, S) and obs["images"] {cam: (B, 3, h, w)} (uint8 or float in [0, 1]) are the newest
        observation only; the policy keeps the last To (the first one repeated until there are To), plans a
        chunk when its action queue is empty and executes its first Ta actions, one per call, before planning
        again. Each frame goes through the vision backbone at most once, and only if a chunk will read it.
        Call `reset()` at the start of every episode.
        """
        if self._rollout is None:
            self.reset()
        roll = self._rollout
        name = embodiment or self.active
        device = self.lang_pool[0].weight.device
        raw = obs["state"]
        state = torch.as_tensor(raw if torch.is_tensor(raw) else np.asarray(raw), dtype=torch.float32,
                                device=device)
        if state.ndim != 2:
            raise ValueError(f"select_action: obs['state'] must be (B, S), got {tuple(state.shape)}")
        instruction = [instruction] * state.shape[0] if isinstance(instruction, str) else list(instruction)
        cams = set(self.embodiment_cameras[name]) if self.vision is not None else set()
        images = {cam: torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, device=device)
                  for cam, x in (obs.get("images") or {}).items() if cam in cams}
        bad = [cam for cam, x in images.items() if x.ndim != 4]
        if bad:
            raise ValueError(f"select_action: obs['images'][{bad[0]!r}] must be (B, 3, h, w)")
        roll.push(state, images)
        if roll.next_chunk_reads_newest:
            if self.training:
                self.eval()
                roll.encode_newest(self.vision)
                self.train()
            else:
                roll.encode_newest(self.vision)
        if roll.needs_chunk:
            chunk = self.predict_action_chunk(roll.observation(), instruction, name, self._rollout_generator)
            roll.enqueue(chunk)  # (B, H, A) -> the first Ta actions
        return roll.pop()  # (B, A)

    # ---- persistence (dit_policy.models.io) ------------------------------------------------------------
    def save_pretrained(self, path: str | Path, state_dict: dict | None = None) -> None:
        """Write model.safetensors, config.yaml and normalization.json into `path` (no pickle)."""
        save_pretrained(self, path, state_dict)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> Policy:
        """Load a policy saved by `save_pretrained` (or a training checkpoint dir)."""
        pcfg, embodiments, normalizers, sd = read_checkpoint(path)
        return load_weights(cls(pcfg, embodiments, normalizers), sd, path).to(device).eval()
