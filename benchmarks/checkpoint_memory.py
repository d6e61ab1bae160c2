"""Peak memory per rank while an FSDP run saves a checkpoint: gathered (full) against sharded (JSON on stdout).

    python benchmarks/checkpoint_memory.py [--width 768] [--depth 8] [--data DIR] [--processes 2]

For each format, one `accelerate launch --config_file launch/fsdp_cpu_2proc.yaml` of this file (--worker) builds
the policy the way the loop does (configs/debug.yaml with a DiT of --width x --depth; FSDP2 over gloo, so it
runs on this CPU), takes one AdamW step and one EMA step on synthetic gradients (so the optimizer holds its two
moments), then times `save_step`, the loop's own checkpoint call (the EMA inference weights gathered into
model.safetensors, plus the train_state in that format). Around the save each rank resets its kernel peak-RSS
counter (/proc/self/clear_refs), so `peak_extra_mb` is how far above its resident size the save took that rank.
Also reported: the train_state bytes each format wrote, and the model's parameter count. Without --data it
writes the debug dataset (2 MetaWorld tasks x 2 scripted episodes) into a temporary directory.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rss_kb(field: str) -> int:
    return int(re.search(rf"{field}:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))


def worker(args: argparse.Namespace) -> None:
    import torch

    from dit_policy.config import load_config
    from dit_policy.training import loop

    cfg = load_config(str(ROOT / "configs" / "debug.yaml"), [
        f"data.root={args.data}", "data.generate.enabled=false", f"run_root={args.run_root}", f"name={args.format}",
        f"policy.dit.width={args.width}", f"policy.dit.depth={args.depth}", f"policy.dit.heads={args.width // 64}",
        f"train.checkpoint_format={args.format}"])
    accelerator = loop.make_accelerator(cfg)
    loop.set_threads(cfg.train.threads, accelerator)
    run_dir = loop.prepare_run_dir(cfg, accelerator)
    _, manifests, _ = loop.ensure_datasets(cfg, accelerator)
    state = loop.prepare_training(cfg, loop.build_policy(cfg, manifests, run_dir, None, accelerator), accelerator)
    raw = accelerator.unwrap_model(state.model)
    for p in raw.parameters():
        p.grad = torch.sin(p.detach() * 1000.0)
    state.optimizer.step()
    state.optimizer.zero_grad()
    state.ema.step(raw.parameters())
    accelerator.wait_for_everyone()
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := the current resident size
    before = _rss_kb("VmRSS")
    t0 = time.perf_counter()
    loop.save_step(cfg, accelerator, state, run_dir, 1)
    seconds = time.perf_counter() - t0
    report = {"rank": accelerator.process_index, "rss_before_mb": round(before / 1024, 1),
              "peak_extra_mb": round((_rss_kb("VmHWM") - before) / 1024, 1), "save_s": round(seconds, 2),
              "params": sum(p.numel() for p in raw.parameters())}  # a DTensor's numel is the whole tensor's
    out = Path(args.run_root) / f"{args.format}_rank{accelerator.process_index}.json"
    out.write_text(json.dumps(report))
    accelerator.wait_for_everyone()
    accelerator.end_training()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--width", type=int, default=768, help="DiT width (heads = width / 64)")
    p.add_argument("--depth", type=int, default=8, help="DiT blocks")
    p.add_argument("--data", default=None, help="a local dataset dir (default: the debug dataset, generated)")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--format", default="full", help=argparse.SUPPRESS)
    p.add_argument("--run-root", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        return worker(args)
    tmp = tempfile.TemporaryDirectory()
    if args.data is None:
        from data_tools.metaworld_gen import generate_metaworld

        args.data = str(Path(tmp.name) / "debug")
        generate_metaworld(args.data, suite="mt10", episodes_per_task=2, workers=1, seed=0,
                           tasks=["reach-v3", "drawer-close-v3"], progress=False)
    env = {**os.environ, "WANDB_MODE": "offline", "PYTHONPATH": str(ROOT)}
    out: dict = {"width": args.width, "depth": args.depth, "processes": args.processes}
    for fmt in ("full", "sharded"):
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
               str(ROOT / "launch" / "fsdp_cpu_2proc.yaml"), "--num_processes", str(args.processes),
               "--main_process_port", str(_free_port()), __file__, "--worker", "--format", fmt,
               "--run-root", tmp.name, "--data", args.data, "--width", str(args.width), "--depth", str(args.depth)]
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(f"checkpoint_memory: the {fmt} worker failed:\n{proc.stderr[-3000:]}")
        ranks = [json.loads((Path(tmp.name) / f"{fmt}_rank{r}.json").read_text()) for r in range(args.processes)]
        state = Path(tmp.name) / fmt / "checkpoints" / "step_1" / "train_state"
        out["params"] = ranks[0]["params"]
        out[fmt] = {"ranks": ranks, "max_peak_extra_mb": max(r["peak_extra_mb"] for r in ranks),
                    "train_state_mb": round(sum(f.stat().st_size for f in state.rglob("*") if f.is_file()) / 2**20,
                                            1)}
    out["peak_ratio_full_vs_sharded"] = round(out["full"]["max_peak_extra_mb"]
                                              / max(out["sharded"]["max_peak_extra_mb"], 1e-3), 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
