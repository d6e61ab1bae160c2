"""Why does a policy fail a subtask of the OGBench scene? Per-subtask data coverage and open-loop action error.

    python benchmarks/scene_diagnosis.py --data data/scene                      # coverage of the play data
    python benchmarks/scene_diagnosis.py --data data/scene --heldout data/scene_val \
        --checkpoint runs/ogbench_scene/checkpoints/last [--eval runs/ogbench_scene/eval/report.json]

Prints JSON (and writes it to --out), per subtask (and per checkpoint of --checkpoint A,B,...) of `ogbench_env.SUBTASKS`:
  coverage   segments of the training data, their share of the frames, and their lengths (mean, p10, p50,
             p90, max) in env steps;
  open_loop  on the segments of a held-out play dataset (generate it with another seed, e.g.
             `dit-data generate ogbench --episodes 50 --seed 1 --out data/scene_val`), every --stride-th
             window: the policy's predicted chunk (its own DDIM/Euler sampler, fixed noise) against the demo's
             next `action_exec` actions, as the RMS error in the action space ([-1, 1] per dimension) overall
             and per action dimension, and the same with the instruction of another subtask drawn at random
             (`wrong_instruction`: if it is no larger, the policy is not reading the instruction there);
             and the error of the data's mean action (`mean_action`), which any policy should beat;
  segment_start  at each held-out segment's first step, the policy's first chunk against the demo's: the
             correlation and mean absolute difference of their summed x and y actions (where the arm heads
             first: the cube, a handle or a button, as the instruction says);
  closed_loop with --eval REPORT (a dit-eval report.json of the suite ogbench-scene): the per-subtask success
             in isolation and in chains, copied next to the rest.
The demo's action at a padded step (past the segment end) is not scored.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def read_episodes(root: str | Path) -> list[dict]:
    """Every decoded episode of a shard dataset (state [T, 40], action [T, 5], meta with segments)."""
    from dit_policy.data.shard_format import decode_episode, iter_tar_samples, load_manifest, shard_paths

    manifest = load_manifest(root)
    emb = manifest["embodiment"]
    episodes = []
    for path in shard_paths(root, manifest):
        for key, files in iter_tar_samples(path, ("meta.json", "state.npy", "action.npy")):
            episodes.append(decode_episode({"__key__": key, **files}, emb["state_dim"], emb["action_dim"]))
    return episodes


def coverage(episodes: list[dict]) -> dict:
    """Per subtask: segment count, frame share and length statistics."""
    from dit_policy.envs import ogbench_env as og

    lengths: dict[str, list[int]] = defaultdict(list)
    for ep in episodes:
        for seg in ep["meta"]["segments"]:
            lengths[seg["subtask"]].append(int(seg["end"]) - int(seg["start"]))
    total = sum(sum(v) for v in lengths.values())
    out = {}
    for t in og.SUBTASKS:
        v = np.array(lengths.get(t, []), dtype=float)
        out[t] = {"segments": len(v), "frame_share": round(float(v.sum() / total), 4) if total else 0.0}
        if len(v):
            out[t].update({"length_mean": round(float(v.mean()), 1),
                           **{f"length_p{q}": float(np.percentile(v, q)) for q in (10, 50, 90)},
                           "length_max": int(v.max())})
    return out


def open_loop(policy, episodes: list[dict], stride: int, batch: int, seed: int, mean_action: np.ndarray) -> dict:
    """Per subtask RMS error of the predicted first `action_exec` actions against the demo's (see the doc)."""
    import torch

    from dit_policy.data.windows import window_indices
    from dit_policy.envs import ogbench_env as og

    to, h, ta = policy.obs_horizon, policy.action_horizon, policy.action_exec
    rng = np.random.default_rng(seed)
    rows: list[tuple] = []  # (subtask, state (To, S), actions (Ta, A), valid (Ta,), instruction, wrong)
    for ep in episodes:
        for seg in ep["meta"]["segments"]:
            start, end = int(seg["start"]), int(seg["end"])
            obs_idx, _, act_idx, act_pad = window_indices(start, end, to, h)
            others = [t for t in og.SUBTASKS if t != seg["subtask"]]
            for i in range(0, end - start, stride):
                wrong = og.instructions(others[int(rng.integers(len(others)))], "train")[0]
                rows.append((seg["subtask"], ep["state"][obs_idx[i]], ep["action"][act_idx[i][:ta]],
                             ~act_pad[i][:ta], seg["instruction"], wrong))
    sq: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for b in range(0, len(rows), batch):
        part = rows[b:b + batch]
        state = torch.from_numpy(np.stack([r[1] for r in part]))  # (B, To, S)
        target = np.stack([r[2] for r in part])  # (B, Ta, A)
        valid = np.stack([r[3] for r in part])  # (B, Ta)
        for kind, texts in (("policy", [r[4] for r in part]), ("wrong_instruction", [r[5] for r in part])):
            gen = torch.Generator().manual_seed(seed + b)
            with torch.no_grad():
                pred = policy.predict_action_chunk({"state": state}, texts, generator=gen)[:, :ta].numpy()
            err = (np.clip(pred, -1, 1) - target) ** 2  # (B, Ta, A)
            for j, r in enumerate(part):
                sq[r[0]][kind].append(err[j][valid[j]])  # (n_valid, A)
        for j, r in enumerate(part):
            sq[r[0]]["mean_action"].append(((mean_action - target[j]) ** 2)[valid[j]])
    names = og.ACTION_NAMES
    out = {}
    for t in og.SUBTASKS:
        if t not in sq:
            continue
        out[t] = {"windows": len(sq[t]["policy"])}
        for kind, errs in sq[t].items():
            e = np.concatenate(errs)  # (N, A)
            out[t][kind] = round(float(np.sqrt(e.mean())), 4)
            if kind == "policy":
                out[t]["policy_per_dim"] = {n: round(float(np.sqrt(e[:, k].mean())), 4) for k, n in enumerate(names)}
    return out


