"""Rollout-time state of a policy: per-frame vision feature reuse and the LeRobot-style robot-loop API.

FrameFeatureCache   backbone tokens of single frames, keyed by the caller's stable frame keys (e.g. (episode,
                    step)); a chunk with observation history To then encodes only the frames it has not seen,
                    one new frame per call in a rollout instead of To. The eval runner keeps one per wave.
RolloutState        what `Policy.reset()` / `Policy.select_action(obs, instruction)` keep: the observation
                    history (the first observation repeated To times, as the stream pads), the action queue
                    (the first Ta actions of each chunk, then a replan) and the frames' features.

When a frame is encoded (select_action): a frame is encoded on arrival exactly when the next replan will
read it (the queue holds fewer than To actions), so a call encodes at most one frame, a replan only the
newest, and frames that no chunk will read (Ta > To) are never encoded. The features are those of the
backbone, before any trainable layer, so reusing them is exact up to the float rounding of a different
backbone batch size (a frame alone instead of in a (B*To) batch).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable, Sequence
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from dit_policy.models.vision import VisionEncoder


class FrameFeatureCache:
    """{frame key: {camera: backbone tokens (P, C)}} for the frames of the latest call.

    `features(vision, images, keys)`: images {cam: (B, To, 3, h, w)}, keys[b][t] the key of frame t of sample b
    (equal keys = the same frame; keys must change when the frame does). Frames whose key is cached are not
    encoded again; the rest go through the backbone in one call. Only the latest call's keys are kept, so the
    cache holds at most B*To frames. `encoded` counts the frames this cache sent through the backbone.
    """

    def __init__(self) -> None:
        self._store: dict[Hashable, dict[str, torch.Tensor]] = {}
        self.encoded = 0

    def clear(self) -> None:
        self._store.clear()

    def __len__(self) -> int:
        return len(self._store)

    def features(self, vision: VisionEncoder, images: dict[str, torch.Tensor],
                 keys: Sequence[Sequence[Hashable]]) -> dict[str, torch.Tensor]:
        cams = [c for c in vision.cameras if c in images]
        if not cams:
            return {}
        b, to = images[cams[0]].shape[:2]
        if len(keys) != b or any(len(k) != to for k in keys):
            raise ValueError(f"frame keys must be [B={b}][To={to}], got {[len(k) for k in keys]}")
        new: dict[Hashable, tuple[int, int]] = {}
        for i, row in enumerate(keys):
            for t, key in enumerate(row):
                if key not in self._store and key not in new:
                    new[key] = (i, t)
        if new:
            idx = list(new.values())
            frames = {c: torch.stack([images[c][i, t] for i, t in idx]) for c in cams}  # (M, 3, h, w)
            feats = vision.frame_features(frames)  # {cam: (M, P, C)}
            for j, key in enumerate(new):
                self._store[key] = {c: feats[c][j] for c in cams}
            self.encoded += len(new)
        out = {c: torch.stack([torch.stack([self._store[k][c] for k in row]) for row in keys]) for c in cams}
        used = {k for row in keys for k in row}
        for key in [k for k in self._store if k not in used]:  # older frames never come back
            del self._store[key]
        return out  # {cam: (B, To, P, C)}


class RolloutState:
    """Observation history, action queue and frame features of one robot-loop rollout (see module doc)."""

    def __init__(self, obs_horizon: int, action_exec: int) -> None:
        self.obs_horizon, self.action_exec = obs_horizon, action_exec
        self.history: deque[dict] = deque(maxlen=obs_horizon)  # frames: {"state", "images", "features"}
        self.queue: deque[torch.Tensor] = deque()  # (B, A) actions left of the current chunk
        self.encoded = 0  # frames sent through the backbone

    def push(self, state: torch.Tensor, images: dict[str, torch.Tensor]) -> None:
        frame = {"state": state, "images": images, "features": None}
        if not self.history:  # the first observation fills the whole history (the stream pads the same way)
            self.history.extend([frame] * self.obs_horizon)
        else:
            self.history.append(frame)

    @property
    def needs_chunk(self) -> bool:
        return not self.queue

    @property
    def next_chunk_reads_newest(self) -> bool:
        """Whether the next chunk's history will hold the newest frame: it is planned now (empty queue) or
        after the fewer than To actions left."""
        return len(self.queue) < self.obs_horizon

    def encode_newest(self, vision: VisionEncoder | None) -> None:
        frame = self.history[-1]
        if vision is None or frame["features"] is not None or not frame["images"]:
            return
        imgs = {c: x for c, x in frame["images"].items() if c in vision.cameras}
        frame["features"] = vision.frame_features(imgs)  # {cam: (B, P, C)}
        self.encoded += next(iter(imgs.values())).shape[0] if imgs else 0

    def observation(self) -> dict:
        """The history as a predict_action_chunk observation: state (B, To, S), features {cam: (B, To, P, C)}
        for frames encoded (all of them after `encode_newest` ran where needed), else images."""
        frames = list(self.history)
        obs: dict = {"state": torch.stack([f["state"] for f in frames], dim=1)}  # (B, To, S)
        if frames[0]["images"]:
            if all(f["features"] is not None for f in frames):
                obs["features"] = {c: torch.stack([f["features"][c] for f in frames], dim=1)
                                   for c in frames[0]["features"]}  # {cam: (B, To, P, C)}
            else:
                obs["images"] = {c: torch.stack([f["images"][c] for f in frames], dim=1)
                                 for c in frames[0]["images"]}  # {cam: (B, To, 3, h, w)}
        return obs

    def enqueue(self, chunk: torch.Tensor) -> None:
        """Queue the first Ta actions of a chunk (B, H, A)."""
        self.queue.extend(chunk[:, : self.action_exec].unbind(dim=1))

    def pop(self) -> torch.Tensor:
        return self.queue.popleft()  # (B, A)
