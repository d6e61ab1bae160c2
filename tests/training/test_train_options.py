"""train() options no other test runs: evaluation after training, bf16 autocast, gradient accumulation, the
wandb logger (offline), resume with DataLoader workers, and the MLP-BC baseline."""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from accelerate import Accelerator
from accelerate.state import AcceleratorState
from accelerate.utils import set_seed
from safetensors.torch import load_file
from torch.optim.lr_scheduler import LambdaLR

from data_tools.shards import load_manifest
from dit_policy.config import ConfigError, load_config
from dit_policy.data.mixture import build_stream, embodiments_and_normalizers
from dit_policy.data.stream import make_loader
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import lr_lambda, step_loss_norm, train, update_policy
from tests.conftest import DEBUG_TASKS, REPO

pytestmark = pytest.mark.usefixtures("one_thread")
DEBUG = REPO / "configs" / "debug.yaml"


@pytest.fixture
def debug_overrides(debug_overrides) -> list[str]:
    """conftest's overrides + one intra-op thread (train() would otherwise set the machine's core count)."""
    return [*debug_overrides, "train.threads=1"]


def _weights(ckpt: Path, ema: bool = False) -> dict:
    return load_file(str(ckpt / ("model.safetensors" if ema else "train_state/model.safetensors")))


# ---- eval.after_train --------------------------------------------------------------------------------------
def test_after_train_evaluates_and_prints_the_per_task_table(debug_overrides, capsys):
    """The default job's tail: train, evaluate the final EMA checkpoint, print the table, write the report."""
    cfg = load_config(DEBUG, debug_overrides + [
        "name=after", "train.steps=2", "train.ckpt_every=2", "eval.after_train=true",
        "eval.episodes_per_task=1", "eval.workers=1", f"eval.tasks=[{','.join(DEBUG_TASKS)}]", "eval.max_steps=24"])
    summary = train(cfg)
    out = capsys.readouterr().out
    report, ckpt = summary["report"], latest_checkpoint(cfg.run_dir)
    assert ckpt.name == "step_2" and report["checkpoint"] == str(ckpt)
    assert list(report["per_task"]) == DEBUG_TASKS and report["num_episodes"] == len(DEBUG_TASKS)
    assert set(report["heldout"]["per_task"]) == set(DEBUG_TASKS) and report["instruction_swap"] is not None
    assert report["max_steps"] == 24 and all(1 <= e["steps"] <= 24 for e in report["episodes"])
    eval_dir = cfg.run_dir / "eval"
    on_disk = json.loads((eval_dir / "report.json").read_text())
    assert on_disk["per_task"] == report["per_task"] and on_disk["checkpoint"] == str(ckpt)
    assert all(t in (eval_dir / "report.md").read_text() for t in DEBUG_TASKS)
    assert (eval_dir / "success.png").stat().st_size > 0
    # the table on stdout: title, one row per task with its success, held-out and swap columns, the mean row
    lines = out.splitlines()
    title = next(i for i, line in enumerate(lines) if line.startswith("step_2 on metaworld-mt10"))
    rows = {line.split()[0]: line.split()[1:] for line in lines[title + 3: title + 3 + len(DEBUG_TASKS)]}
    assert list(rows) == DEBUG_TASKS
    for task, cols in rows.items():
        assert float(cols[0]) == pytest.approx(report["per_task"][task], abs=0.005) and len(cols) == 3
    assert f"Evaluation report: {eval_dir / 'report.json'}" in out
    assert "eval" in json.loads((cfg.run_dir / "summary.json").read_text())["wall_s"]


def test_bad_eval_suite_or_tasks_fail_before_training(debug_overrides):
    """A typo in the evaluation settings is a one-line config error up front, not a crash after training."""
    with pytest.raises(ConfigError, match=r"^config key 'eval\.suite': unknown suite 'metaworld-mt11'"):
        train(load_config(DEBUG, debug_overrides + ["name=badsuite", "eval.after_train=true",
                                                    "eval.suite=metaworld-mt11"]))
    with pytest.raises(ConfigError, match=r"^config key 'eval\.tasks': unknown task\(s\) \['reach-v9'\]"):
        train(load_config(DEBUG, debug_overrides + ["name=badtask", "eval.after_train=true",
                                                    "eval.tasks=[reach-v9]"]))
    runs = Path([o for o in debug_overrides if o.startswith("run_root=")][0].split("=", 1)[1])
    assert not (runs / "badsuite").exists() and not (runs / "badtask").exists()
    for key, value in (("eval.max_steps", 0), ("eval.episodes_per_task", 0), ("eval.workers", 0)):
        with pytest.raises(ConfigError, match=rf"'{key}'"):
            load_config(DEBUG, [f"{key}={value}"])


