"""Speed benchmark: training throughput, inference latency, data-stream throughput, parameter counts, and the
achieved model FLOP/s against this machine's fp32 matmul peak (MFU). Prints JSON.

    python benchmarks/speed.py [--config configs/default.yaml] [--data DIR] [options] [key=value ...]

Uses the config's dataset if present; otherwise generates a small MT10 set (10 episodes/task) in a temp dir.

What is timed (medians over the timed calls, after warm-up calls):
    train step         forward + backward + AdamW step on a batch from the training stream (loading not timed).
                       --cached-features: the batch carries the frozen encoder's per-frame tokens in float16, as
                       a `dit-data embed` cache gives them (computed here from the batch's frames, untimed; with
                       --features DIR read from that cache by the stream instead), so the backbone never runs.
    chunk latency      predict_action_chunk at batch 1 with a fresh observation: the fast path (default) and the
                       plain path (fast=False), so the gain is measured on the same machine in the same run.
    rollout latency    (image policies) a chunk inside a rollout: the previous call's frame features are reused
                       (FrameFeatureCache), so only the newest of the To frames goes through the backbone.
    floor              one backbone forward of one frame: what a rollout chunk cannot go below.
FLOPs are counted once per measured thing with torch.utils.flop_counter (matmuls, convolutions, attention);
MFU = counted FLOPs / median time / the peak, the peak being the best of repeated n x n fp32 matmuls.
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
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from data_tools.shards import load_manifest  # noqa: E402
from dit_policy.config import load_config  # noqa: E402
from dit_policy.data.mixture import build_stream  # noqa: E402
from dit_policy.data.normalize import Normalizer  # noqa: E402
from dit_policy.data.stream import make_loader  # noqa: E402
from dit_policy.models.dit import dit_dims  # noqa: E402
from dit_policy.models.policy import Policy  # noqa: E402
from dit_policy.models.rollout import FrameFeatureCache  # noqa: E402


def count(module: torch.nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def matmul_peak_gflops(n: int, repeats: int) -> float:
    """Best fp32 GFLOP/s of an n x n @ n x n matmul (2 n^3 FLOPs) over `repeats` timed calls."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def flops_of(fn) -> int:
    """FLOPs torch's flop counter sees in one call of fn()."""
    counter = FlopCounterMode(display=False)
    with counter, torch.compiler.set_stance("force_eager"):  # compiled code counted as the ops it runs
        fn()
    return int(counter.get_total_flops())


def timed(fn, calls: int, warmup: int) -> list[float]:
    """Wall-clock ms of `calls` calls of fn() after `warmup` untimed ones."""
    out = []
    for i in range(calls + warmup):
        t0 = time.perf_counter()
        fn()
        if i >= warmup:
            out.append((time.perf_counter() - t0) * 1000)
    return out


def make_stream(cfg, root: Path, manifest: dict, normalizer: Normalizer, shuffle_buffer: int, features=None):
    """The training stream of the config: cameras decoded and augmented in the workers when it has any (or
    their cached features read, with `features`)."""
    return build_stream([str(root)], [manifest], [1.0], "weights", {normalizer.embodiment: normalizer},
                        [normalizer.embodiment], cfg.policy.obs_horizon, cfg.policy.action_horizon,
                        cfg.train.batch_size, shuffle_buffer, seed=0, cameras=cfg.policy.vision.cameras,
                        augment=cfg.data.augment, features=features)


def stream_rate(cfg, root: Path, manifest: dict, normalizer: Normalizer, batches: int, features=None) -> float:
    stream = make_stream(cfg, root, manifest, normalizer, cfg.data.shuffle_buffer, features)
    it = iter(make_loader(stream, cfg.data.num_workers))
    for _ in range(3):  # shuffle-buffer fill and worker start-up are not throughput
        next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * cfg.train.batch_size / (time.perf_counter() - t0)


