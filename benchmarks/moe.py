"""MoE benchmark (policy.dit.moe): inference latency and learning against the dense DiT; prints JSON.

    python benchmarks/moe.py latency                       # batch-1 chunk latency: dense, MoE uncached, cached
    python benchmarks/moe.py learning                      # MT10: dense vs MoE, equal steps and active params
    python benchmarks/moe.py all --out moe.json            # both
    python benchmarks/moe.py learning policy.dit.moe.router=token train.steps=1000

Extra arguments are config overrides on top of --config (configs/default.yaml), applied to every variant: the
MoE variant is DEFAULT_MOE (4 experts, top-2, every 2nd block, noise routing) then the overrides (which win,
e.g. policy.dit.moe.router=token); the dense variant is the same config with policy.dit.moe.experts=0. The expert
width defaults to the dense FFN's hidden width / (top_k + shared_expert), so the active parameters per token
are equal (reported). Latency: the median of --calls predict_action_chunk calls on one observation after
--warmup calls, with the config's DiT and sampler; "uncached" runs the noise router's generic per-token
dispatch, "cached" routes once per denoising step and runs the chosen experts densely. Learning: one
`train()` per variant (run dirs runs/bench_moe_<variant>[_<tag>], replaced), evaluated as the config says,
plus the expert usage of the last logging window (load per expert per MoE layer, dead experts).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dit_policy.config import load_config  # noqa: E402
from dit_policy.data.normalize import Normalizer  # noqa: E402
from dit_policy.models.moe import MoEFFN  # noqa: E402
from dit_policy.models.policy import Policy  # noqa: E402
from dit_policy.training.loop import train  # noqa: E402

DEFAULT_MOE = ["policy.dit.moe.experts=4", "policy.dit.moe.top_k=2", "policy.dit.moe.every=2",
               "policy.dit.moe.router=noise"]


def variants(args) -> dict[str, list[str]]:
    """Variant name -> its overrides."""
    return {"dense": [*args.overrides, "policy.dit.moe.experts=0"], "moe": [*DEFAULT_MOE, *args.overrides]}


def param_counts(policy: Policy) -> dict:
    """Trunk parameters: total, and active per token (routed experts a token does not use left out)."""
    total = sum(p.numel() for p in policy.trunk.parameters())
    idle = 0
    for block in policy.trunk.blocks:
        if isinstance(block.mlp, MoEFFN):
            per_expert = sum(p.numel() for p in block.mlp.experts[0].parameters())
            idle += (block.mlp.num_experts - block.mlp.top_k) * per_expert
    return {"trunk_total": total, "trunk_active_per_token": total - idle}


def synthetic_policy(cfg) -> Policy:
    """The config's policy for a MetaWorld-sized robot (39-D state, 4-D action) with unit stats (latency only)."""
    def stats(n: int) -> dict:
        return {"mean": [0.0] * n, "std": [1.0] * n, "min": [-1.0] * n, "max": [1.0] * n, "q01": [-1.0] * n,
                "q99": [1.0] * n}

    emb = {"name": "sawyer", "state_dim": 39, "action_dim": 4}
    norm = Normalizer("sawyer", {"state": stats(39), "action": stats(4)}, cfg.data.state_norm, cfg.data.action_norm)
    torch.manual_seed(0)
    policy = Policy(cfg.policy, emb, norm).eval()
    with torch.no_grad():  # off the AdaLN-Zero init, so every branch (and the routing) does real work
        g = torch.Generator().manual_seed(1)
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.02)
    return policy


def chunk_latency_ms(policy: Policy, calls: int, warmup: int) -> float:
    obs = {"state": torch.zeros(1, policy.obs_horizon, policy.state_dim)}
    times = []
    for i in range(warmup + calls):
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, ["reach the goal"], generator=torch.Generator().manual_seed(i))
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return round(statistics.median(times), 3)


def latency(args) -> dict:
    out = {}
    for name, overrides in variants(args).items():
        cfg = load_config(args.config, ["logger=none", *overrides])
        policy = synthetic_policy(cfg)
        moe = cfg.policy.dit.moe
        entry = {"params": param_counts(policy), "num_inference_steps": cfg.policy.num_inference_steps}
        if name == "dense":
            entry["ms"] = chunk_latency_ms(policy, args.calls, args.warmup)
            out["dense"] = entry
            continue
        entry["moe"] = {k: getattr(moe, k) for k in ("experts", "top_k", "every", "router", "router_cond",
                                                       "shared_expert")}
        if moe.router == "noise":
            for cached in (False, True):
                policy.cfg.dit.moe.cache = cached
                entry["ms_cached" if cached else "ms_uncached"] = chunk_latency_ms(policy, args.calls, args.warmup)
            entry["cache_speedup"] = round(entry["ms_uncached"] / entry["ms_cached"], 3)
        else:
            entry["ms"] = chunk_latency_ms(policy, args.calls, args.warmup)
        out["moe"] = entry
    out["threads"] = torch.get_num_threads()
    return out


def learning(args) -> dict:
    out = {}
    for name, overrides in variants(args).items():
        cfg = load_config(args.config, ["logger=none", *overrides])
        if not any(o.startswith("name=") for o in overrides):
            cfg.name = f"bench_moe_{name}" + (f"_{args.tag}" if args.tag else "")
        shutil.rmtree(cfg.run_dir, ignore_errors=True)
        t0 = time.time()
        summary = train(cfg)
        report = summary.get("report", {})
        policy = Policy.from_pretrained(Path(summary["run_dir"]) / "checkpoints" / "last")
        entry = {"steps": cfg.train.steps, "batch_size": cfg.train.batch_size, "params": param_counts(policy),
                 "final_loss": summary["final_loss"], "wall_s": {**summary["wall_s"], "total": round(time.time() - t0, 1)},
                 "mean_success": report.get("mean_success"), "ci95": report.get("ci95"),
                 "per_task": report.get("per_task"), "run_dir": summary["run_dir"]}
        if "moe" in summary:
            usage = summary["moe"]
            entry["expert_usage"] = {"window_steps": usage["window_steps"], "aux_loss": usage["aux_loss"],
                                     "z_loss": usage["z_loss"],
                                     "per_layer": {b: {"load": f["load"], "dead": f["dead"],
                                                       "entropy": round(f["entropy"], 4)}
                                                   for b, f in usage["blocks"].items()},
                                     "dead_total": sum(f["dead"] for f in usage["blocks"].values())}
        out[name] = entry
    ms = [out[v]["mean_success"] for v in ("dense", "moe")]
    if all(m is not None for m in ms):
        out["moe_minus_dense"] = round(float(np.subtract(ms[1], ms[0])), 4)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["latency", "learning", "all"])
    parser.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    parser.add_argument("--calls", type=int, default=50, help="timed predict_action_chunk calls per variant")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--tag", default="", help="suffix of the learning runs' names")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_intermixed_args()
    result = {"benchmark": "moe", "config": args.config, "overrides": args.overrides,
              "moe_overrides": variants(args)["moe"]}
    if args.what in ("latency", "all"):
        result["latency_batch1"] = latency(args)
    if args.what in ("learning", "all"):
        result["learning"] = learning(args)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
