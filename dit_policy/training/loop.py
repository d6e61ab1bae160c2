"""The one training loop, as small functions, on Accelerate (DDP/FSDP, mixed precision, accumulation).

train(cfg), in named steps: check_eval → make_accelerator → prepare_run_dir (resolved config.yaml before
step 0) → ensure_datasets (generated if the config says so) → build_policy → prepare_training (AdamW,
warmup + cosine, EMA) → restore (resume) → open_batches (stream, loader, rephraser) → run_steps (train_step
= update_policy per micro-batch; logs; save_step = atomic checkpoints) → evaluate_run (the final EMA weights).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import random
import shutil
import time
from pathlib import Path

import torch
from accelerate import Accelerator
from accelerate.utils import DistributedDataParallelKwargs, set_seed
from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict
from torch.optim.lr_scheduler import LambdaLR
from tqdm.auto import tqdm

from dit_policy.config import Config, ConfigError, to_yaml
from dit_policy.data.mixture import build_stream, embodiments_and_normalizers, served_cameras
from dit_policy.data.remote import is_remote
from dit_policy.data.shard_format import load_manifest
from dit_policy.data.stream import make_loader
from dit_policy.errors import one_line
from dit_policy.eval.suite import EvalOptions
from dit_policy.models.moe import accumulate_moe, moe_logs, reduce_moe
from dit_policy.models.policy import Policy
from dit_policy.training import faults
from dit_policy.training.checkpoint import (
    TrainState,
    is_sharded,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    point_last,
    save_checkpoint,
)
from dit_policy.training.errors import TrainingError
from dit_policy.training.sharding import ShardedEMA, enable_cpu_fsdp, full_state_dict
from dit_policy.training.workers import guard, kill_first_worker

log = logging.getLogger(__name__)


def lr_lambda(warmup: int, total: int, min_ratio: float):
    """Linear warm-up to 1, then cosine to `min_ratio` exactly at `total` steps (anneals within the budget)."""

    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


def ensure_datasets(cfg: Config, accelerator: Accelerator) -> tuple[list[str], list[dict], list[float]]:
    """Roots, manifests and weights of the training data: `data.sources`, else `data.root`. `data.root` is
    generated first (MetaWorld demos, or OGBench scene play data) when absent and `data.generate.enabled`,
    also when it is one of the sources (e.g. a new robot's data co-trained with an old robot's)."""
    remote = is_remote(cfg.data.root)  # a URL root is read, never generated
    root = cfg.data.root if remote else Path(cfg.data.root)
    gen = cfg.data.generate
    in_use = not cfg.data.sources or any(s.path == cfg.data.root or Path(s.path) == root for s in cfg.data.sources)

    def generate() -> None:
        if remote or not in_use or (root / "manifest.json").is_file() or not gen.enabled:
            return
        t0 = time.time()
        from dit_policy.data.generators import GENERATORS

        GENERATORS.get(gen.source).from_config(root, gen)
        print(f"Generated {root} in {time.time() - t0:.1f} s", flush=True)

    main_first(accelerator, generate)
    if cfg.data.sources:
        roots = [s.path for s in cfg.data.sources]
        weights = [s.weight for s in cfg.data.sources]
    else:
        roots, weights = [str(root)], [1.0]
    return roots, [load_manifest(r) for r in roots], weights


def prepare_run_dir(cfg: Config, accelerator: Accelerator) -> Path:
    """Create the run dir and write the resolved config before step 0; never clobbers saved checkpoints."""
    run_dir = cfg.run_dir

    def prepare() -> None:
        old = [p.name for p in (run_dir / "checkpoints").glob("step_*")
               if p.is_dir() and not (p / "manifest.json").is_file()]
        if old and not list_checkpoints(run_dir):
            raise TrainingError(f"run dir {run_dir} holds checkpoints without manifest.json ({sorted(old)[:3]}): "
                                "an older format this version cannot resume; name=<new name> starts a fresh run")
        if list_checkpoints(run_dir) and not cfg.resume:
            raise TrainingError(f"run dir {run_dir} already holds checkpoints; pass resume=true to continue it "
                                f"or name=<new name> to start a fresh run")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(to_yaml(cfg))

    main_first(accelerator, prepare)
    return run_dir


def main_first(accelerator: Accelerator, work) -> None:
    """`work()` on the main process only, then every rank meets (where a barrier stood): a failure of the
    main process reaches the other ranks as one TrainingError instead of leaving them waiting for a process
    that is gone, and the main process raises its own error."""
    error = None
    if accelerator.is_main_process:
        try:
            work()
        except Exception as err:  # noqa: BLE001 - re-raised below, after the others were told
            error = err
    if accelerator.num_processes > 1:
        from accelerate.utils import broadcast_object_list

        said = broadcast_object_list([one_line(error) if error is not None else None], from_process=0)[0]
        if said is not None and error is None:
            raise TrainingError(f"the main process failed: {said}")
    if error is not None:
        raise error


def eval_dir(cfg: Config) -> Path:
    """Where the training job's evaluation writes: `eval.out_dir`, else the run's own eval/ folder."""
    return Path(cfg.eval.out_dir) if cfg.eval.out_dir is not None else cfg.run_dir / "eval"


def check_eval(cfg: Config) -> None:
    """Refuse an unknown `eval.suite` or `eval.tasks` before training, not after the last step."""
    if not cfg.eval.after_train:
        return
    from dit_policy.eval.suites import get_suite

    try:
        suite = get_suite(cfg.eval.suite)
    except ValueError as err:
        raise ConfigError(f"config key 'eval.suite': {err}") from None
    try:
        suite.resolve_tasks(cfg.eval.tasks)
    except ValueError as err:
        raise ConfigError(f"config key 'eval.tasks': {err}") from None
    options = dataclasses.replace(cfg.eval, out_dir=str(eval_dir(cfg)))
    try:
        suite.check_options(options)
    except ValueError as err:
        raise ConfigError(f"config key 'eval': {err}") from None


def update_policy(policy, batch: dict, optimizer, scheduler, accelerator: Accelerator, grad_clip: float) -> dict:
    """One micro-batch: forward under autocast, backward, and (on sync steps) clip + optimizer/lr step."""
    with accelerator.accumulate(policy):
        with accelerator.autocast():
            loss, metrics = policy(batch)
        if not torch.isfinite(loss):
            raise TrainingError(f"non-finite loss ({loss.item()})")
        accelerator.backward(loss)
        if accelerator.sync_gradients and grad_clip > 0:
            metrics["grad_norm"] = accelerator.clip_grad_norm_(policy.parameters(), grad_clip)
        optimizer.step()  # a no-op on accumulation micro-steps (accelerate)
        if accelerator.sync_gradients:
            scheduler.step()
        optimizer.zero_grad(set_to_none=True)
    return metrics


def step_loss_norm(raw: Policy, micro: list[dict], accelerator: Accelerator) -> torch.Tensor:
    """The `loss_norm` that makes one optimizer step over k micro-batches on P ranks the gradient of one big
    batch: the step's valid action entries summed over micro-batches and ranks (one all-reduce), divided by
    k * P, since accelerate divides each micro-batch's loss by k and DDP/FSDP average the ranks."""
    local = torch.stack([raw.action_count(b) for b in micro]).sum()
    total = accelerator.reduce(local.to(accelerator.device), reduction="sum") if accelerator.num_processes > 1 \
        else local
    return total.clamp(min=1.0) / (len(micro) * accelerator.num_processes)


