"""Atomic checkpoints in a run dir.

    runs/<name>/checkpoints/step_N/   model.safetensors + config.yaml + normalization.json  (EMA weights,
                                      loadable with Policy.from_pretrained, no pickle)
                                      train_state/   accelerate save_state: raw weights, optimizer, lr
                                                     schedule, EMA, RNG of every process (resume only)
                                      trainer.json   {"step": N}
    runs/<name>/checkpoints/last  ->  step_N (symlink, replaced atomically)

A checkpoint is written into a hidden temp dir and renamed into place, so a crash mid-write never leaves a
half checkpoint under a step_N name, and `last` always points at a complete one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from accelerate import Accelerator


def checkpoints_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    root = checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    steps = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_") and not p.is_symlink()
             and (p / "trainer.json").is_file()]
    return sorted(steps, key=lambda p: int(p.name.split("_")[1]))


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    last = checkpoints_dir(run_dir) / "last"
    if last.is_symlink() and (last.resolve() / "trainer.json").is_file():
        return last.resolve()
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def save_checkpoint(accelerator: Accelerator, run_dir: str | Path, step: int, write_inference, keep: int = 0):
    """Collective: every process calls it. `write_inference(dir)` writes the EMA policy (main process only)."""
    root = checkpoints_dir(run_dir)
    final = root / f"step_{step}"
    tmp = root / f".tmp-step_{step}"
    if accelerator.is_main_process:
        root.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "train_state").mkdir(parents=True)  # before any rank writes its RNG state into it
    accelerator.wait_for_everyone()
    accelerator.save_state(str(tmp / "train_state"))
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        write_inference(tmp)
        (tmp / "trainer.json").write_text(json.dumps({"step": step}))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        link_tmp = root / ".last-tmp"
        if link_tmp.is_symlink() or link_tmp.exists():
            link_tmp.unlink()
        link_tmp.symlink_to(final.name)
        os.replace(link_tmp, root / "last")
        if keep > 0:
            for old in list_checkpoints(run_dir)[:-keep]:
                shutil.rmtree(old)
    accelerator.wait_for_everyone()
    return final


def load_checkpoint(accelerator: Accelerator, ckpt: Path) -> int:
    """Restore the accelerate state of `ckpt`; returns its step."""
    state = ckpt / "train_state"
    if not state.is_dir():
        raise FileNotFoundError(f"checkpoint {ckpt} has no train_state/ to resume from")
    try:
        step = int(json.loads((ckpt / "trainer.json").read_text())["step"])
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(f"corrupt checkpoint {ckpt}/trainer.json: {err}") from None
    accelerator.load_state(str(state))
    return step
