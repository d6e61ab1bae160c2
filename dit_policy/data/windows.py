"""Cut training windows out of one decoded episode (vectorized, no per-step Python loop).

A window at step t of a segment [s, e) holds
    obs     steps t-To+1 .. t      clamped at the episode start (repeats the first frame; obs_is_pad marks it)
    action  steps t .. t+H-1       clamped at the segment end (repeats the last action; action_is_pad marks it)
The segment's instruction labels every window cut from it, CALVIN-style, so actions never run into the
next subtask's instruction. With `start_weight` w > 1, each of a segment's first H windows (those whose chunk
starts the subtask: where the arm heads first) is cut w times, so they weigh w times as much in training.
"""

from __future__ import annotations

import numpy as np


def window_indices(start: int, end: int, obs_horizon: int, action_horizon: int):
    """Index arrays for all windows of a segment [start, end).

    Returns obs_idx [N, To], obs_is_pad [N, To], act_idx [N, H], act_is_pad [N, H] with N = end - start.
    """
    t = np.arange(start, end)  # (N,)
    obs_raw = t[:, None] + np.arange(-obs_horizon + 1, 1)[None]  # (N, To)
    act_raw = t[:, None] + np.arange(action_horizon)[None]  # (N, H)
    obs_is_pad = obs_raw < 0
    act_is_pad = act_raw >= end
    return np.maximum(obs_raw, 0), obs_is_pad, np.minimum(act_raw, end - 1), act_is_pad


def segment_windows(length: int, action_horizon: int, start_weight: int = 1) -> int:
    """Windows `cut_windows` yields for a segment of `length` steps."""
    return max(0, length) + (start_weight - 1) * min(max(0, length), action_horizon)


def cut_windows(episode: dict, obs_horizon: int, action_horizon: int, start_weight: int = 1):
    """Yield window dicts for every step of every language segment of a decoded episode.

    `episode` has state [T, S], action [T, A], and meta with "segments" [{start, end, instruction}].
    `start_weight`: copies of each of a segment's first `action_horizon` windows (1 = every window once).
    """
    if start_weight < 1:
        raise ValueError(f"start_weight must be >= 1, got {start_weight}")
    state, action, meta = episode["state"], episode["action"], episode["meta"]
    for seg in meta["segments"]:
        start, end = int(seg["start"]), int(seg["end"])
        if end <= start:
            continue
        obs_idx, obs_pad, act_idx, act_pad = window_indices(start, end, obs_horizon, action_horizon)
        states = state[obs_idx]  # (N, To, S)
        actions = action[act_idx]  # (N, H, A)
        cams = episode.get("images", {})  # {cam: (T, h, w, 3)}
        feats = episode.get("features", {})  # {cam: (T, P, C)}, cached backbone tokens
        for i in range(end - start):
            window = {
                "state": states[i],
                "obs_is_pad": obs_pad[i],
                "action": actions[i],
                "action_is_pad": act_pad[i],
                "instruction": seg["instruction"],
                "task": seg.get("subtask", meta.get("task", "")),  # per-subtask metrics for play data
                "embodiment": meta["embodiment"],
                "key": f"{episode.get('key', '?')}:{start + i}",  # episode key : window step (fault reports)
            }
            if cams:  # each window owns its frames: a view would keep the whole decoded episode alive in the
                # shuffle buffer until its last window left (measured: ~4 GB per worker at buffer 5000, 128 px)
                window["images"] = {cam: frames[obs_idx[i]] for cam, frames in cams.items()}  # (To, h, w, 3)
            if feats:
                window["features"] = {cam: f[obs_idx[i]] for cam, f in feats.items()}  # (To, P, C)
            yield window
            for _ in range(start_weight - 1 if i < action_horizon else 0):
                yield dict(window)  # its own dict: collation and augmentation never share one