def to_device(batch: dict, device: torch.device) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = to_device(v, device)
        elif torch.is_tensor(v):
            out[k] = v.to(device, non_blocking=True)
        else:
            out[k] = v
    return out


def make_accelerator(cfg: Config) -> Accelerator:
    log_with = "wandb" if cfg.logger == "wandb" else None
    # Launched as several processes on a machine without GPUs: accelerate would otherwise give each process
    # a private single-process state (silently NOT data-parallel); cpu=True makes it a real gloo DDP group.
    cpu = not torch.cuda.is_available() and int(os.environ.get("WORLD_SIZE", "1")) > 1
    # A mixture's batch may hold no sample of some robot (or camera): that adapter (or backbone) then gets no
    # gradient on this rank, which DDP must be told to expect. One dataset is one robot: nothing goes unused.
    handlers = [DistributedDataParallelKwargs(find_unused_parameters=True)] if len(cfg.data.sources) > 1 else []
    accelerator = Accelerator(gradient_accumulation_steps=cfg.train.grad_accum, cpu=cpu,
                              mixed_precision=cfg.train.mixed_precision, log_with=log_with, kwargs_handlers=handlers)
    if cpu and os.environ.get("ACCELERATE_USE_FSDP", "false").lower() == "true":
        enable_cpu_fsdp(accelerator)
    accelerator.print(f"mixed precision: {accelerator.mixed_precision} ({precision_source(cfg)})")
    return accelerator


