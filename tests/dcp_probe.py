"""Launched by tests/training/test_sharded_checkpoints.py, alone or under `accelerate launch` (a helper script,
not a test module).

    python -m tests.dcp_probe save|load RUN_DIR --config C [key=value ...]

builds the training state the way the loop does (make_accelerator, which honours an FSDP launch on the CPU;
build_policy; prepare_training), then
  - save: takes two optimizer steps on gradients that differ per element (sin of the weights), steps the EMA
    and the lr schedule, and writes checkpoint step_2 of RUN_DIR through save_checkpoint in the format
    train.checkpoint_format names (auto = sharded under FSDP);
  - load: restores the newest checkpoint of RUN_DIR into a fresh state through load_checkpoint.
Either way the main process then writes RUN_DIR/probe_<mode>_<distributed type>_w<world size>.safetensors:
the whole state gathered from the ranks ("model/<fqn>", "optim/state/<fqn>/<field>", "ema/<i>") and a JSON beside it with the
distributed type, the lr and the EMA step, so the test can compare what was saved with what was loaded.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
)

from dit_policy.config import load_config
from dit_policy.training import loop
from dit_policy.training.checkpoint import (
    _base_optimizer,
    _flatten_optimizer,
    is_sharded,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)


def gathered(state) -> dict[str, torch.Tensor]:
    """The whole state on the main process (collective; the other ranks get an empty dict)."""
    opts = StateDictOptions(full_state_dict=True, cpu_offload=True)
    out = {f"model/{k}": v for k, v in get_model_state_dict(state.model, options=opts).items()}
    osd = get_optimizer_state_dict(state.model, _base_optimizer(state.optimizer), options=opts)
    shadow = state.ema.state_dict()["shadow_params"]  # ShardedEMA gathers, on every rank
    if not out:
        return {}
    out |= {f"optim/{k}": v for k, v in _flatten_optimizer(osd)[0].items()}
    out |= {f"ema/{i}": p.detach().cpu() for i, p in enumerate(shadow)}
    return {k: v.contiguous() for k, v in out.items()}


def main() -> int:
    mode, run_dir, args = sys.argv[1], Path(sys.argv[2]), sys.argv[3:]
    cfg = load_config(args[args.index("--config") + 1], args[args.index("--config") + 2:])
    accelerator = loop.make_accelerator(cfg)
    torch.manual_seed(cfg.train.seed)
    _, manifests, _ = loop.ensure_datasets(cfg, accelerator)
    policy = loop.build_policy(cfg, manifests, run_dir, None, accelerator)
    state = loop.prepare_training(cfg, policy, accelerator)
    raw = accelerator.unwrap_model(state.model)
    if mode == "save":
        for step in range(2):
            for p in raw.parameters():
                p.grad = torch.sin(p.detach() * 1000.0 + step)  # elementwise, so DTensor shards stay shards
            state.optimizer.step()
            state.scheduler.step()
            state.optimizer.zero_grad()
            state.ema.step(raw.parameters())
        save_checkpoint(accelerator, run_dir, 2, lambda path: None, state,
                        sharded=is_sharded(cfg.train.checkpoint_format, accelerator.is_fsdp2))
    else:
        ckpt = latest_checkpoint(run_dir)
        load_checkpoint(accelerator, ckpt, state)
    full = gathered(state)
    if accelerator.is_main_process:
        kind = str(accelerator.distributed_type).split(".")[-1]
        name = f"probe_{mode}_{kind.lower()}_w{accelerator.num_processes}"
        save_file(full, str(run_dir / f"{name}.safetensors"))
        (run_dir / f"{name}.json").write_text(json.dumps({
            "distributed_type": kind, "lr": state.scheduler.get_last_lr()[0],
            "ema_step": state.ema.optimization_step}))
    accelerator.wait_for_everyone()
    accelerator.end_training()
    return 0


if __name__ == "__main__":
    sys.exit(main())