@torch.no_grad()
def with_features(policy: Policy, batch: dict) -> dict:
    """The batch as a feature cache serves it: obs["features"] {cam: float16 (B, To, P, C)}, no images."""
    obs = dict(batch["obs"])
    images = obs.pop("images")
    obs.pop("image_mask", None)
    was = policy.vision.training
    policy.vision.eval()
    feats = {}
    for cam, x in images.items():
        b, to = x.shape[:2]
        f = policy.vision.frame_features({cam: x.flatten(0, 1)})[cam]  # (B*To, P, C)
        feats[cam] = f.unflatten(0, (b, to)).to(torch.float16)  # (B, To, P, C)
    policy.vision.train(was)
    obs["features"] = feats
    return {**batch, "obs": obs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    parser.add_argument("--data", default=None, help="dataset dir (default: the config's data.root)")
    parser.add_argument("--train-steps", type=int, default=30)
    parser.add_argument("--latency-calls", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=5, help="untimed calls before each timed series")
    parser.add_argument("--gen-episodes", type=int, default=10,
                        help="episodes per task generated (with the config's cameras) when no dataset exists")
    parser.add_argument("--cached-features", action="store_true",
                        help="train on the frozen encoder's cached per-frame tokens (needs policy.vision.freeze=all)")
    parser.add_argument("--features", default=None,
                        help="a `dit-data embed` cache dir: the stream reads it (implies --cached-features)")
    parser.add_argument("--no-rollout", action="store_true", help="skip the rollout latency and the floor")
    parser.add_argument("--no-plain", action="store_true", help="skip the plain-path latency (fast=False)")
    parser.add_argument("--matmul-size", type=int, default=2048, help="n of the n x n matmul peak probe")
    parser.add_argument("--matmul-repeats", type=int, default=10)
    parser.add_argument("--stream-batches", type=int, default=40)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_intermixed_args()  # flags and key=value overrides in any order
    cfg = load_config(args.config, args.overrides)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    cached = args.cached_features or args.features is not None
    has_vision = bool(cfg.policy.vision.cameras)
    if cached and not (has_vision and cfg.policy.vision.freeze == "all"):
        raise SystemExit("--cached-features needs cameras and a frozen encoder (policy.vision.freeze=all)")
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
    peak = matmul_peak_gflops(args.matmul_size, args.matmul_repeats)

    torch.manual_seed(0)
    policy = Policy(cfg.policy, emb, normalizer)
    store = None
    if args.features is not None:
        from dit_policy.data.features import FeatureStore, check_identity, encoder_identity

        store = FeatureStore(args.features)
        check_identity(store.identity, encoder_identity(policy.vision), args.features)
        store.check_dataset(manifest)
    data_sps = stream_rate(cfg, root, manifest, normalizer, args.stream_batches, store)
    if cfg.train.compile and hasattr(policy, "trunk"):
        policy.trunk.compile()
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    it = iter(make_loader(make_stream(cfg, root, manifest, normalizer, 1000, store), cfg.data.num_workers))
    image_batch = None
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.train.mixed_precision == "bf16")

    featured: list[dict] = []

    def next_batch() -> dict:
        nonlocal image_batch
        if featured:  # see below
            return featured[0]
        batch = next(it)
        if "images" in batch["obs"]:
            image_batch = batch
        if cached and store is None:
            # the frozen encoder's tokens of one batch (a large encoder takes seconds a batch), reused for every
            # step: a step's time does not depend on the values, and the stream's rate is measured on its own
            featured.append(with_features(policy, batch))
            return featured[0]
        return batch

    def step(batch: dict) -> None:
        with autocast:
            loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    policy.train()
    times = []
    for i in range(args.train_steps + args.warmup):
        batch = next_batch()
        t0 = time.perf_counter()
        step(batch)
        if i >= args.warmup:  # warm-up (and compilation) excluded
            times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    train_flops = flops_of(lambda: step(batch))

    policy.eval()
    obs = {"state": torch.zeros(1, cfg.policy.obs_horizon, emb["state_dim"])}
    if has_vision:
        if image_batch is None:  # the stream served cached features only: one batch of frames for inference
            image_batch = next(iter(make_loader(make_stream(cfg, root, manifest, normalizer, 1), 0)))
        obs["images"] = {c: image_batch["obs"]["images"][c][:1] for c in cfg.policy.vision.cameras}
    instr = [manifest["instructions"][manifest["tasks"][0]]["train"][0]]
    t0 = time.perf_counter()
    policy.predict_action_chunk(obs, instr)  # the first call compiles what policy.compile_inference /
    first_call_s = time.perf_counter() - t0  # policy.vision.compile ask for
    lat = timed(lambda: policy.predict_action_chunk(obs, instr), args.latency_calls, args.warmup)
    infer_flops = flops_of(lambda: policy.predict_action_chunk(obs, instr))
    lat_ms = statistics.median(lat)
    result = {
        "benchmark": "speed",
        "policy": cfg.policy.type,
        "dit_size": cfg.policy.dit.size,
        "dit_dims": dit_dims(cfg.policy.dit.size, cfg.policy.dit.width, cfg.policy.dit.depth, cfg.policy.dit.heads),
        "batch_size": cfg.train.batch_size,
        "obs_horizon": cfg.policy.obs_horizon,
        "action_horizon": cfg.policy.action_horizon,
        "threads": torch.get_num_threads(),
        "compile": cfg.train.compile,
        "compile_inference": cfg.policy.compile_inference,
        "vision_compile": cfg.policy.vision.compile if has_vision else None,
        "predict_first_call_s": round(first_call_s, 2),
        "mixed_precision": cfg.train.mixed_precision,
        "matmul_peak_gflops": round(peak, 1),
        "cached_features": cached,
        "features_dir": args.features,
        "train_step_s_median": round(step_s, 4),
        "train_steps_per_s": round(1 / step_s, 2),
        "train_samples_per_s": round(cfg.train.batch_size / step_s, 1),
        "train_gflop_per_step": round(train_flops / 1e9, 3),
        "train_achieved_gflops": round(train_flops / step_s / 1e9, 1),
        "train_mfu": round(train_flops / step_s / 1e9 / peak, 4),
        "predict_latency_ms_b1_median": round(lat_ms, 2),
        "predict_latency_ms_b1_p90": round(sorted(lat)[int(0.9 * len(lat))], 2),
        "predict_gflop_per_chunk": round(infer_flops / 1e9, 4),
        "predict_achieved_gflops": round(infer_flops / lat_ms * 1e3 / 1e9, 2),
        "predict_mfu": round(infer_flops / lat_ms * 1e3 / 1e9 / peak, 4),
        "num_inference_steps": cfg.policy.num_inference_steps,
        "data_stream_samples_per_s": round(data_sps, 1),
        "data_num_workers": cfg.data.num_workers,
        "cameras": cfg.policy.vision.cameras,
        "vision_model": cfg.policy.vision.model if has_vision else None,
        "vision_freeze": cfg.policy.vision.freeze if has_vision else None,
        "data_over_train_ratio": round(data_sps / (cfg.train.batch_size / step_s), 2),
    }
    if not args.no_plain and cfg.policy.type == "dit":
        plain = timed(lambda: policy.predict_action_chunk(obs, instr, fast=False), args.latency_calls, args.warmup)
        result["predict_latency_plain_ms_b1_median"] = round(statistics.median(plain), 2)
        result["fast_over_plain_speedup"] = round(statistics.median(plain) / lat_ms, 2)
    if has_vision and not args.no_rollout:
        result |= rollout_latency(policy, obs, instr, args.latency_calls, args.warmup, peak)
    if has_vision:
        p, c = policy.vision.num_patches, policy.vision.feature_dim
        result["feature_bytes_per_frame_fp16"] = len(policy.vision.cameras) * p * c * 2
        if cached and cfg.data.augment:
            from dit_policy.data.images import Augmenter

            result["augmentation_bypasses_cache_in_training"] = bool(
                Augmenter(cfg.data.augment, list(policy.vision.cameras)).configs)
    result["params"] = {
        "total_trainable": count(policy),
        "trunk": count(getattr(policy, "trunk", None)),
        "mlp_head": count(getattr(policy, "head", None)),
        "adapters": count(policy.adapters),
        "language_projection": count(policy.lang_proj) + count(policy.lang_pool),
        "vision": count(policy.vision),
        "text_encoder_frozen": sum(p.numel() for p in policy.text.model.parameters()),
    }
    print(json.dumps(result, indent=1))