def precision_source(cfg: Config) -> str:
    """Who chose the precision: the config (it beats the launcher), the launcher, or nobody (fp32)."""
    if cfg.train.mixed_precision is not None:
        return "set by train.mixed_precision"
    launched = os.environ.get("ACCELERATE_MIXED_PRECISION")  # what accelerate launch exports from its config
    return f"set by the launcher: mixed_precision={launched}" if launched else "nothing set it: fp32"


def set_threads(threads: int, accelerator: Accelerator) -> None:
    """Intra-op threads per process. 0 = the machine's cores split over the local processes on CPU (accelerate
    launch exports OMP_NUM_THREADS=1, which would halve a 2-core machine's speed); on GPU, torch's default."""
    if threads <= 0 and accelerator.device.type == "cpu":
        threads = max(1, (os.cpu_count() or 1) // accelerator.num_processes)  # local processes on 1 node
    if threads > 0:
        torch.set_num_threads(threads)


def init_logger(cfg: Config, accelerator: Accelerator, run_dir: Path) -> None:
    if cfg.logger != "wandb":
        return
    os.environ.setdefault("WANDB_MODE", "offline")
    os.environ.setdefault("WANDB_SILENT", "true")
    accelerator.init_trackers("dit-policy", config=json.loads(json.dumps(_plain(cfg))),
                              init_kwargs={"wandb": {"name": cfg.name, "dir": str(run_dir.resolve())}})


def _plain(cfg: Config) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.structured(cfg))


def train(cfg: Config) -> dict:
    """Run one experiment end to end; returns a summary dict (steps, wall time, final loss, report)."""
    t_start = time.time()
    check_eval(cfg)
    accelerator = make_accelerator(cfg)
    set_threads(cfg.train.threads, accelerator)
    run_dir = prepare_run_dir(cfg, accelerator)
    roots, manifests, weights = ensure_datasets(cfg, accelerator)
    t_data = time.time()
    set_seed(cfg.train.seed)  # identical init on every rank
    resume_ckpt = latest_checkpoint(run_dir) if cfg.resume else None
    policy = build_policy(cfg, manifests, run_dir, resume_ckpt, accelerator)
    state = prepare_training(cfg, policy, accelerator)
    start_step, resumed = restore(cfg, accelerator, run_dir, resume_ckpt, state)
    raw = accelerator.unwrap_model(state.model)
    batches, position, rephrase = open_batches(cfg, accelerator, raw, roots, manifests, weights, resumed)
    init_logger(cfg, accelerator, run_dir)
    end_step = cfg.train.steps if cfg.train.stop_at is None else min(cfg.train.steps, cfg.train.stop_at)
    t_loop = time.time()
    metrics, moe_window = run_steps(cfg, accelerator, state, batches, position, rephrase, run_dir, start_step,
                                    end_step)
    t_train = time.time()
    summary = {"run_dir": str(run_dir), "steps": cfg.train.steps, "start_step": start_step, "end_step": end_step,
               "num_processes": accelerator.num_processes, "mixed_precision": accelerator.mixed_precision,
               "num_machines": int(os.environ.get("GROUP_WORLD_SIZE", "1")),  # torchrun's node count
               "final_loss": float(metrics["loss"]) if metrics else None,
               "wall_s": {"data": round(t_data - t_start, 1), "train": round(t_train - t_loop, 1)}}
    if moe_window is not None:  # the last logging window's expert usage, all ranks
        summary["moe"] = moe_window
    accelerator.end_training()
    if cfg.eval.after_train and accelerator.is_main_process and end_step == cfg.train.steps:
        summary["report"] = evaluate_run(cfg, run_dir)
        summary["wall_s"]["eval"] = round(time.time() - t_train, 1)
    if accelerator.is_main_process:
        (run_dir / "summary.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "report"},
                                                         indent=1))
    return summary