# ---- bf16 mixed precision --------------------------------------------------------------------------------
@pytest.fixture
def fresh_accelerate_state():
    """accelerate keeps one process-wide state whose mixed_precision cannot change: reset it around the test."""
    AcceleratorState._reset_state(reset_partial_state=True)
    yield
    AcceleratorState._reset_state(reset_partial_state=True)


def _linear_dtypes(fn) -> set[tuple[torch.dtype, torch.dtype]]:
    """(weight dtype, output dtype) of every nn.Linear call of the Policy's own modules while `fn` runs."""
    seen = set()

    def hook(module, args, output):
        if isinstance(module, torch.nn.Linear) and torch.is_grad_enabled():  # training forwards only
            seen.add((module.weight.dtype, output.dtype))

    handle = torch.nn.modules.module.register_module_forward_hook(hook)
    try:
        fn()
    finally:
        handle.remove()
    return seen


@pytest.mark.usefixtures("fresh_accelerate_state")
@pytest.mark.parametrize("precision", ["no", "bf16"])
def test_mixed_precision_trains_on_cpu(debug_overrides, precision):
    """bf16: the forward runs under autocast (fp32 weights, bf16 Linear outputs), the loss stays finite and the
    weights move by more than weight decay alone could move them; "no" runs in fp32 throughout."""
    cfg = load_config(DEBUG, debug_overrides + [f"name=mp_{precision}", "train.steps=3", "train.ckpt_every=1",
                                                f"train.mixed_precision={precision}"])
    assert cfg.train.mixed_precision == precision  # a bare `no` is YAML's false: still read as "no"
    summary: dict = {}
    seen = _linear_dtypes(lambda: summary.update(train(cfg)))
    amp = torch.bfloat16 if precision == "bf16" else torch.float32
    assert seen == {(torch.float32, amp)}
    assert summary["end_step"] == 3 and math.isfinite(summary["final_loss"])
    before, after = _weights(cfg.run_dir / "checkpoints" / "step_1"), _weights(cfg.run_dir / "checkpoints" / "step_3")
    assert all(v.dtype == torch.float32 for v in after.values())  # master weights stay fp32
    # AdamW moves a weight with gradient by ~lr (1e-3) per step; decay alone by lr * wd * |w| < 1e-6
    moved = {k for k in after if (after[k] - before[k]).abs().max() > 1e-4}
    assert any(k.startswith("trunk.blocks.") for k in moved) and any(".action_out." in k for k in moved)


@pytest.mark.usefixtures("fresh_accelerate_state")
@pytest.mark.parametrize(("launcher", "config", "expected"),
                         [("bf16", None, "bf16"), ("bf16", "no", "no"), (None, None, "no"), ("no", "bf16", "bf16")])
def test_the_launcher_decides_unless_the_config_says(debug_overrides, monkeypatch, capsys, launcher, config,
                                                     expected):
    """A launch file's mixed_precision (accelerate launch exports it as ACCELERATE_MIXED_PRECISION) is what
    runs, unless train.mixed_precision is set; the precision in effect is logged and lands in summary.json."""
    if launcher is None:
        monkeypatch.delenv("ACCELERATE_MIXED_PRECISION", raising=False)
    else:
        monkeypatch.setenv("ACCELERATE_MIXED_PRECISION", launcher)
    over = [f"train.mixed_precision={config}"] if config else []
    cfg = load_config(DEBUG, debug_overrides + [f"name=mp_{launcher}_{config}", "train.steps=2", *over])
    assert cfg.train.mixed_precision == config
    summary: dict = {}
    seen = _linear_dtypes(lambda: summary.update(train(cfg)))
    assert seen == {(torch.float32, torch.bfloat16 if expected == "bf16" else torch.float32)}
    assert summary["mixed_precision"] == expected
    assert json.loads((cfg.run_dir / "summary.json").read_text())["mixed_precision"] == expected
    said = [line for line in capsys.readouterr().out.splitlines() if line.startswith("mixed precision:")]
    assert said and said[0].startswith(f"mixed precision: {expected} (")
    assert ("train.mixed_precision" in said[0]) == (config is not None)