def segment_start(policy, episodes: list[dict], seed: int) -> dict:
    """Per subtask, at each held-out segment's first step: does the policy's first chunk head where the demo's
    does? The correlation (over segments) and mean absolute difference of the chunk's summed x and y actions
    (the commanded displacement over H steps, in action units), predicted against the demo's."""
    import torch

    from dit_policy.data.windows import window_indices
    from dit_policy.envs import ogbench_env as og

    to, h = policy.obs_horizon, policy.action_horizon
    rows = defaultdict(list)  # subtask -> [(state (To, S), demo xy sum (2,), instruction)]
    for ep in episodes:
        for seg in ep["meta"]["segments"]:
            start, end = int(seg["start"]), int(seg["end"])
            obs_idx = window_indices(start, start + 1, to, h)[0]  # (1, To)
            demo = ep["action"][start:min(end, start + h), :2].sum(0)  # (2,)
            rows[seg["subtask"]].append((ep["state"][obs_idx[0]], demo, seg["instruction"]))
    out = {}
    for t in og.SUBTASKS:
        if len(rows.get(t, [])) < 3:
            continue
        state = torch.from_numpy(np.stack([r[0] for r in rows[t]]))  # (N, To, S)
        demo = np.stack([r[1] for r in rows[t]])  # (N, 2)
        with torch.no_grad():
            chunk = policy.predict_action_chunk({"state": state}, [r[2] for r in rows[t]],
                                                generator=torch.Generator().manual_seed(seed)).numpy()
        pred = np.clip(chunk, -1, 1)[:, :, :2].sum(1)  # (N, 2)
        out[t] = {"segments": len(demo),
                  **{f"corr_{a}": round(float(np.corrcoef(pred[:, k], demo[:, k])[0, 1]), 3)
                     for k, a in enumerate("xy")},
                  **{f"abs_err_{a}": round(float(np.abs(pred[:, k] - demo[:, k]).mean()), 3)
                     for k, a in enumerate("xy")}}
    return out


def closed_loop(report_path: str | Path) -> dict:
    """Per-subtask success (isolation, held-out paraphrases, in CALVIN chains) from a dit-eval report.json."""
    report = json.loads(Path(report_path).read_text())
    out: dict = defaultdict(dict)
    for key, rate in report.get("per_task", {}).items():
        out[key]["isolation"] = rate
    for key, rate in (report.get("heldout") or {}).get("per_task", {}).items():
        out[key]["isolation_heldout"] = rate
    calvin = report.get("calvin") or {}
    for key, v in (calvin.get("per_subtask") or {}).items():
        out[key]["in_chains"] = {"rate": v["rate"], "successes": v["successes"], "attempts": v["attempts"]}
    if calvin:
        out["_calvin"] = {k: calvin[k] for k in ("num_chains", "avg_len", "avg_len_ci95", "success_at")
                          if k in calvin}
    return dict(out)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="the training play dataset")
    p.add_argument("--heldout", help="a held-out play dataset (another generator seed)")
    p.add_argument("--checkpoint", help="policy checkpoint dir(s), comma-separated, for the open-loop error")
    p.add_argument("--eval", help="a dit-eval report.json of ogbench-scene, for closed-loop success")
    p.add_argument("--stride", type=int, default=4, help="score every stride-th window of a segment")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args(argv)
    if args.checkpoint and not args.heldout:
        p.error("--checkpoint needs --heldout (the open-loop error is measured on held-out segments)")
    import torch

    torch.set_num_threads(args.threads)
    train = read_episodes(args.data)
    result: dict = {"data": args.data, "episodes": len(train), "coverage": coverage(train)}
    if args.checkpoint:
        from dit_policy.models.policy import Policy

        mean_action = np.concatenate([ep["action"] for ep in train]).mean(0)  # (A,)
        held = read_episodes(args.heldout)
        result.update(heldout=args.heldout, heldout_episodes=len(held))
        for ckpt in args.checkpoint.split(","):  # several: e.g. the step_* checkpoints of one run, a trend
            policy = Policy.from_pretrained(ckpt).eval()
            result.setdefault("checkpoints", {})[ckpt] = {
                "open_loop": open_loop(policy, held, args.stride, args.batch, args.seed, mean_action),
                "segment_start": segment_start(policy, held, args.seed),
            }
    if args.eval:
        result["closed_loop"] = closed_loop(args.eval)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