def build_policy(cfg: Config, manifests: list[dict], run_dir: Path, resume_ckpt: Path | None,
                 accelerator: Accelerator) -> Policy:
    """The policy the run trains: fresh, or (init_from) a pretrained trunk and old robots with new robots'
    adapters and cfg.finetune.mode applied; `policy.trunk.compile()` with train.compile."""
    specs, normalizers = embodiments_and_normalizers(manifests, cfg.data.state_norm, cfg.data.action_norm)
    cameras = served_cameras(manifests, cfg.policy.vision.cameras)  # robot -> its subset of the policy's cameras
    if cfg.init_from:  # the checkpoint's robots keep their stats (policy.normalizers)
        from dit_policy.models.finetune import build_finetune_policy

        policy = build_finetune_policy(cfg, specs, normalizers, run_dir, resume_ckpt, accelerator.is_main_process,
                                       embodiment_cameras=cameras)
    else:
        policy = Policy(cfg.policy, specs, normalizers, embodiment_cameras=cameras)
    if cfg.train.compile and hasattr(policy, "trunk"):
        policy.trunk.compile()
    return policy


EMBEDDING_NAMES = ("pos", "pos_emb", "cam_emb", "time_emb")  # learned position / camera / time embeddings


def decayed(name: str, param: torch.Tensor) -> bool:
    """Whether train.weight_decay_on=weights decays this parameter: the weight matrices, not norm scales, biases
    (1-D) or learned embeddings (`EMBEDDING_NAMES`, e.g. trunk.pos)."""
    return param.ndim >= 2 and name.rsplit(".", 1)[-1] not in EMBEDDING_NAMES


def decay_groups(policy: torch.nn.Module, groups: list[dict]) -> list[dict]:
    """Each AdamW group split in two: its `decayed` parameters, and the rest with weight_decay 0."""
    kept = {id(p) for n, p in policy.named_parameters() if decayed(n, p)}
    out = []
    for group in groups:
        matrices = [p for p in group["params"] if id(p) in kept]
        rest = [p for p in group["params"] if id(p) not in kept]
        out += [{**group, "params": matrices}] if matrices else []
        out += [{**group, "params": rest, "weight_decay": 0.0}] if rest else []
    return out


def prepare_training(cfg: Config, policy: Policy, accelerator: Accelerator) -> TrainState:
    """AdamW (two lr groups for a fine-tune: finetune.pretrained_lr_scale; each split by `decay_groups` under
    train.weight_decay_on=weights), the warmup + cosine schedule, the accelerate-prepared model and optimizer,
    and the EMA of the raw weights."""
    if cfg.init_from:  # loaded tensors may train slower than fresh ones
        from dit_policy.models.finetune import param_groups

        params = param_groups(policy, cfg.train.lr, cfg.finetune.pretrained_lr_scale)
    else:
        params = [{"params": [p for p in policy.parameters() if p.requires_grad]}]
    if cfg.train.weight_decay_on == "weights":
        params = decay_groups(policy, params)
    optimizer = torch.optim.AdamW(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                                  betas=(0.9, 0.95))
    scheduler = LambdaLR(optimizer, lr_lambda(cfg.train.warmup_steps, cfg.train.steps, cfg.train.min_lr_ratio))
    model, optimizer = accelerator.prepare(policy, optimizer)
    ema = None
    if cfg.train.ema_decay > 0:
        ema = ShardedEMA(accelerator.unwrap_model(model).parameters(), decay=cfg.train.ema_decay,
                         use_ema_warmup=True, power=2 / 3)
        ema.to(accelerator.device)
    return TrainState(model, optimizer, scheduler, ema)