def rollout_latency(policy: Policy, obs: dict, instr: list[str], calls: int, warmup: int, peak: float) -> dict:
    """Chunk latency inside a rollout (the previous frame's features reused) and the floor (one backbone
    forward of one frame), at batch 1."""
    to = policy.obs_horizon
    cache = FrameFeatureCache()
    clock = {"t": 0}

    def rollout_call() -> None:
        # a new frame arrives each call (a new key), the To-1 older ones were encoded by earlier calls (the
        # cache goes by keys, not pixels, so reusing the batch's pixels changes nothing of the work done)
        t = clock["t"]
        keys = [[(0, max(0, t - to + 1 + j)) for j in range(to)]]
        policy.predict_action_chunk({"state": obs["state"], "images": obs["images"]}, instr, frame_keys=keys,
                                    feature_cache=cache)
        clock["t"] += 1

    with torch.inference_mode():
        for _ in range(to):  # the history is full before timing
            rollout_call()
        before = cache.encoded
        lat = timed(rollout_call, calls, warmup)
        per_call = (cache.encoded - before) / (calls + warmup)
        flops = flops_of(rollout_call)
        one = {c: x[0, :1] for c, x in obs["images"].items()}  # (1, 3, h, w) per camera
        floor = timed(lambda: policy.vision.frame_features(one), calls, warmup)
        floor_flops = flops_of(lambda: policy.vision.frame_features(one))
    ms, floor_ms = statistics.median(lat), statistics.median(floor)
    return {
        "rollout_latency_ms_b1_median": round(ms, 2),
        "rollout_latency_ms_b1_p90": round(sorted(lat)[int(0.9 * len(lat))], 2),
        "rollout_frames_encoded_per_call": round(per_call, 3),
        "rollout_gflop_per_chunk": round(flops / 1e9, 4),
        "rollout_mfu": round(flops / ms * 1e3 / 1e9 / peak, 4),
        "floor_one_frame_backbone_ms": round(floor_ms, 2),
        "floor_gflop": round(floor_flops / 1e9, 4),
        "floor_mfu": round(floor_flops / floor_ms * 1e3 / 1e9 / peak, 4),
    }


if __name__ == "__main__":
    main()
