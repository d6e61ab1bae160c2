"""Launched by tests/training/test_training.py under `accelerate launch` (a helper script, not a test module).

    python -m tests.ddp_probe train --config C [key=value ...]
        the real `train.py` entry (`dit_policy.training.cli.main`), then every rank writes its final unwrapped
        weights to
        <run_dir>/rank_weights/rank<r>.safetensors, so the test can check that the ranks agree.
    python -m tests.ddp_probe fixed-batch --config C --out DIR --batch B --steps K [key=value ...]
        K real `update_policy` steps (the loop's function, under the loop's Accelerator) on one fixed
        global batch of B windows and fixed diffusion noise/timesteps; each of the P processes takes its
        B / P slice. Writes DIR/world<P>_rank<r>.safetensors (final weights), DIR/initial.safetensors and
        DIR/world<P>_rank<r>.json (per-step losses and gradient norms).

Why a fixed batch: the stream splits shards by rank and each rank has its own shuffle buffer, so 2 processes
at B / 2 do not see the 1-process batch of B; and the diffusion noise is drawn per rank. Fixing both isolates
what data parallelism promises: averaging the ranks' gradients is the gradient of the whole batch, also when
the ranks' slices hold different numbers of valid (unpadded) action steps (--uneven), because every rank
divides its error by the whole step's count (loop.step_loss_norm).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

import dit_policy.training.cli as cli
import dit_policy.training.loop as loop
from dit_policy.config import load_config
from dit_policy.data.mixture import embodiments_and_normalizers
from dit_policy.models.policy import Policy

INSTRUCTIONS = ["reach to the goal position", "close the drawer", "reach the red goal", "push the drawer shut"]


def _save(module: torch.nn.Module, path: Path) -> None:
    save_file({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}, str(path))


def run_train(cfg, argv: list[str]) -> int:
    seen: dict = {}
    update = loop.update_policy

    def recording(policy, batch, optimizer, scheduler, accelerator, grad_clip):
        seen["policy"], seen["accelerator"] = policy, accelerator
        return update(policy, batch, optimizer, scheduler, accelerator, grad_clip)

    loop.update_policy = recording  # train() looks it up in its module at call time
    rc = cli.main(argv)
    if rc:
        return rc
    acc = seen["accelerator"]
    out = cfg.run_dir / "rank_weights"
    out.mkdir(parents=True, exist_ok=True)
    _save(acc.unwrap_model(seen["policy"]), out / f"rank{acc.process_index}.safetensors")
    return 0


def fixed_batch(spec: dict, b: int, horizon: int, obs_horizon: int, seed: int = 0, uneven: bool = False) -> dict:
    """B normalized windows; sample i and i + B/2 have the same number of padded action steps, or (uneven)
    only the first half has padded steps, so that the two ranks' slices hold different valid counts."""
    g = torch.Generator().manual_seed(seed)
    s_dim, a_dim = int(spec["state_dim"]), int(spec["action_dim"])
    pad = torch.zeros(b, horizon, dtype=torch.bool)
    for i in range(b // 2):
        n = i % (horizon // 2) + 1 if uneven else i % (horizon // 2 + 1)  # padded steps at the chunk's end
        if n:
            pad[i, -n:] = True
            if not uneven:
                pad[i + b // 2, -n:] = True
    return {
        "obs": {"state": torch.randn(b, obs_horizon, s_dim, generator=g)},
        "obs_is_pad": torch.zeros(b, obs_horizon, dtype=torch.bool),
        "action": torch.rand(b, horizon, a_dim, generator=g) * 2 - 1,
        "action_is_pad": pad,
        "instruction": [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(b)],
        "embodiment_id": torch.zeros(b, dtype=torch.long),
    }


def run_fixed_batch(cfg, out: Path, b: int, steps: int, uneven: bool = False) -> None:
    accelerator = loop.make_accelerator(cfg)
    world, rank = accelerator.num_processes, accelerator.process_index
    if cfg.train.grad_clip <= 0:
        raise ValueError("fixed-batch needs train.grad_clip > 0 (it records the gradient norm)")
    if b % world:
        raise ValueError(f"--batch {b} is not divisible by {world} processes")
    _, manifests, _ = loop.ensure_datasets(cfg, accelerator)
    specs, normalizers = embodiments_and_normalizers(manifests, cfg.data.state_norm, cfg.data.action_norm)
    torch.manual_seed(cfg.train.seed)
    policy = Policy(cfg.policy, specs, normalizers)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        _save(policy, out / "initial.safetensors")
    full = fixed_batch(specs[0], b, cfg.policy.action_horizon, cfg.policy.obs_horizon, uneven=uneven)
    part = slice(rank * b // world, (rank + 1) * b // world)
    batch = {k: ({"state": v["state"][part]} if k == "obs" else v[part]) for k, v in full.items()}
    # the whole batch noised once by the policy's objective (ddpm | flow), with a fixed generator; each rank
    # trains on its slice of it instead of a per-rank random draw
    noised = policy.diffusion.add_noise(full["action"], generator=torch.Generator().manual_seed(1))
    x_t, target, t = (x[part] for x in noised)
    policy.diffusion.add_noise = lambda x0, generator=None: (x_t, target, t)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                                  betas=(0.9, 0.95))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, loop.lr_lambda(cfg.train.warmup_steps, cfg.train.steps, cfg.train.min_lr_ratio))
    policy, optimizer = accelerator.prepare(policy, optimizer)
    policy.train()
    losses, grad_norms = [], []
    batch = loop.to_device(batch, accelerator.device)
    raw = accelerator.unwrap_model(policy)
    count = float(raw.action_count(batch))
    for _ in range(steps):  # the loop's step: the step's global count (one all-reduce), then update_policy
        batch["loss_norm"] = loop.step_loss_norm(raw, [batch], accelerator)
        metrics = loop.update_policy(policy, batch, optimizer, scheduler, accelerator, cfg.train.grad_clip)
        losses.append(float(metrics["loss"]))
        grad_norms.append(float(metrics["grad_norm"]))  # of the (all-reduced) gradient, before clipping
    accelerator.wait_for_everyone()
    _save(accelerator.unwrap_model(policy), out / f"world{world}_rank{rank}.safetensors")
    (out / f"world{world}_rank{rank}.json").write_text(json.dumps({"losses": losses, "grad_norms": grad_norms,
                                                                   "batch": len(t), "count": count}))
    accelerator.end_training()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["train", "fixed-batch"])
    parser.add_argument("--config", required=True)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--uneven", action="store_true", help="the ranks' slices hold different valid counts")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_intermixed_args()
    cfg = load_config(args.config, args.overrides)
    if args.mode == "train":
        return run_train(cfg, ["--config", args.config, *args.overrides])
    run_fixed_batch(cfg, args.out, args.batch, args.steps, args.uneven)
    return 0


if __name__ == "__main__":
    sys.exit(main())