def restore(cfg: Config, accelerator: Accelerator, run_dir: Path, resume_ckpt: Path | None,
            state: TrainState) -> tuple[int, dict | None]:
    """(start step, the resumed checkpoint's record or None): `state` loaded from `resume_ckpt` when resuming,
    and the ranks' noise generators seeded (restored with the checkpoint when the world size matches)."""
    start_step, resumed = 0, None
    if cfg.resume:
        if resume_ckpt is not None:
            resumed = load_checkpoint(accelerator, resume_ckpt, state)
            start_step = resumed["step"]
            if accelerator.is_main_process:  # a kill between the rename and `last` left it one behind
                point_last(resume_ckpt)
            accelerator.print(f"Resumed from {resume_ckpt} at step {start_step}")
        else:
            accelerator.print(f"resume=true but {run_dir} has no intact checkpoint yet: starting from step 0")
    if resumed is None:  # per-rank noise streams; a resumed run continues the restored RNG state instead
        set_seed(cfg.train.seed, device_specific=True)
    elif not resumed["rng_restored"]:  # another world size: no saved generator belongs to this rank
        set_seed(cfg.train.seed + start_step, device_specific=True)
        accelerator.print(f"world size {resumed.get('world_size')} -> {accelerator.num_processes}: the ranks' "
                          f"noise generators are re-seeded (seed + step {start_step})")
    return start_step, resumed


def open_batches(cfg: Config, accelerator: Accelerator, raw: Policy, roots: list, manifests: list[dict],
                 weights: list[float], resumed: dict | None):
    """(batch iterator, batches to skip to the resumed position, the instruction rephraser or None): the
    sharded window stream of every dataset (cached frozen-encoder tokens with data.features) behind the
    DataLoader's workers."""
    from dit_policy.data.features import open_features

    features = open_features(cfg, raw, roots, manifests)
    stream = build_stream(roots, manifests, weights, cfg.data.balance, raw.normalizers, list(raw.embodiment_names),
                          cfg.policy.obs_horizon, cfg.policy.action_horizon, cfg.train.batch_size,
                          cfg.data.shuffle_buffer, seed=cfg.train.seed, cameras=cfg.policy.vision.cameras,
                          augment=cfg.data.augment, features=features, order=cfg.data.order,
                          max_corrupt_fraction=cfg.data.max_corrupt_fraction, cache_dir=cfg.data.cache_dir,
                          start_weight=cfg.data.segment_start_weight)
    rephrase = make_rephraser(cfg, accelerator.print)
    position = resume_position(resumed, stream, accelerator.num_processes, cfg.train.grad_accum, accelerator.print)
    return iter(make_loader(stream, cfg.data.num_workers, seed=cfg.train.seed)), position, rephrase


def run_steps(cfg: Config, accelerator: Accelerator, state: TrainState, batches, position: int, rephrase,
              run_dir: Path, start_step: int, end_step: int) -> tuple[dict, dict | None]:
    """Optimizer steps start_step .. end_step - 1, each: train_step, EMA, log (every train.log_every) and
    checkpoint (every train.ckpt_every, and at the end). Returns (the last step's metrics, the last logging
    window's MoE usage or None)."""
    raw = accelerator.unwrap_model(state.model)
    samples_per_step = cfg.train.batch_size * cfg.train.grad_accum * accelerator.num_processes
    # updated by hand, not iterated: a generator's finalizer runs while an error unwinds the loop, and
    # torch's SIGCHLD handler firing inside it would print a traceback no one can catch (workers.py)
    bar = tqdm(initial=start_step, total=cfg.train.steps,
               disable=not accelerator.is_main_process, desc="train", dynamic_ncols=True)
    moe_acc, moe_window, moe_last = {}, None, start_step  # MoE usage since the last log; last window's figures
    state.model.train()
    rank = accelerator.process_index
    step = start_step
    with bar, guard(batches, lambda: step, keep=(TrainingError,)):  # a dead worker: one line, wherever it shows
        for _ in range(position):  # the per-part stream replays its batches up to the saved step
            next(batches)
        last_log, metrics = time.time(), {}
        for step in range(start_step, end_step):
            metrics, batch = train_step(cfg, accelerator, state, batches, rephrase, step, moe_acc)
            if state.ema is not None:
                state.ema.step(raw.parameters())
            done = step + 1
            faults.point(f"step_{done}", rank)
            if done % cfg.train.log_every == 0 or done == cfg.train.steps:
                now = time.time()
                sps = samples_per_step * cfg.train.log_every / max(now - last_log, 1e-9)
                last_log = now
                logs = {"train/loss": float(metrics["loss"]), "train/lr": state.scheduler.get_last_lr()[0],
                        "train/samples_per_s": sps, "data/corrupt_samples": int(batch["corrupt"])}
                if "grad_norm" in metrics:
                    logs["train/grad_norm"] = float(metrics["grad_norm"])
                if moe_acc:  # all ranks reach this together (same steps), as reduce_moe's all-reduce needs
                    moe_window = reduce_moe(moe_acc, accelerator) | {"window_steps": done - moe_last}
                    moe_acc, moe_last = {}, done
                    logs |= moe_logs(moe_window)
                bar.set_postfix(loss=f"{logs['train/loss']:.4f}", lr=f"{logs['train/lr']:.1e}", sps=f"{sps:.0f}")
                accelerator.log(logs, step=done)
            if done % cfg.train.ckpt_every == 0 or done == end_step:
                save_step(cfg, accelerator, state, run_dir, done)
            bar.update(1)
    return metrics, moe_window