@pytest.mark.slow
def test_a_bf16_launch_file_trains_in_bf16(debug_overrides):
    """launch/gpu_1.yaml (mixed_precision: bf16) through accelerate launch, the config silent on precision:
    the run trains in bf16 and says so (it used to be dropped for fp32 by the config's explicit default)."""
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("ACCELERATE_MIXED_PRECISION", None)
    proc = subprocess.run([sys.executable, "-m", "accelerate.commands.launch", "--config_file", "launch/gpu_1.yaml",
                           "train.py", "--config", str(DEBUG), *debug_overrides, "name=launch_bf16",
                           "train.steps=2", "train.threads=1"], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "mixed precision: bf16 (set by the launcher: mixed_precision=bf16)" in proc.stdout, proc.stdout[-2000:]
    run = Path(debug_overrides[1].split("=", 1)[1]) / "launch_bf16"
    assert json.loads((run / "summary.json").read_text())["mixed_precision"] == "bf16"


# ---- gradient accumulation --------------------------------------------------------------------------------
def _rows(batch: dict, idx: torch.Tensor) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = _rows(v, idx)
        elif isinstance(v, list):
            out[k] = [v[i] for i in idx.tolist()]
        else:
            out[k] = v[idx] if v.ndim else v
    return out


def _one_optimizer_step(cfg, specs, norms, micro: list[dict], k: int, noise, steps, global_norm: bool = True):
    """The loop's step on `micro` (step_loss_norm, then the real update_policy on each micro-batch, accumulating
    over k) from one fixed perturbed init; every sample gets the same diffusion noise and timestep whichever
    micro-batch it is in. global_norm=False: each micro-batch's own mean, as before the step norm existed.
    -> (weights, grads at the step, lr steps)."""
    set_seed(0)
    policy = Policy(cfg.policy, specs, norms)
    with torch.no_grad():  # off the AdaLN-Zero init, so that every tensor has a gradient
        g = torch.Generator().manual_seed(1)
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    taken = [0]

    def add_noise(x0, generator=None):
        lo, hi = taken[0], taken[0] + x0.shape[0]
        taken[0] = hi
        return policy.diffusion.train_scheduler.add_noise(x0, noise[lo:hi], steps[lo:hi]), noise[lo:hi], steps[lo:hi]

    policy.diffusion.add_noise = add_noise
    accelerator = Accelerator(gradient_accumulation_steps=k, cpu=True)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                                  betas=(0.9, 0.95))
    scheduler = LambdaLR(optimizer, lr_lambda(cfg.train.warmup_steps, cfg.train.steps, cfg.train.min_lr_ratio))
    policy, optimizer = accelerator.prepare(policy, optimizer)
    grads: list[dict] = []  # the gradient AdamW sees at each real step (after accumulation and clipping)
    optimizer.optimizer.register_step_pre_hook(
        lambda *_: grads.append({n: p.grad.clone() for n, p in policy.named_parameters()}))
    norm = step_loss_norm(accelerator.unwrap_model(policy), micro, accelerator) if global_norm else None
    for batch in micro:
        update_policy(policy, {**batch, "loss_norm": norm} if global_norm else batch, optimizer, scheduler,
                      accelerator, cfg.train.grad_clip)
    return {n: p.detach().clone() for n, p in policy.named_parameters()}, grads, scheduler.last_epoch


