"""Speed benchmark: training throughput, inference latency, data-stream throughput, parameter counts (JSON).

    python benchmarks/speed.py [--config configs/default.yaml] [--data DIR] [key=value ...]

Uses the config's dataset if present; otherwise generates a small MT10 set (10 episodes/task) in a temp dir.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from data_tools.shards import load_manifest  # noqa: E402
from dit_policy.config import load_config  # noqa: E402
from dit_policy.data.mixture import build_stream  # noqa: E402
from dit_policy.data.normalize import Normalizer  # noqa: E402
from dit_policy.data.stream import make_loader  # noqa: E402
from dit_policy.models.policy import Policy  # noqa: E402


def count(module: torch.nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def make_stream(cfg, root: Path, manifest: dict, normalizer: Normalizer, shuffle_buffer: int):
    """The training stream of the config: cameras decoded and augmented in the workers when it has any."""
    return build_stream([str(root)], [manifest], [1.0], "weights", {normalizer.embodiment: normalizer},
                        [normalizer.embodiment], cfg.policy.obs_horizon, cfg.policy.action_horizon,
                        cfg.train.batch_size, shuffle_buffer, seed=0, cameras=cfg.policy.vision.cameras,
                        augment=cfg.data.augment)


def stream_rate(cfg, root: Path, manifest: dict, normalizer: Normalizer, batches: int) -> float:
    stream = make_stream(cfg, root, manifest, normalizer, cfg.data.shuffle_buffer)
    it = iter(make_loader(stream, cfg.data.num_workers))
    for _ in range(3):  # shuffle-buffer fill and worker start-up are not throughput
        next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * cfg.train.batch_size / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    parser.add_argument("--data", default=None, help="dataset dir (default: the config's data.root)")
    parser.add_argument("--train-steps", type=int, default=30)
    parser.add_argument("--latency-calls", type=int, default=100)
    parser.add_argument("--gen-episodes", type=int, default=10,
                        help="episodes per task generated (with the config's cameras) when no dataset exists")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg = load_config(args.config, args.overrides)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    root = Path(args.data or cfg.data.root)
    if not (root / "manifest.json").is_file():
        from data_tools.metaworld_gen import generate_metaworld

        gen = cfg.data.generate
        root = Path(tempfile.mkdtemp()) / "mt10_small"
        generate_metaworld(root, suite="mt10", episodes_per_task=args.gen_episodes, workers=2, progress=False,
                           cameras=gen.cameras or None, image_size=gen.image_size, codec=gen.codec)
    manifest = load_manifest(root)
    emb = manifest["embodiment"]
    normalizer = Normalizer(emb["name"], manifest["stats"], cfg.data.state_norm, cfg.data.action_norm)

    data_sps = stream_rate(cfg, root, manifest, normalizer, batches=40)

    torch.manual_seed(0)
    policy = Policy(cfg.policy, emb, normalizer)
    if cfg.train.compile and hasattr(policy, "trunk"):
        policy.trunk.compile()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    it = iter(make_loader(make_stream(cfg, root, manifest, normalizer, 1000), cfg.data.num_workers))
    batch = next(it)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.train.mixed_precision == "bf16")
    times = []
    for i in range(args.train_steps + 5):
        batch = next(it)
        t0 = time.perf_counter()
        with autocast:
            loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 5:  # warm-up (and compilation) excluded
            times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)

    policy.eval()
    obs = {"state": torch.zeros(1, cfg.policy.obs_horizon, emb["state_dim"])}
    if cfg.policy.vision.cameras:
        obs["images"] = {c: batch["obs"]["images"][c][:1] for c in cfg.policy.vision.cameras}
    instr = [manifest["instructions"][manifest["tasks"][0]]["train"][0]]
    lat = []
    for i in range(args.latency_calls + 5):
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, instr)
        if i >= 5:
            lat.append((time.perf_counter() - t0) * 1000)
    result = {
        "benchmark": "speed",
        "policy": cfg.policy.type,
        "dit_size": cfg.policy.dit.size,
        "batch_size": cfg.train.batch_size,
        "action_horizon": cfg.policy.action_horizon,
        "threads": torch.get_num_threads(),
        "compile": cfg.train.compile,
        "mixed_precision": cfg.train.mixed_precision,
        "train_step_s_median": round(step_s, 4),
        "train_steps_per_s": round(1 / step_s, 2),
        "train_samples_per_s": round(cfg.train.batch_size / step_s, 1),
        "predict_latency_ms_b1_median": round(statistics.median(lat), 2),
        "predict_latency_ms_b1_p90": round(sorted(lat)[int(0.9 * len(lat))], 2),
        "num_inference_steps": cfg.policy.num_inference_steps,
        "data_stream_samples_per_s": round(data_sps, 1),
        "data_num_workers": cfg.data.num_workers,
        "cameras": cfg.policy.vision.cameras,
        "vision_model": cfg.policy.vision.model if cfg.policy.vision.cameras else None,
        "data_over_train_ratio": round(data_sps / (cfg.train.batch_size / step_s), 2),
        "params": {
            "total_trainable": count(policy),
            "trunk": count(getattr(policy, "trunk", None)),
            "mlp_head": count(getattr(policy, "head", None)),
            "adapters": count(policy.adapters),
            "language_projection": count(policy.lang_proj) + count(policy.lang_pool),
            "vision": count(policy.vision),
            "text_encoder_frozen": sum(p.numel() for p in policy.text.model.parameters()),
        },
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
