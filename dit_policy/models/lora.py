"""LoRA on the trunk, folded back into plain weights: what `save_pretrained` exports (no peft needed to load)."""

from __future__ import annotations

import torch
from torch import nn


def merge_trunk_lora(policy: nn.Module, sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state_dict with the trunk's LoRA folded into plain Linear weights: W + (alpha / r) B A.

    `sd` may hold other values than the module (e.g. EMA weights); only the module's LoRA scaling is read.
    Vision LoRA (policy.vision.lora_rank) is part of the plain policy and is left as it is.
    """
    from peft.tuners.lora import LoraLayer

    out = dict(sd)
    for name, m in policy.named_modules():
        if not (name.startswith("trunk.") and isinstance(m, LoraLayer)):
            continue
        w = out.pop(f"{name}.base_layer.weight")  # (out, in)
        delta = torch.zeros_like(w, dtype=torch.float32)
        for adapter, scale in m.scaling.items():
            a = out.pop(f"{name}.lora_A.{adapter}.weight").float()  # (r, in)
            b = out.pop(f"{name}.lora_B.{adapter}.weight").float()  # (out, r)
            delta += scale * (b @ a)  # (out, in)
        out[f"{name}.weight"] = (w.float() + delta).to(w.dtype)
        if f"{name}.base_layer.bias" in out:
            out[f"{name}.bias"] = out.pop(f"{name}.base_layer.bias")
    return out
