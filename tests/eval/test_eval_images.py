"""Evaluation with cameras: a policy that sees images gets padded frame histories, episode videos are
written as playable mp4s and linked from the report, and state-only runs render nothing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dit_policy.config import DiTConfig, PolicyConfig
from dit_policy.data.normalize import Normalizer
from dit_policy.envs.metaworld_env import EMBODIMENT, MetaWorldBackend
from dit_policy.eval.expert import ExpertPolicy
from dit_policy.eval.report import format_markdown
from dit_policy.eval.runner import EnvPool, Episode, run_episodes
from dit_policy.eval.suites import evaluate
from dit_policy.models.policy import Policy
from dit_policy.models.vision import VisionConfig

HW = 32


pytestmark = pytest.mark.usefixtures("one_thread")


def _stats(dim: int) -> dict[str, list[float]]:
    return {
        "mean": [0.0] * dim,
        "std": [1.0] * dim,
        "min": [-1.0] * dim,
        "max": [1.0] * dim,
        "q01": [-1.0] * dim,
        "q99": [1.0] * dim,
    }


def _image_policy() -> Policy:
    s, a = int(EMBODIMENT["state_dim"]), int(EMBODIMENT["action_dim"])
    norm = Normalizer(EMBODIMENT["name"], {"state": _stats(s), "action": _stats(a)}, "mean_std", "min_max")
    cfg = PolicyConfig(
        dit=DiTConfig(size="tiny"),
        obs_horizon=2,
        action_horizon=4,
        action_exec=2,
        num_inference_steps=2,
        vision=VisionConfig(model="test_resnet", cameras=["corner2"], image_size=HW),
    )
    torch.manual_seed(0)
    return Policy(cfg, EMBODIMENT, norm)


@pytest.mark.slow
def test_image_policy_gets_padded_frame_history() -> None:
    policy = _image_policy()
    assert policy.cameras == ["corner2"] and policy.image_size == HW
    seen: list[dict[str, torch.Tensor]] = []
    predict = policy.predict_action_chunk

    def capture(obs: dict[str, Any], instruction: list[str], **kw: Any) -> torch.Tensor:
        seen.append({cam: x.clone() for cam, x in obs["images"].items()})
        return predict(obs, instruction, **kw)

    policy.predict_action_chunk = capture  # type: ignore[method-assign]
    results = run_episodes(
        policy, [Episode("reach-v3", 1_000_000, "reach the red goal")], workers=1, max_steps=8,
        backend=MetaWorldBackend(),
    )
    assert results[0].steps == 8 and results[0].frames is None
    assert len(seen) == 4  # ceil(8 / Ta)
    first = seen[0]["corner2"]
    assert set(seen[0]) == {"corner2"} and first.dtype == torch.uint8 and first.shape == (1, 2, 3, HW, HW)
    assert torch.equal(first[:, 0], first[:, 1]) and first.float().std() > 1  # padded with the reset frame
    assert all(s["corner2"].shape == (1, 2, 3, HW, HW) for s in seen)
    assert not all(torch.equal(s["corner2"][:, -1], first[:, -1]) for s in seen[1:])  # the arm moves


@pytest.mark.slow
def test_expert_videos_are_playable_and_linked(tmp_path: Path) -> None:
    import av

    report = evaluate(
        ExpertPolicy(),
        tasks=["reach-v3"],
        episodes_per_task=2,
        workers=1,
        out_dir=tmp_path,
        heldout=False,
        swap=False,
        progress=False,
        videos=1,
        video_size=64,
        max_steps=40,
    )
    paths = report["videos"]["reach-v3"]
    assert len(paths) == 1 and paths[0].startswith("videos/reach-v3__ep0__")
    ep = next(r for r in report["episodes"] if r["eval"] == "main")
    assert paths[0].endswith("__success.mp4" if ep["success"] else "__failure.mp4")
    with av.open(str(tmp_path / paths[0])) as container:
        assert container.streams.video[0].codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == ep["steps"] + 1 and frames[0].shape == (64, 64, 3)
    assert frames[0].std() > 1 and not np.array_equal(frames[0], frames[-1])
    assert len(list((tmp_path / "videos").iterdir())) == 1  # only the first episode of the task
    assert json.loads((tmp_path / "report.json").read_text())["videos"] == report["videos"]
    md = (tmp_path / "report.md").read_text()
    assert md == format_markdown(report) and f"]({paths[0]})" in md and "## Videos" in md


def test_state_only_replies_have_no_images() -> None:
    with EnvPool(workers=1, backend=MetaWorldBackend()) as pool:
        states, frames = pool._request("reset", [[(0, "reach-v3", 1_000_000, ())]])[0]
        assert states.shape == (1, 39) and frames is None
        _, _, frames = pool._request("step", [([0], np.zeros((1, 4), np.float32))])[0]
        assert frames is None
        states, frames = pool._request("reset", [[(0, "reach-v3", 1_000_000, (("corner2", 16),))]])[0]
        assert frames[0][("corner2", 16)].shape == (16, 16, 3)
        _, _, frames = pool._request("step", [([0], np.zeros((1, 4), np.float32))])[0]
        assert frames[0][("corner2", 16)].dtype == np.uint8
        # the same env reassigned without views stops rendering
        _, frames = pool._request("reset", [[(0, "reach-v3", 1_000_000, ())]])[0]
        assert frames is None


def test_failure_videos_replay_the_first_failed_episode_of_each_task(tmp_path: Path) -> None:
    class Still:  # holds still: every episode fails
        obs_horizon = action_horizon = action_exec = 1

        def predict_action_chunk(self, obs, instruction):
            return torch.zeros(obs["state"].shape[0], 1, 4)

    report = evaluate(Still(), tasks=["reach-v3", "drawer-open-v3"], episodes_per_task=2, workers=1,
                      out_dir=tmp_path, heldout=False, swap=False, progress=False, failure_videos=True,
                      video_size=64, max_steps=12)
    assert set(report["failure_videos"]) == {"reach-v3", "drawer-open-v3"} and report["mean_success"] == 0.0
    for task, path in report["failure_videos"].items():
        assert path.startswith(f"videos/failures/{task}__ep0__") and path.endswith("__failure.mp4")
        import av

        with av.open(str(tmp_path / path)) as container:
            assert sum(1 for _ in container.decode(video=0)) == 13  # the reset frame and 12 steps
    assert "## Failure videos" in (tmp_path / "report.md").read_text()
    with pytest.raises(ValueError, match="failure_videos needs out_dir"):
        evaluate(Still(), tasks=["reach-v3"], episodes_per_task=1, failure_videos=True, progress=False)
