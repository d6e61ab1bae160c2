"""FSDP2 pieces of the loop: an FSDP launch honoured on the CPU, full weights from shards, a shard-aware EMA.

Under FSDP2 (`fully_shard`, DiTBlock as the wrap unit) every parameter is a DTensor holding 1/world of its rows
on each rank. Three things in the loop must then be collectives that every rank takes part in:
  - the inference weights a checkpoint exports (model.safetensors is the full model, gathered from the shards);
  - the EMA's saved state (its shadow weights are shards too: saving rank 0's would lose the others');
  - loading that EMA state back (each rank keeps its own rows of the full tensors).
Without FSDP the helpers below are the plain state dicts, unchanged.
"""

from __future__ import annotations

import torch
from accelerate import Accelerator
from diffusers.training_utils import EMAModel
from torch.distributed.tensor import DTensor, distribute_tensor

from dit_policy.config import ConfigError


def enable_cpu_fsdp(accelerator: Accelerator) -> None:
    """Honour an FSDP launch config (launch/fsdp_cpu_2proc.yaml) on a machine without GPUs.

    accelerate 1.16 switches to FSDP only when its process group sits on an accelerator device; with cpu=True it
    builds a gloo MULTI_CPU state, drops the FSDP plugin, and `prepare` then wraps the model in DDP: an FSDP
    launch silently trains as DDP (measured; tests/training/test_scale.py asserts the DTensor parameters). FSDP2 runs on
    gloo, so this puts the state back to FSDP with the plugin that `accelerate launch` described in its FSDP_*
    variables; `prepare`, `clip_grad_norm_`, `save_state`/`load_state` (sharded, torch.distributed.checkpoint)
    then take accelerate's own FSDP2 paths, as on GPUs."""
    from accelerate.state import AcceleratorState, PartialState
    from accelerate.utils import DistributedType, FullyShardedDataParallelPlugin

    plugin = FullyShardedDataParallelPlugin()  # from FSDP_VERSION, FSDP_TRANSFORMER_CLS_TO_WRAP, ...
    if plugin.fsdp_version != 2:
        raise ConfigError(f"launch config: FSDP on the CPU needs fsdp_version: 2, got {plugin.fsdp_version}")
    if accelerator.mixed_precision != "no":
        plugin.set_mixed_precision(accelerator.mixed_precision)
    state = AcceleratorState()
    state.fsdp_plugin = plugin
    state.distributed_type = PartialState._shared_state["distributed_type"] = DistributedType.FSDP


def full_tensor(t: torch.Tensor) -> torch.Tensor:
    """The whole tensor of a DTensor shard (an all-gather: every rank must call it), else `t` itself."""
    return t.full_tensor() if isinstance(t, DTensor) else t


def full_state_dict(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """`module.state_dict()` with every shard gathered (collective under FSDP, in the same key order on all
    ranks), detached copies so later updates do not change it."""
    return {k: full_tensor(v).detach().clone() for k, v in module.state_dict().items()}


class ShardedEMA(EMAModel):
    """diffusers' EMAModel whose saved state holds full tensors under FSDP, whatever the world size.

    `state_dict()` gathers the shadow shards (collective: accelerate's save_state calls it on every rank and
    writes rank 0's copy); `load_state_dict()` gives each rank its own rows again, laid out like the live
    shadow shards. Without DTensors both are EMAModel's own."""

    def state_dict(self) -> dict:
        sd = super().state_dict()
        sd["shadow_params"] = [full_tensor(p) for p in self.shadow_params]
        return sd

    def load_state_dict(self, state_dict: dict) -> None:
        like = list(self.shadow_params)
        super().load_state_dict(state_dict)
        if len(self.shadow_params) != len(like):
            raise ValueError(f"EMA state holds {len(self.shadow_params)} tensors, the model {len(like)}")
        self.shadow_params = [
            distribute_tensor(p.to(live.device, live.dtype), live.device_mesh, live.placements)
            if isinstance(live, DTensor) and not isinstance(p, DTensor) else p
            for p, live in zip(self.shadow_params, like)]