def test_grad_accumulation_matches_one_big_batch(debug_data):
    """grad_accum=k over k micro-batches of b = one step on the same k*b samples, to fp32 tolerance, also when
    the micro-batches hold different numbers of padded action steps: every micro-batch's loss is divided by
    the whole step's count of valid action entries (step_loss_norm), not by its own."""
    cfg = load_config(DEBUG, [f"data.root={debug_data}"])
    manifest = load_manifest(debug_data)
    specs, norms = embodiments_and_normalizers([manifest], cfg.data.state_norm, cfg.data.action_norm)
    stream = build_stream([str(debug_data)], [manifest], [1.0], "weights", norms, list(norms), cfg.policy.obs_horizon,
                          cfg.policy.action_horizon, 64, 500, seed=0)
    pool = make_loader(stream, 0)
    pool = next(iter(pool))
    padded = pool["action_is_pad"].any(1)
    full, cut = (~padded).nonzero()[:, 0], padded.nonzero()[:, 0]
    assert len(full) >= 5 and len(cut) >= 3
    # the first half gets the episode ends (padded steps), the second none: unequal valid counts
    big = _rows(pool, torch.cat([cut[:3], full[:5]]))
    assert int((~big["action_is_pad"][:4]).sum()) < int((~big["action_is_pad"][4:]).sum())
    g = torch.Generator().manual_seed(2)
    noise = torch.randn(big["action"].shape, generator=g)  # (8, H, A)
    steps = torch.randint(0, cfg.policy.num_train_timesteps, (8,), generator=g)
    w1, g1, s1 = _one_optimizer_step(cfg, specs, norms, [big], 1, noise, steps)
    halves = [_rows(big, torch.arange(0, 4)), _rows(big, torch.arange(4, 8))]
    w2, g2, s2 = _one_optimizer_step(cfg, specs, norms, halves, 2, noise, steps)
    quarters = [_rows(big, torch.arange(i, i + 2)) for i in range(0, 8, 2)]
    w4, g4, s4 = _one_optimizer_step(cfg, specs, norms, quarters, 4, noise, steps)
    assert len(g1) == len(g2) == len(g4) == 1 and s1 == s2 == s4 == 1  # one optimizer and lr step each
    for grads, weights in ((g2, w2), (g4, w4)):
        for n, ref in g1[0].items():
            # fp32 summation order only: within 1e-5 of the tensor's largest gradient entry
            torch.testing.assert_close(grads[0][n], ref, rtol=0, atol=1e-5 * float(ref.abs().max()), msg=n)
            # AdamW's first step moves each weight by ~lr = 1e-3: equal to 1% of one update
            torch.testing.assert_close(weights[n], w1[n], rtol=0, atol=1e-5, msg=n)
    # each micro-batch's own mean (the old normalization) is another gradient here: the tolerance sees it
    _, g_own, _ = _one_optimizer_step(cfg, specs, norms, halves, 2, noise, steps, global_norm=False)
    off = max(float((g_own[0][n] - ref).abs().max()) / float(ref.abs().max()) for n, ref in g1[0].items())
    assert off > 1e-3, off
    # the tolerance tells the difference: one micro-batch alone is another gradient and another step
    w_half, g_half, _ = _one_optimizer_step(cfg, specs, norms, halves[:1], 1, noise, steps)
    assert max(float((w_half[n] - w1[n]).abs().max()) for n in w1) > 5e-4
    # and accumulation defers the step: k=2 with one micro-batch has not stepped yet
    w_pending, g_pending, s_pending = _one_optimizer_step(cfg, specs, norms, halves[:1], 2, noise, steps)
    assert g_pending == [] and s_pending == 0


