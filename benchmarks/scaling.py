"""Scaling on the CPU: samples/s at 1 process against 2 (DDP, FSDP2), and memory per rank, per trunk size; JSON.

    python benchmarks/scaling.py                                  # dit-s and dit-b, 1 proc / DDP / FSDP
    python benchmarks/scaling.py --sizes s,b --steps 40 --warmup 8 --out scaling.json
    python benchmarks/scaling.py --sizes tiny --modes single,fsdp --steps 3 --warmup 1 train.threads=1

Every run is the real training entry (`dit_policy.training.cli.main`, what train.py runs) on --config
(configs/debug.yaml: the tiny MetaWorld data it generates, batch 16 per process) with policy.dit.size=<size>,
train.steps=--steps, then the extra key=value overrides:
  single  one process (`python benchmarks/scaling.py worker ...`);
  ddp     `accelerate launch --config_file launch/cpu_2proc.yaml` (2 processes, gloo DDP);
  fsdp    `accelerate launch --config_file launch/fsdp_cpu_2proc.yaml` (2 processes, FSDP2 on DiTBlock).
The batch size is per process, so 2 processes train twice the samples per step (data parallelism's usual
weak scaling). Each rank times its own steps from inside the loop (the end of one optimizer step to the end of
the next, so data, EMA and logging count; start-up, data generation and checkpoints do not), after --warmup
steps; a run's samples/s is its global samples per step over rank 0's median step time (ranks wait for each
other in every gradient reduction). Intra-op threads follow train.threads (0: the machine's cores split over
the processes), reported per run.

Memory per rank: peak RSS up to the last training step (getrusage ru_maxrss: the whole process, torch runtime
and data stream included), the RSS when the first step began, the peak including the final checkpoint (which
gathers full state dicts on rank 0, so FSDP's rank 0 briefly holds the whole model and optimizer state), and
the model state this rank holds: its trainable parameters (the local shard under FSDP) x fp32 x (weights,
gradients, AdamW's two moments, EMA) = 5 copies.

JSON: {"benchmark": "scaling", "config", "sizes", "modes", "steps", "warmup", "batch_size_per_process",
"cpu_count", "runs": {size: {mode: {"processes", "distributed_type", "threads_per_process", "samples_per_s",
"step_s_median", "timed_steps", "final_loss", "trunk_params", "ranks": [{"peak_rss_mib", "rss_first_step_mib",
"peak_rss_with_checkpoint_mib", "model_state_mib", "local_params"}]}}}, "speedup_vs_single": {size: {mode: x}},
"model_state_fsdp_over_ddp": {size: x}, "peak_rss_fsdp_over_ddp": {size: x}}.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LAUNCH = {"ddp": "launch/cpu_2proc.yaml", "fsdp": "launch/fsdp_cpu_2proc.yaml"}
MODES = ("single", "ddp", "fsdp")
MIB = 2 ** 20
STATE_COPIES = 5  # weights, gradients, AdamW exp_avg and exp_avg_sq, EMA shadow (all fp32)


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / MIB


def worker(config: str, out: Path, overrides: list[str]) -> int:
    """One training run (this process is one rank); writes out/rank<r>.json with its step times and memory."""
    import torch

    import dit_policy.training.cli as cli
    import dit_policy.training.loop as loop

    seen: dict = {"ends": [], "losses": []}
    update = loop.update_policy

    def timed(policy, batch, optimizer, scheduler, accelerator, grad_clip):
        if not seen["ends"]:
            seen["rss_first_step"] = _rss_mib()
            seen["policy"], seen["accelerator"] = policy, accelerator
        metrics = update(policy, batch, optimizer, scheduler, accelerator, grad_clip)
        seen["losses"].append(float(metrics["loss"]))
        seen["ends"].append(time.perf_counter())
        seen["peak_rss_train"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
        return metrics

    loop.update_policy = timed  # train() looks it up in its module at call time
    rc = cli.main(["--config", config, *overrides])
    if rc:
        return rc
    acc, policy = seen["accelerator"], seen["policy"]
    raw = acc.unwrap_model(policy)
    local = sum((p.to_local() if hasattr(p, "to_local") else p).numel() for p in raw.parameters() if p.requires_grad)
    report = {"process_index": acc.process_index, "num_processes": acc.num_processes,
              "distributed_type": str(acc.distributed_type).split(".")[-1], "threads": torch.get_num_threads(),
              "step_ends": seen["ends"], "losses": seen["losses"], "local_params": local,
              "model_state_mib": local * 4 * STATE_COPIES / MIB,
              "trunk_params": sum(v.numel() for k, v in raw.state_dict().items() if k.startswith("trunk.")),
              "rss_first_step_mib": seen["rss_first_step"], "peak_rss_mib": seen["peak_rss_train"],
              "peak_rss_with_checkpoint_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"rank{acc.process_index}.json").write_text(json.dumps(report))
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_one(mode: str, size: str, args, work: Path) -> dict:
    """Launch one run, read its ranks' reports, and reduce them to the run's figures."""
    name = f"scaling_{size}_{mode}"
    out = work / "reports" / name
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(work / "runs" / name, ignore_errors=True)
    entry = [str(Path(__file__).resolve()), "worker", "--config", args.config, "--worker-out", str(out),
             f"run_root={work / 'runs'}", f"name={name}", f"policy.dit.size={size}", f"train.steps={args.steps}",
             f"train.ckpt_every={args.steps}", "eval.after_train=false", *args.overrides]
    if mode == "single":
        cmd = [sys.executable, *entry]
    else:
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(ROOT / LAUNCH[mode]),
               "--main_process_port", str(_free_port()), *entry]
    env = {**os.environ, "WANDB_MODE": "offline", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{name} failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}")
    ranks = [json.loads(p.read_text()) for p in sorted(out.glob("rank*.json"), key=lambda p: p.stem)]
    expected = 1 if mode == "single" else 2
    if len(ranks) != expected or ranks[0]["num_processes"] != expected:
        raise RuntimeError(f"{name}: {len(ranks)} rank reports of {ranks[0]['num_processes']} processes, "
                           f"expected {expected}")
    ends = ranks[0]["step_ends"]
    steps = [b - a for a, b in zip(ends[args.warmup:], ends[args.warmup + 1:])]
    if not steps:
        raise ValueError(f"--steps {args.steps} leaves no timed step after --warmup {args.warmup}")
    step_s = statistics.median(steps)
    batch = args.batch_size
    return {"processes": expected, "distributed_type": ranks[0]["distributed_type"],
            "threads_per_process": ranks[0]["threads"], "samples_per_s": round(batch * expected / step_s, 2),
            "step_s_median": round(step_s, 5), "timed_steps": len(steps),
            "final_loss": ranks[0]["losses"][-1], "trunk_params": ranks[0]["trunk_params"],
            "ranks": [{"peak_rss_mib": round(r["peak_rss_mib"], 1), "rss_first_step_mib": round(r["rss_first_step_mib"], 1),
                       "peak_rss_with_checkpoint_mib": round(r["peak_rss_with_checkpoint_mib"], 1),
                       "model_state_mib": round(r["model_state_mib"], 3), "local_params": r["local_params"]}
                      for r in ranks]}


def main(argv: list[str]) -> int:
    if argv[:1] == ["worker"]:  # one rank of one run, started by run_one
        wp = argparse.ArgumentParser(prog="scaling.py worker")
        wp.add_argument("--config", required=True)
        wp.add_argument("--worker-out", type=Path, required=True)
        wp.add_argument("overrides", nargs="*")
        wargs = wp.parse_intermixed_args(argv[1:])
        return worker(wargs.config, wargs.worker_out, wargs.overrides)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs/debug.yaml"))
    parser.add_argument("--sizes", default="s,b", help="DiT presets (policy.dit.size), comma-separated")
    parser.add_argument("--modes", default=",".join(MODES), help=f"subset of {','.join(MODES)}")
    parser.add_argument("--steps", type=int, default=30, help="training steps per run")
    parser.add_argument("--warmup", type=int, default=5, help="first steps left out of the timing")
    parser.add_argument("--work-dir", default=None, help="run dirs and rank reports (default: a temp dir)")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("overrides", nargs="*", help="config overrides for every run, e.g. train.threads=1")
    args = parser.parse_intermixed_args(argv)
    from dit_policy.config import load_config
    from dit_policy.models.dit import DIT_PRESETS

    sizes, modes = args.sizes.split(","), args.modes.split(",")
    for size in sizes:
        if size not in DIT_PRESETS:
            parser.error(f"--sizes: unknown DiT preset '{size}', expected some of {sorted(DIT_PRESETS)}")
    for mode in modes:
        if mode not in MODES:
            parser.error(f"--modes: unknown mode '{mode}', expected some of {list(MODES)}")
    if args.warmup < 0 or args.steps < args.warmup + 2:
        parser.error(f"--steps {args.steps} must be at least --warmup {args.warmup} + 2 (one timed step)")
    args.batch_size = load_config(args.config, args.overrides).train.batch_size
    work = Path(args.work_dir) if args.work_dir else Path(tempfile.mkdtemp(prefix="dit_scaling_"))
    runs: dict = {}
    for size in sizes:
        runs[size] = {}
        for mode in modes:
            t0 = time.time()
            runs[size][mode] = run_one(mode, size, args, work)
            print(f"{size} {mode}: {runs[size][mode]['samples_per_s']} samples/s ({time.time() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
    result = {"benchmark": "scaling", "config": args.config, "sizes": sizes, "modes": modes, "steps": args.steps,
              "warmup": args.warmup, "batch_size_per_process": args.batch_size, "cpu_count": os.cpu_count(),
              "overrides": args.overrides, "runs": runs,
              "speedup_vs_single": {s: {m: round(r[m]["samples_per_s"] / r["single"]["samples_per_s"], 3)
                                        for m in modes if m != "single"} for s, r in runs.items()
                                    if "single" in r},
              "model_state_fsdp_over_ddp": {}, "peak_rss_fsdp_over_ddp": {}}
    for s, r in runs.items():
        if "ddp" in r and "fsdp" in r:
            for key, fig in (("model_state_fsdp_over_ddp", "model_state_mib"), ("peak_rss_fsdp_over_ddp",
                                                                                 "peak_rss_mib")):
                fsdp = max(rank[fig] for rank in r["fsdp"]["ranks"])
                ddp = max(rank[fig] for rank in r["ddp"]["ranks"])
                result[key][s] = round(fsdp / ddp, 3)
    if not args.work_dir:
        shutil.rmtree(work, ignore_errors=True)
    text = json.dumps(result, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
