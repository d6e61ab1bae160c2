"""The DiT learns: on a tiny two-target task where only the instruction says which target (one start
distribution, two goals: a shared scene in miniature), train() drives the denoising loss far below its start,
and the trained policy reaches the instructed target far more often than a random policy can.

The task: a point p in the plane starts uniform in [-0.3, 0.3]^2 and moves p += 0.1 * a, a in [-1, 1]^2. The
targets sit at (-1, 0) and (1, 0); success is coming within 0.15 of the instructed target within 30 steps.
The expert heads straight for it. A random policy's displacement after 30 steps has a standard deviation of
0.1 * sqrt(30 / 3) = 0.32 per axis, and it needs >= 0.55 along the right axis and little across: it succeeds
in well under 1% of episodes (0 of 40 measured on these seeds; the DiT: 40 of 40), so their 95% Wilson
intervals are far apart.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data_tools.shards import Episode, write_dataset
from dit_policy.config import load_config
from dit_policy.eval.metrics import wilson_interval
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import train
from tests.conftest import REPO

TARGETS = {"go to the left target": (-1.0, 0.0), "go to the right target": (1.0, 0.0)}
STEP, RADIUS, MAX_STEPS = 0.1, 0.15, 30


def _expert(p: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.clip((target - p) / STEP, -1.0, 1.0)  # (.., 2): straight at the target, full speed


def _dataset(root, episodes_per_target: int = 40, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    spec = {"name": "point2d", "state_dim": 2, "action_dim": 2, "state_names": ["x", "y"],
            "action_names": ["vx", "vy"], "fps": 10.0, "action_space": "delta_xy", "cameras": []}

    def episodes():
        for text, target in TARGETS.items():
            for e in range(episodes_per_target):
                p, states, actions = rng.uniform(-0.3, 0.3, 2), [], []
                for _ in range(20):
                    a = _expert(p, np.array(target))
                    states.append(p.copy())
                    actions.append(a)
                    p = p + STEP * a
                n = len(states)
                meta = {"dataset": "two_targets", "embodiment": "point2d", "task": text, "instruction": text,
                        "segments": [{"start": 0, "end": n, "instruction": text}], "fps": 10.0, "length": n}
                yield Episode(key=f"{text.split()[3]}_{e:03d}", meta=meta, state=np.float32(states),
                              action=np.float32(actions))

    write_dataset(root, episodes(), embodiment=spec, dataset_name="two_targets", tasks=list(TARGETS),
                  instructions={t: {"train": [t]} for t in TARGETS}, provenance={"generator": "tests"})


def _rollout(act, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n episodes per target (starts from `seed`, disjoint from the demos' seed 0); act(p_hist (B, 2, 2),
    texts) -> (B, k, 2) actions, executed in order before asking again. -> (success per episode, instructed)."""
    rng = np.random.default_rng(seed)
    texts = [t for t in TARGETS for _ in range(n)]
    goals = np.array([TARGETS[t] for t in texts])  # (B, 2)
    p = rng.uniform(-0.3, 0.3, (len(texts), 2))
    prev, done, t = p.copy(), np.zeros(len(texts), bool), 0
    while t < MAX_STEPS:
        chunk = act(np.stack([prev, p], 1), texts)  # (B, k, 2)
        for a in np.moveaxis(chunk, 1, 0)[: MAX_STEPS - t]:
            prev, p = p, p + STEP * np.clip(a, -1, 1)
            done |= np.linalg.norm(p - goals, axis=1) < RADIUS
            t += 1
    return done, np.array([TARGETS[x][0] for x in texts])


@pytest.mark.slow
def test_the_dit_learns_the_instructed_target(tmp_path):
    torch.manual_seed(0)
    _dataset(tmp_path / "data")
    cfg = load_config(REPO / "configs" / "debug.yaml", [
        f"data.root={tmp_path / 'data'}", "data.generate.enabled=false", f"run_root={tmp_path / 'runs'}",
        "name=learn", "train.steps=300", "train.batch_size=64", "train.warmup_steps=30", "train.log_every=50",
        "train.ckpt_every=300", "train.ema_decay=0.99", "policy.action_exec=4",
        "policy.num_inference_steps=10", "train.threads=2"])
    summary = train(cfg)
    assert summary["final_loss"] < 0.25, summary  # from ~1 (the noise's variance) at step 0; measured 0.10
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    gen = torch.Generator().manual_seed(1)

    def dit(hist, texts):
        with torch.no_grad():
            chunk = policy.predict_action_chunk({"state": torch.as_tensor(hist, dtype=torch.float32)}, texts,
                                                generator=gen)
        return chunk[:, : policy.cfg.action_exec].numpy()

    rand = np.random.default_rng(2)
    n = 20
    ok, _ = _rollout(dit, n, seed=100)
    lucky, _ = _rollout(lambda hist, texts: rand.uniform(-1, 1, (len(texts), 4, 2)), n, seed=100)
    dit_lo, _ = wilson_interval(int(ok.sum()), ok.size)
    _, rand_hi = wilson_interval(int(lucky.sum()), lucky.size)
    assert dit_lo > rand_hi, (ok.mean(), lucky.mean())  # 95% intervals apart: not chance
    assert ok[:n].mean() >= 0.8 and ok[n:].mean() >= 0.8, ok  # each instruction, not one target for both