# ---- wandb (offline) ---------------------------------------------------------------------------------------
def _wandb_records(path: Path) -> list:
    """Records of a .wandb transaction log (LevelDB log format after a 7-byte W&B header)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data, block = path.read_bytes(), 32768
    assert data[:4] == b":W&B", path
    pos, records, pending = 7, [], b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if pos + 7 + length > len(data):  # a record still being written
            break
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 0:  # zero padding up to the block end
            pos += -pos % block
        elif kind == 1:  # full
            records.append(chunk)
        elif kind == 2:  # first
            pending = chunk
        elif kind == 3:  # middle
            pending += chunk
        elif kind == 4:  # last
            records.append(pending + chunk)
    out = []
    for raw in records:
        rec = pb.Record()
        rec.ParseFromString(raw)
        out.append(rec)
    return out


def _finished_log(wandb_dir: Path, wait_s: float = 120.0) -> list:
    """The records of the run's transaction log once it holds the exit record: wandb-core writes it
    asynchronously, and run.finish() can return before the last records land (seen here: an empty file right
    after train(), complete half a second later)."""
    deadline = time.monotonic() + wait_s
    while True:
        logs = list(wandb_dir.glob("offline-run-*/run-*.wandb"))
        records = _wandb_records(logs[0]) if len(logs) == 1 else []
        if any(r.WhichOneof("record_type") == "exit" for r in records) or time.monotonic() > deadline:
            return records
        time.sleep(0.2)


def _items(items) -> dict:
    return {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in items}


def test_wandb_offline_run_writes_its_files_and_metrics(debug_overrides, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = load_config(DEBUG, debug_overrides + ["name=wb", "logger=wandb", "train.steps=2", "train.ckpt_every=2"])
    summary = train(cfg)
    runs = list((cfg.run_dir / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and len(list(runs[0].glob("run-*.wandb"))) == 1
    records = _finished_log(cfg.run_dir / "wandb")
    assert (runs[0] / "files" / "output.log").is_file()
    kinds = [r.WhichOneof("record_type") for r in records]
    history = [_items(r.history.item) for r in records if r.WhichOneof("record_type") == "history"]
    assert [h["_step"] for h in history] == [1, 2]
    for h in history:
        assert {"train/loss", "train/lr", "train/samples_per_s", "train/grad_norm"} <= set(h)
        assert h["train/samples_per_s"] > 0 and h["train/lr"] == pytest.approx(cfg.train.lr)
    assert history[-1]["train/loss"] == pytest.approx(summary["final_loss"], rel=1e-6)
    config = next(r for r in records if r.WhichOneof("record_type") == "config")
    logged = _items(config.config.update)
    assert logged["name"] == "wb" and logged["train"]["steps"] == 2
    assert next(r for r in records if r.WhichOneof("record_type") == "exit").exit.exit_code == 0
    assert kinds.count("run") == 1


# ---- resume with DataLoader workers ------------------------------------------------------------------------
def test_resume_with_data_workers_matches_an_uninterrupted_run(debug_overrides):
    """The data position (start_step x grad_accum batches) is restored when 2 workers produce the batches."""
    extra = ["data.num_workers=2", "train.grad_accum=2"]
    train(load_config(DEBUG, debug_overrides + extra + ["name=full_w"]))
    train(load_config(DEBUG, debug_overrides + extra + ["name=cut_w", "train.stop_at=2"]))
    cut = load_config(DEBUG, debug_overrides + extra + ["name=cut_w", "resume=true"])
    summary = train(cut)
    assert summary["start_step"] == 2 and summary["end_step"] == 4
    full_dir, cut_dir = cut.run_dir.parent / "full_w" / "checkpoints", cut.run_dir / "checkpoints"
    for ema in (False, True):
        full_w, cut_w = _weights(full_dir / "step_4", ema), _weights(cut_dir / "step_4", ema)
        assert full_w.keys() == cut_w.keys()
        for k in full_w:  # the same ops on the same batches in the same order: bit-identical
            torch.testing.assert_close(cut_w[k], full_w[k], rtol=0, atol=0, msg=k)
    # and the resumed half really trained: steps 2 and 4 differ
    step2 = _weights(cut_dir / "step_2")
    assert any(not torch.equal(step2[k], cut_w[k]) for k in step2)


# ---- the MLP-BC baseline -----------------------------------------------------------------------------------
def test_mlp_bc_trains_through_train_and_predicts_from_its_checkpoint(debug_overrides, debug_data):
    cfg = load_config(DEBUG, debug_overrides + ["name=bc", "policy.type=mlp_bc", "train.steps=30",
                                                "train.ckpt_every=30", "train.ema_decay=0"])
    summary = train(cfg)
    assert summary["end_step"] == 30 and math.isfinite(summary["final_loss"])
    ckpt = latest_checkpoint(cfg.run_dir)
    policy = Policy.from_pretrained(ckpt)
    assert policy.cfg.type == "mlp_bc" and not hasattr(policy, "trunk") and hasattr(policy, "head")
    obs, instr = {"state": torch.zeros(3, 2, 39)}, ["close the drawer", "reach the red goal", "open the drawer"]
    chunk = policy.predict_action_chunk(obs, instr)
    assert chunk.shape == (3, 8, 4) and torch.isfinite(chunk).all()
    torch.testing.assert_close(policy.predict_action_chunk(obs, instr), chunk, rtol=0, atol=0)  # no sampling
    # it learned: on one fixed stream batch the MSE of the checkpoint is below that of the same init untrained
    manifest = load_manifest(debug_data)
    _, norms = embodiments_and_normalizers([manifest], cfg.data.state_norm, cfg.data.action_norm)
    stream = build_stream([str(debug_data)], [manifest], [1.0], "weights", norms, list(norms), 2, 8, 64, 500, seed=5)
    batch = next(iter(make_loader(stream, 0)))
    set_seed(cfg.train.seed)
    init = Policy(cfg.policy, list(policy.embodiments.values()), norms)
    with torch.no_grad():
        trained_loss, untrained_loss = float(policy(batch)[0]), float(init.eval()(batch)[0])
    assert trained_loss < 0.7 * untrained_loss, (trained_loss, untrained_loss)


@pytest.mark.parametrize("on", ["all", "weights"])
def test_weight_decay_on_weights_spares_norms_biases_and_embeddings(debug_data, on):
    """train.weight_decay_on=weights: one AdamW step with zero gradients shrinks exactly the weight matrices by
    (1 - lr * wd) and leaves norm scales, biases and learned embeddings (trunk.pos, ...) untouched; =all
    shrinks every tensor."""
    from dit_policy.training.loop import decayed, prepare_training

    cfg = load_config(DEBUG, [f"data.root={debug_data}", f"train.weight_decay_on={on}", "train.weight_decay=0.1",
                              "train.warmup_steps=0", "train.ema_decay=0"])
    specs, norms = embodiments_and_normalizers([load_manifest(debug_data)], cfg.data.state_norm,
                                               cfg.data.action_norm)
    policy = Policy(cfg.policy, specs, norms)
    AcceleratorState._reset_state()
    state = prepare_training(cfg, policy, Accelerator(cpu=True))
    before = {n: p.detach().clone() for n, p in policy.named_parameters() if p.requires_grad}
    for p in policy.parameters():
        p.grad = torch.zeros_like(p)
    state.optimizer.step()
    factor = 1 - cfg.train.lr * cfg.train.weight_decay
    spared = [n for n, p in policy.named_parameters() if p.requires_grad and not decayed(n, p)]
    assert "trunk.pos" in spared and any(n.endswith(".bias") for n in spared)
    assert not any(decayed(n, p) for n, p in policy.named_parameters() if n == "trunk.pos" or p.ndim == 1)
    for n, p in policy.named_parameters():
        if n not in before or not before[n].abs().max() > 0:
            continue
        if on == "weights" and n in spared:
            assert torch.equal(p.detach(), before[n]), n
        else:
            torch.testing.assert_close(p.detach(), before[n] * factor, rtol=1e-5, atol=1e-7, msg=n)
    with pytest.raises(ConfigError, match="train.weight_decay_on"):
        load_config(DEBUG, ["train.weight_decay_on=norms"])


def test_resume_refuses_other_optimizer_groups(debug_overrides):
    """A run started with train.weight_decay_on=weights (two AdamW groups) resumed with =all (one) stops with
    one line naming the setting, before any state is loaded; with the same setting it resumes."""
    from dit_policy.training.checkpoint import CheckpointError

    base = [*debug_overrides, "logger=none", "eval.after_train=false", "data.num_workers=0", "train.ckpt_every=2"]
    train(load_config(DEBUG, [*base, "train.steps=2", "train.weight_decay_on=weights"]))
    with pytest.raises(CheckpointError, match=r"optimizer parameter groups .*\(train\.weight_decay_on"):
        train(load_config(DEBUG, [*base, "train.steps=4", "resume=true"]))
    train(load_config(DEBUG, [*base, "train.steps=4", "resume=true", "train.weight_decay_on=weights"]))
    assert json.loads((latest_checkpoint(Path(base[1].split("=", 1)[1]) / "debug") / "trainer.json")
                      .read_text())["step"] == 4


def test_decay_groups_keep_each_groups_lr(debug_data):
    """decay_groups on two lr groups (a fine-tune's loaded and fresh tensors): every tensor lands once, each half
    keeps its group's lr, and only the non-matrix half gets weight_decay 0."""
    from dit_policy.training.loop import decay_groups, decayed

    cfg = load_config(DEBUG, [f"data.root={debug_data}"])
    specs, norms = embodiments_and_normalizers([load_manifest(debug_data)], cfg.data.state_norm,
                                               cfg.data.action_norm)
    policy = Policy(cfg.policy, specs, norms)
    named = list(policy.named_parameters())
    half = len(named) // 2
    groups = [{"params": [p for _, p in named[:half]], "lr": 1e-3}, {"params": [p for _, p in named[half:]], "lr": 5e-4}]
    out = decay_groups(policy, groups)
    name_of = {id(p): n for n, p in named}
    assert sorted(id(p) for g in out for p in g["params"]) == sorted(id(p) for _, p in named)
    assert {g["lr"] for g in out} == {1e-3, 5e-4} and len(out) == 4
    for g in out:
        spared = g.get("weight_decay") == 0.0
        assert all(decayed(name_of[id(p)], p) != spared for p in g["params"])
        source = groups[0] if g["lr"] == 1e-3 else groups[1]
        assert {id(p) for p in g["params"]} <= {id(p) for p in source["params"]}
