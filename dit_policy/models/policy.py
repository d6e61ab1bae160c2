"""The one Policy class: encoders + embodiment adapters + a DiT diffusion head (or an MLP-BC baseline head).

API
    policy(batch) -> (loss, metrics)                         training, on normalized batches from the stream
    policy.predict_action_chunk(obs, instruction) -> [B,H,A] inference, robot units in and out
    policy.save_pretrained(dir) / Policy.from_pretrained(dir) safetensors + config.yaml + normalization.json
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import OmegaConf
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from dit_policy.config import PolicyConfig
from dit_policy.data.normalize import Normalizer
from dit_policy.diffusion import Diffusion
from dit_policy.models.dit import DiT, dit_dims
from dit_policy.models.encoders import StateEncoder, TextEncoder


@functools.lru_cache(maxsize=4)
def get_text_encoder(name: str, max_tokens: int) -> TextEncoder:
    """One frozen text encoder (and its instruction cache) per process and name."""
    return TextEncoder(name, max_tokens)


class EmbodimentAdapter(nn.Module):
    """Per-robot input/output layers around the shared trunk: state encoder, action in/out projections."""

    def __init__(self, state_dim: int, action_dim: int, obs_horizon: int, dim: int, diffusion: bool):
        super().__init__()
        self.state_enc = StateEncoder(state_dim, obs_horizon, dim)
        if diffusion:
            self.action_in = nn.Linear(action_dim, dim)
            self.action_out = nn.Linear(dim, action_dim)


class Policy(nn.Module):
    """Language-conditioned diffusion-transformer policy for one or more embodiments.

    Per chunk, the condition is computed once:
        language  instruction -> frozen text encoder tokens (B, L, Dt) -> projected to (B, L, D);
                  mean-pooled sentence embedding -> MLP -> (B, D)
        state     (B, To, S) -> embodiment StateEncoder -> tokens (B, To, D) and pooled (B, D)
        cond      pooled state + pooled language (B, D)  -> AdaLN-Zero in every DiT block
        context   [language tokens; state tokens] (B, L + To, D) -> cross-attention keys/values
    Then `dit`: noisy actions (B, H, A) -> action_in -> DiT trunk -> action_out -> epsilon (B, H, A), sampled
    with DDIM. `mlp_bc`: [pooled state; pooled language] -> MLP -> actions (B, H, A), trained with MSE.
    """

    def __init__(self, cfg: PolicyConfig, embodiment: dict, normalizer: Normalizer):
        super().__init__()
        self.cfg = cfg
        self.embodiment = dict(embodiment)
        self.normalizer = normalizer
        name = embodiment["name"]
        if normalizer.embodiment != name:
            raise ValueError(f"normalizer is for '{normalizer.embodiment}', embodiment is '{name}'")
        self.state_dim, self.action_dim = int(embodiment["state_dim"]), int(embodiment["action_dim"])
        dims = dit_dims(cfg.dit.size, cfg.dit.width, cfg.dit.depth, cfg.dit.heads)
        d = dims["width"]
        self.text = get_text_encoder(cfg.text_encoder, cfg.max_tokens)
        is_dit = cfg.type == "dit"
        # only parameters that reach the loss exist (DDP requires it): language tokens feed the DiT's
        # cross-attention, the null instruction only exists when instructions are dropped in training
        self.lang_proj = nn.Linear(self.text.dim, d) if is_dit else None
        self.lang_pool = nn.Sequential(nn.Linear(self.text.dim, d), nn.SiLU(), nn.Linear(d, d))
        self.null_lang = nn.Parameter(torch.zeros(d)) if cfg.lang_dropout > 0 else None
        self.adapters = nn.ModuleDict(
            {name: EmbodimentAdapter(self.state_dim, self.action_dim, cfg.obs_horizon, d, is_dit)}
        )
        if is_dit:
            self.trunk = DiT(d, dims["depth"], dims["heads"], cfg.action_horizon, cfg.dit.mlp_ratio,
                             cfg.dit.dropout)
            self.diffusion = Diffusion(cfg.num_train_timesteps, cfg.beta_schedule, cfg.num_inference_steps)
        else:
            layers: list[nn.Module] = []
            width = 2 * d
            for _ in range(cfg.mlp_layers):
                layers += [nn.Linear(width, cfg.mlp_hidden), nn.GELU()]
                width = cfg.mlp_hidden
            layers.append(nn.Linear(width, cfg.action_horizon * self.action_dim))
            self.head = nn.Sequential(*layers)
        self.initialize_weights()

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

    @property
    def num_inference_steps(self) -> int:
        return self.cfg.num_inference_steps

    @num_inference_steps.setter
    def num_inference_steps(self, k: int) -> None:
        self.cfg.num_inference_steps = int(k)

    def initialize_weights(self) -> None:
        """Init outside the trunk (the trunk inits itself, AdaLN-Zero)."""
        for adapter in self.adapters.values():
            if hasattr(adapter, "action_out"):
                # zero output projection: the initial epsilon prediction is 0 and the loss starts at E[eps^2]=1
                nn.init.zeros_(adapter.action_out.weight)
                nn.init.zeros_(adapter.action_out.bias)

    # ---- encoding (once per chunk) ---------------------------------------------------------------------
    def encode(self, state: torch.Tensor, instruction: list[str], drop_lang: torch.Tensor | None = None):
        """Normalized state (B, To, S) + instructions [B] -> cond (B, D), ctx (B, L+To, D), ctx_mask (B, L+To)."""
        device = state.device
        if self.text._table.device != device:
            self.text.to(device)
        obs_tok, obs_pool = self.adapters[self.embodiment["name"]].state_enc(state)  # (B, To, D), (B, D)
        lang, lang_mask = self.text.encode(instruction)  # (B, L, Dt), (B, L)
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
            return cond, None, None, pooled
        ctx = torch.cat([self.lang_proj(lang), obs_tok], dim=1)  # (B, L + To, D)
        ctx_mask = torch.cat([lang_mask, torch.ones(obs_tok.shape[:2], dtype=torch.bool, device=device)], 1)
        return cond, ctx, ctx_mask, pooled

    def _eps(self, x_t, t, cond, ctx, ctx_mask):
        adapter = self.adapters[self.embodiment["name"]]
        feat = self.trunk(adapter.action_in(x_t), t, cond, ctx, ctx_mask)  # (B, H, D)
        return adapter.action_out(feat)  # (B, H, A)

    # ---- training --------------------------------------------------------------------------------------
    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        state = batch["obs"]["state"]  # (B, To, S), normalized
        action = batch["action"]  # (B, H, A), normalized
        valid = (~batch["action_is_pad"]).to(action.dtype)[..., None].expand_as(action)  # (B, H, A)
        drop = None
        if self.training and self.cfg.lang_dropout > 0:
            drop = torch.rand(state.shape[0], device=state.device) < self.cfg.lang_dropout
        cond, ctx, ctx_mask, pooled = self.encode(state, batch["instruction"], drop)
        if self.cfg.type == "dit":
            x_t, noise, t = self.diffusion.add_noise(action)
            err = (self._eps(x_t, t, cond, ctx, ctx_mask) - noise) ** 2
        else:
            pred = self.head(pooled).view(action.shape)  # (B, H, A)
            err = (pred - action) ** 2
        loss = (err * valid).sum() / valid.sum().clamp(min=1.0)
        return loss, {"loss": loss.detach()}

    # ---- inference -------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, obs: dict, instruction: list[str],
                             generator: torch.Generator | None = None) -> torch.Tensor:
        """obs["state"] (B, To, S) in robot units + instructions [B] -> actions (B, H, A) in robot units."""
        device = next(self.parameters()).device
        state = torch.as_tensor(np.asarray(obs["state"]) if not torch.is_tensor(obs["state"]) else obs["state"],
                                dtype=torch.float32, device=device)
        if state.ndim != 3 or state.shape[1:] != (self.obs_horizon, self.state_dim):
            raise ValueError(f"obs['state'] has shape {tuple(state.shape)}, expected "
                             f"[B, {self.obs_horizon}, {self.state_dim}]")
        if len(instruction) != state.shape[0]:
            raise ValueError(f"{len(instruction)} instructions for a batch of {state.shape[0]}")
        was_training = self.training
        self.eval()
        state = self.normalizer.state.normalize(state)
        b, h, a = state.shape[0], self.action_horizon, self.action_dim
        guided = self.cfg.type == "dit" and self.cfg.guidance_scale != 1.0
        if guided:  # conditional and unconditional halves, encoded once for the whole chunk
            drop = torch.cat([torch.zeros(b, dtype=torch.bool), torch.ones(b, dtype=torch.bool)]).to(device)
            cond, ctx, ctx_mask, pooled = self.encode(state.repeat(2, 1, 1), list(instruction) * 2, drop)
        else:
            cond, ctx, ctx_mask, pooled = self.encode(state, list(instruction))
        if self.cfg.type == "dit":
            w = self.cfg.guidance_scale

            def eps_fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                if not guided:
                    return self._eps(x_t, t, cond, ctx, ctx_mask)
                e_c, e_u = self._eps(x_t.repeat(2, 1, 1), t.repeat(2), cond, ctx, ctx_mask).chunk(2)
                return e_u + w * (e_c - e_u)

            action = self.diffusion.sample(eps_fn, (b, h, a), device, generator, self.cfg.num_inference_steps)
        else:
            action = self.head(pooled).view(b, h, a)
        self.train(was_training)
        return self.normalizer.action.unnormalize(action.float())  # (B, H, A), robot units

    # ---- persistence -----------------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path, state_dict: dict | None = None) -> None:
        """Write model.safetensors, config.yaml and normalization.json into `path` (no pickle)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        sd = state_dict if state_dict is not None else self.state_dict()
        save_file({k: v.detach().cpu().contiguous() for k, v in sd.items()}, str(path / "model.safetensors"))
        meta = {"policy": asdict(self.cfg), "embodiments": [self.embodiment]}
        (path / "config.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
        (path / "normalization.json").write_text(json.dumps({self.normalizer.embodiment:
                                                             self.normalizer.to_dict()}, indent=1))

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> Policy:
        """Load a policy saved by `save_pretrained` (or a training checkpoint dir)."""
        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"checkpoint dir not found: {path}")
        for name in ("model.safetensors", "config.yaml", "normalization.json"):
            if not (path / name).is_file():
                raise FileNotFoundError(f"checkpoint {path} lacks {name}")
        try:
            meta = yaml.safe_load((path / "config.yaml").read_text())
            pcfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PolicyConfig), meta["policy"]))
            embodiment = meta["embodiments"][0]
            norms = json.loads((path / "normalization.json").read_text())
            normalizer = Normalizer.from_dict(norms[embodiment["name"]])
        except Exception as err:  # noqa: BLE001 - any parse failure means a corrupt checkpoint
            raise ValueError(f"corrupt checkpoint metadata in {path}: {str(err).splitlines()[0]}") from None
        policy = cls(pcfg, embodiment, normalizer)
        try:
            sd = load_file(str(path / "model.safetensors"))
        except (SafetensorError, OSError, ValueError) as err:
            raise ValueError(f"corrupt checkpoint file {path / 'model.safetensors'}: {err}") from None
        own = policy.state_dict()
        missing, unexpected = sorted(set(own) - set(sd)), sorted(set(sd) - set(own))
        bad = [k for k in own if k in sd and own[k].shape != sd[k].shape]
        if missing or unexpected or bad:
            raise ValueError(f"checkpoint {path} does not fit the model: missing={missing[:5]} "
                             f"unexpected={unexpected[:5]} shape_mismatch={bad[:5]}")
        policy.load_state_dict(sd)
        return policy.to(device).eval()
