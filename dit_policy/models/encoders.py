"""Observation and language encoders.

TextEncoder   a frozen transformers encoder; token embeddings (or, with pooling="sentence", the one pooled
              sentence embedding) are computed once per unique instruction string and cached as rows of a
              table, so a batch costs one index lookup.
StateEncoder  per-embodiment MLP from proprioceptive state history to observation tokens + a pooled vector.
"""

from __future__ import annotations

import logging

import torch
from einops import rearrange
from torch import nn

from dit_policy.models.text_models import PACKAGED, resolve_text_encoder

log = logging.getLogger(__name__)


def sentence_embedding(tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """tokens (N, L, Dt), mask (N, L) bool -> (N, Dt): sentence-transformers' embedding, the masked mean of the
    token embeddings, L2-normalized."""
    weights = mask.unsqueeze(-1).float()  # (N, L, 1)
    pooled = (tokens * weights).sum(1) / weights.sum(1).clamp(min=1.0)  # (N, Dt)
    return torch.nn.functional.normalize(pooled, dim=-1)


class TextEncoder:
    """Frozen transformers text encoder with a per-instruction cache of token embeddings.

    It is deliberately not an nn.Module: its weights are never trained, never wrapped by DDP/FSDP and never
    written into checkpoints (the checkpoint stores its name and reloads it).
    """

    POOLINGS = ("tokens", "sentence")

    def __init__(self, name: str = "minilm", max_tokens: int = 16, pooling: str = "tokens"):
        if pooling not in self.POOLINGS:
            raise ValueError(f"text pooling must be one of {self.POOLINGS}, got '{pooling}'")
        from transformers import AutoModel, AutoTokenizer
        from transformers.utils import logging as hf_logging

        path = resolve_text_encoder(name)
        hf_logging.disable_progress_bar()
        try:
            self.tokenizer = AutoTokenizer.from_pretrained(path)
            self.model = AutoModel.from_pretrained(path).eval().requires_grad_(False)
        except OSError as err:
            raise OSError(
                f"cannot load text encoder '{name}' ({err.__class__.__name__}); pass a local model directory "
                f"or a packaged offline one: {', '.join(PACKAGED)} (dit_policy.models.text_models)"
            ) from None
        self.name, self.max_tokens, self.pooling = name, max_tokens, pooling
        self.dim = int(self.model.config.hidden_size)
        rows = 1 if pooling == "sentence" else max_tokens  # context tokens per instruction
        self._index: dict[str, int] = {}
        self._table = torch.zeros(0, rows, self.dim)  # (U, L, Dt)
        self._mask = torch.zeros(0, rows, dtype=torch.bool)  # (U, L)

    @torch.no_grad()
    def _add(self, texts: list[str]) -> None:
        enc = self.tokenizer(texts, padding="max_length", truncation=True, max_length=self.max_tokens,
                             return_tensors="pt")
        enc = {k: v.to(self.model.device) for k, v in enc.items()}
        tokens = self.model(**enc).last_hidden_state.float()  # (U', L, Dt)
        mask = enc["attention_mask"].bool()  # (U', L)
        if self.pooling == "sentence":
            tokens = sentence_embedding(tokens, mask).unsqueeze(1)  # (U', 1, Dt)
            mask = torch.ones(len(texts), 1, dtype=torch.bool, device=mask.device)  # (U', 1)
        device = self._table.device
        self._table = torch.cat([self._table, tokens.to(device)])
        self._mask = torch.cat([self._mask, mask.to(device)])
        for text in texts:
            self._index[text] = len(self._index)

    def to(self, device: torch.device | str) -> TextEncoder:
        self.model.to(device)
        self._table, self._mask = self._table.to(device), self._mask.to(device)
        return self

    def encode(self, texts: list[str], trim: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """texts [B] -> tokens (B, L, Dt) float32, mask (B, L) bool (True = real token). `trim`: L is the
        batch's longest instruction (columns that are padding in every row dropped), else max_tokens."""
        new = sorted({t for t in texts if t not in self._index})
        if new:
            self._add(new)
        ids = torch.tensor([self._index[t] for t in texts], device=self._table.device)
        mask = self._mask[ids]  # (B, max_tokens)
        if not trim:
            return self._table[ids], mask
        length = int(mask.sum(1).max())  # drop columns that are padding for every row: no attention cost
        return self._table[ids, :length], mask[:, :length]  # (B, L, Dt), (B, L)


class StateEncoder(nn.Module):
    """State history (B, To, S) -> observation tokens (B, To, D) and a pooled vector (B, D)."""

    def __init__(self, state_dim: int, obs_horizon: int, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(state_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.pos = nn.Parameter(torch.zeros(1, obs_horizon, dim))
        self.pool = nn.Sequential(nn.SiLU(), nn.Linear(obs_horizon * dim, dim))

    def forward(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.mlp(state) + self.pos  # (B, To, D)
        return tokens, self.pool(rearrange(tokens, "b t d -> b (t d)"))  # (B, To, D), (B, D)