def train_step(cfg: Config, accelerator: Accelerator, state: TrainState, batches, rephrase, step: int,
               moe_acc: dict) -> tuple[dict, dict]:
    """One optimizer step over train.grad_accum micro-batches (their loss normalised as one big batch's);
    MoE usage accumulates into `moe_acc`. Returns (the last micro-batch's metrics, that batch)."""
    raw, rank = accelerator.unwrap_model(state.model), accelerator.process_index
    micro = [to_device(rephrased(next_batch(batches, step), rephrase, cfg.train.seed, step, k, rank),
                       accelerator.device) for k in range(cfg.train.grad_accum)]
    norm = step_loss_norm(raw, micro, accelerator)  # the whole step's count: one big batch's mean
    for batch in micro:
        batch["loss_norm"] = norm
        if faults.point(f"batch_{step}", rank) == "nan":
            batch["obs"]["state"][0, -1, 0] = float("nan")
        try:
            metrics = update_policy(state.model, batch, state.optimizer, state.scheduler, accelerator,
                                    cfg.train.grad_clip)
        except TrainingError as err:
            keys = batch.get("key", [])
            shown = ", ".join(keys[:8]) + (f" (+{len(keys) - 8} more)" if len(keys) > 8 else "")
            raise TrainingError(f"{err} at step {step}; batch keys: {shown or '?'}") from None
        accumulate_moe(moe_acc, metrics)
    return metrics, batch


def save_step(cfg: Config, accelerator: Accelerator, state: TrainState, run_dir: Path, done: int) -> None:
    """Checkpoint step `done` atomically: the inference weights (the EMA's when on; gathered under FSDP, a
    collective every rank joins) as model.safetensors, plus the training state for resume (sharded under FSDP
    unless train.checkpoint_format says otherwise)."""
    raw = accelerator.unwrap_model(state.model)
    sd = inference_weights(raw, state.ema, accelerator) if accelerator.is_fsdp2 or accelerator.is_main_process \
        else None
    save_checkpoint(accelerator, run_dir, done, lambda path, sd=sd: raw.save_pretrained(path, state_dict=sd),
                    state, keep=cfg.train.keep_checkpoints, trainer=trainer_record(cfg, accelerator.num_processes, done),
                    sharded=is_sharded(cfg.train.checkpoint_format, accelerator.is_fsdp2))


