"""Saving and loading policies: a `save_pretrained` dir (also what every training checkpoint holds) is
model.safetensors (no pickle), config.yaml (the policy config and the embodiment specs) and normalization.json
(per-embodiment stats). Errors are one line naming the path; a training checkpoint's files are checked
against its sha256 manifest before anything is read.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import torch
import yaml
from omegaconf import OmegaConf
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dit_policy.checksums import MANIFEST, verify
from dit_policy.config import PolicyConfig
from dit_policy.data.normalize import Normalizer

FILES = ("model.safetensors", "config.yaml", "normalization.json")


def save_pretrained(policy: torch.nn.Module, path: str | Path, state_dict: dict | None = None) -> None:
    """Write `policy` (or `state_dict` with its config, e.g. gathered EMA weights) into dir `path`."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    sd = state_dict if state_dict is not None else policy.state_dict()
    if any(k.startswith("trunk.") and ".lora_A." in k for k in sd):
        from dit_policy.models.lora import merge_trunk_lora  # peft only when LoRA was used

        sd = merge_trunk_lora(policy, sd)  # a LoRA fine-tune saves plain weights: from_pretrained needs no peft
    save_file({k: v.detach().cpu().contiguous() for k, v in sd.items()}, str(path / "model.safetensors"))
    meta = {"policy": asdict(policy.cfg), "embodiments": list(policy.embodiments.values())}
    (path / "config.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    norms = {name: n.to_dict() for name, n in policy.normalizers.items()}
    (path / "normalization.json").write_text(json.dumps(norms, indent=1))


def load_weights(policy: torch.nn.Module, sd: dict, path: str | Path) -> torch.nn.Module:
    """`policy` with the checkpoint weights `sd` (read from `path`); ValueError names any key or shape that
    does not fit."""
    own = policy.state_dict()
    missing, unexpected = sorted(set(own) - set(sd)), sorted(set(sd) - set(own))
    bad = [k for k in own if k in sd and own[k].shape != sd[k].shape]
    if missing or unexpected or bad:
        raise ValueError(f"checkpoint {path} does not fit the model: missing={missing[:5]} "
                         f"unexpected={unexpected[:5]} shape_mismatch={bad[:5]}")
    policy.load_state_dict(sd)
    return policy


def read_checkpoint(path: str | Path) -> tuple[PolicyConfig, list[dict], dict[str, Normalizer], dict]:
    """(policy config, embodiment specs, normalizers, state_dict) of a `save_pretrained` / checkpoint dir.

    A missing dir or file raises FileNotFoundError, unreadable contents ValueError; one line naming the path.
    A training checkpoint (with a manifest.json) whose files differ from their sha256 is a CheckpointError.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint dir not found: {path}")
    for name in FILES:
        if not (path / name).is_file():
            raise FileNotFoundError(f"checkpoint {path} lacks {name}")
    if (path / MANIFEST).is_file():  # a training checkpoint: its hashes are checked before anything is read
        verify(path.resolve(), only=FILES)  # named by its step dir, not `last`
    try:
        meta = yaml.safe_load((path / "config.yaml").read_text())
        pcfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PolicyConfig), meta["policy"]))
        pcfg.vision.pretrained = "false"  # the checkpoint holds the trained backbone
        embodiments = list(meta["embodiments"])
        norms = json.loads((path / "normalization.json").read_text())
        normalizers = {e["name"]: Normalizer.from_dict(norms[e["name"]]) for e in embodiments}
    except Exception as err:  # noqa: BLE001 - any parse failure means a corrupt checkpoint
        raise ValueError(f"corrupt checkpoint metadata in {path}: {str(err).splitlines()[0]}") from None
    try:
        sd = load_file(str(path / "model.safetensors"))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(f"corrupt checkpoint file {path / 'model.safetensors'}: {err}") from None
    return pcfg, embodiments, normalizers, sd
