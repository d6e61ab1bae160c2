"""Launched by tests/training/test_scale.py under `accelerate launch` (a helper script, not a test module).

    python -m tests.scale_probe --config C [key=value ...]

runs the real `train.py` entry (`dit_policy.training.cli.main`) and records what actually ran, from inside the
loop: every rank writes <run_dir>/rank_report/rank<r>.json with its process index, world size, machine
(node) rank, the accelerate distributed type, whether the policy is an FSDP2 module and how many of its
parameters are DTensors (and how many elements this rank holds), how many DiTBlocks are FSDP units, the per-step losses, and a SHA-256 of its
final full weights; and <run_dir>/rank_report/rank<r>.safetensors with those weights (gathered from the
shards under FSDP: a collective every rank takes part in).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys

import torch
from safetensors.torch import save_file

import dit_policy.training.cli as cli
import dit_policy.training.loop as loop
from dit_policy.config import load_config
from dit_policy.models.dit import DiTBlock


def full_weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The module's full state dict on every rank (DTensor shards all-gathered, in key order on all ranks)."""
    out = {}
    for k, v in module.state_dict().items():
        v = v.full_tensor() if hasattr(v, "full_tensor") else v
        out[k] = v.detach().cpu().contiguous()
    return out


def digest(weights: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(weights):
        h.update(k.encode())
        h.update(weights[k].numpy().tobytes())
    return h.hexdigest()


def main() -> int:
    args = sys.argv[1:]
    cfg = load_config(args[args.index("--config") + 1], [a for a in args[args.index("--config") + 2:]])
    seen: dict = {"losses": []}
    update = loop.update_policy

    def recording(policy, batch, optimizer, scheduler, accelerator, grad_clip):
        seen["policy"], seen["accelerator"] = policy, accelerator
        metrics = update(policy, batch, optimizer, scheduler, accelerator, grad_clip)
        seen["losses"].append(float(metrics["loss"]))
        return metrics

    make = loop.make_accelerator

    def gathering(cfg):  # the weights are gathered before end_training() destroys the process group
        accelerator = make(cfg)
        end = accelerator.end_training

        def end_training():
            seen["weights"] = full_weights(accelerator.unwrap_model(seen["policy"]))
            end()

        accelerator.end_training = end_training
        return accelerator

    loop.update_policy, loop.make_accelerator = recording, gathering  # train() looks both up at call time
    rc = cli.main(args)
    if rc:
        return rc
    from torch.distributed.fsdp import FSDPModule

    acc, policy, weights = seen["accelerator"], seen["policy"], seen["weights"]
    raw = acc.unwrap_model(policy)
    params = list(raw.parameters())
    report = {"process_index": acc.process_index, "num_processes": acc.num_processes,
              "machine_rank": int(os.environ["GROUP_RANK"]),  # torchrun's node rank
              "local_rank": acc.local_process_index, "pid": os.getpid(),
              "distributed_type": str(acc.distributed_type).split(".")[-1],
              "fsdp_module": isinstance(policy, FSDPModule),
              "dit_blocks": sum(isinstance(m, DiTBlock) for m in raw.modules()),
              "fsdp_dit_blocks": sum(isinstance(m, DiTBlock) and isinstance(m, FSDPModule) for m in raw.modules()),
              "slurm_nodeid": os.environ.get("SLURM_NODEID"),
              "dtensor_params": sum(hasattr(p, "full_tensor") for p in params), "params": len(params),
              "local_numel": sum((p.to_local() if hasattr(p, "to_local") else p).numel() for p in params),
              "full_numel": sum(v.numel() for k, v in weights.items() if k in dict(raw.named_parameters())),
              "losses": seen["losses"], "weights_sha256": digest(weights)}
    out = cfg.run_dir / "rank_report"
    out.mkdir(parents=True, exist_ok=True)
    save_file(weights, str(out / f"rank{acc.process_index}.safetensors"))
    (out / f"rank{acc.process_index}.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