def inference_weights(raw: Policy, ema, accelerator: Accelerator) -> dict | None:
    """The full weights model.safetensors holds (the EMA's when on); None = raw's own state dict.
    Under FSDP a collective (shards gathered onto the main process), so every rank calls it before
    save_checkpoint."""
    if ema is None and not accelerator.is_fsdp2:
        return None
    if ema is not None:
        ema.store(raw.parameters())
        ema.copy_to(raw.parameters())
    if accelerator.is_fsdp2:  # gathered onto the main process only (the others get {}): new tensors, not views
        sd = get_model_state_dict(raw, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    else:
        sd = full_state_dict(raw)  # copies: restore() below puts the raw weights back into these parameters
    if ema is not None:
        ema.restore(raw.parameters())
    return sd


def trainer_record(cfg: Config, world_size: int, step: int) -> dict:
    """trainer.json's data position: the samples all ranks consumed so far (every rank's micro-batches)."""
    return {"grad_accum": cfg.train.grad_accum, "batch_size": cfg.train.batch_size,
            "data": {"order": cfg.data.order,
                     "samples": step * cfg.train.grad_accum * world_size * cfg.train.batch_size}}


def resume_position(resumed: dict | None, stream, world_size: int, grad_accum: int, say) -> int:
    """Batches this rank's loader must skip to continue where the checkpoint stopped.

    data.order=global: the stream starts at the saved global sample itself (nothing to skip), at any world
    size, worker count or batch size. data.order=part: the same world size replays its own part to the saved step;
    another world size cannot be placed exactly, so the stream restarts from its beginning and says so.
    """
    if resumed is None:
        return 0
    data = resumed.get("data", {})
    consumed = int(data.get("samples", 0))
    if stream.order == "global":
        if data.get("order") != "global":
            raise TrainingError(f"data.order=global cannot resume a run saved with data.order={data.get('order')}")
        stream.start_sample = consumed
        say(f"data: global sample order, continuing at global sample {consumed} (world size "
            f"{resumed.get('world_size')} -> {world_size}): the same samples in the same order as an "
            "uninterrupted run")
        return 0
    if resumed.get("world_size", world_size) == world_size:
        return resumed["step"] * grad_accum
    say(f"warning: data.order=part resumed at world size {world_size} (saved at {resumed.get('world_size')}): "
        f"the per-rank streams cannot continue exactly, so they restart at their beginning ({consumed} "
        "samples were already consumed; some samples repeat). Use data.order=global to resume exactly.")
    return 0


def make_rephraser(cfg: Config, say):
    """The training-time rephraser of `data.rephrase` (None when 0), never producing an evaluation phrasing."""
    if not cfg.data.rephrase:
        return None
    from dit_policy.data.rephrase import Rephraser
    from dit_policy.eval.suites import evaluation_phrasings

    excluded = evaluation_phrasings()
    say(f"rephrasing: up to {cfg.data.rephrase} rewrites per instruction, none near the {len(excluded)} "
        "evaluation phrasings of the registered suites")
    return Rephraser(cfg.data.rephrase, excluded)


def rephrased(batch: dict, rephrase, seed: int, step: int, micro: int, rank: int) -> dict:
    """`batch` with its instructions redrawn by `rephrase` (a function of seed, step, micro-batch and rank)."""
    if rephrase is not None:
        batch["instruction"] = rephrase(batch["instruction"], random.Random(hash((seed, step, micro, rank))))
    return batch


def next_batch(batches, step: int) -> dict:
    """The loader's next batch (a worker's death is `guard`'s to report, wherever it surfaces)."""
    if faults.point(f"batch_{step}") == "kill_worker":
        kill_first_worker(batches)
    return next(batches)


def evaluate_run(cfg: Config, run_dir: Path) -> dict:
    """Evaluate the newest checkpoint of `run_dir` into `eval_dir(cfg)` and print the per-task table."""
    from dit_policy.eval.suites import evaluate, format_table

    ckpt = latest_checkpoint(run_dir)
    policy = Policy.from_pretrained(ckpt)
    out = eval_dir(cfg)
    if cfg.eval.out_dir is None:  # the run's own eval/ folder is replaced; a folder the user names is not
        shutil.rmtree(out, ignore_errors=True)
    options = {f.name: getattr(cfg.eval, f.name) for f in dataclasses.fields(EvalOptions)}
    options |= {"out_dir": out, "checkpoint": cfg.eval.checkpoint or str(ckpt)}
    report = evaluate(policy, suite=cfg.eval.suite, **options)
    print(format_table(report), flush=True)
    print(f"Evaluation report: {out / 'report.json'}", flush=True)
    return report
