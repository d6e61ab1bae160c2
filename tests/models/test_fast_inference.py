"""The fast inference path (dit_policy.models.fast), per-frame vision feature reuse (FrameFeatureCache) and the
robot-loop API (Policy.reset / select_action)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dit_policy.config import DiTConfig, MoEConfig, PolicyConfig
from dit_policy.data.normalize import Normalizer
from dit_policy.models.policy import Policy
from dit_policy.models.rollout import FrameFeatureCache
from dit_policy.models.vision import VisionConfig

pytestmark = pytest.mark.usefixtures("one_thread")
S, A, TO, HW = 5, 3, 2, 32
EMB = {"name": "toy", "state_dim": S, "action_dim": A}
TOL = 1e-5  # the fast path runs the plain path's ops on the same shapes: float rounding at most


def _normalizer() -> Normalizer:
    lo, hi = np.full(S, -2.0), np.linspace(1.0, 3.0, S)
    alo, ahi = np.array([100.0, -50.0, 0.0]), np.array([110.0, -40.0, 0.5])

    def stats(a, b):
        return {"mean": list((a + b) / 2), "std": list((b - a) / 4), "min": list(a), "max": list(b),
                "q01": list(a + 0.01 * (b - a)), "q99": list(b - 0.01 * (b - a))}

    return Normalizer("toy", {"state": stats(lo, hi), "action": stats(alo, ahi)}, "mean_std", "min_max")


def _policy(seed: int = 0, cameras: tuple[str, ...] = (), action_exec: int = 2, horizon: int = 4,
            **kw) -> Policy:
    torch.manual_seed(seed)
    vision = VisionConfig(model="test_vit", cameras=list(cameras), image_size=HW, freeze="all") if cameras \
        else VisionConfig()
    cfg = PolicyConfig(obs_horizon=TO, action_horizon=horizon, action_exec=action_exec, num_inference_steps=5,
                       dit=kw.pop("dit", DiTConfig(size="tiny")), vision=vision, **kw)
    policy = Policy(cfg, EMB, _normalizer())
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():  # off the AdaLN-Zero init, which would make every prediction 0
        for name, p in policy.named_parameters():
            if not name.startswith("vision.backbones"):
                p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return policy.eval()


def _obs(b: int, cameras: tuple[str, ...] = (), seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {"state": torch.randn(b, TO, S, generator=g) * 2 + 1}
    if cameras:
        obs["images"] = {c: torch.randint(0, 256, (b, TO, 3, HW, HW), generator=g, dtype=torch.uint8)
                         for c in cameras}
    return obs


class _FrameCounter:
    """Frames through the backbone: the batch size of each of its forward calls."""

    def __init__(self, module: torch.nn.Module):
        self.calls: list[int] = []
        module.register_forward_hook(lambda m, args, out: self.calls.append(args[0].shape[0]))


CASES = {
    "ddpm": {},
    "flow": {"objective": "flow"},
    "guided": {"lang_dropout": 0.2, "guidance_scale": 2.5},
    "moe_noise": {"dit": DiTConfig(size="tiny", moe=MoEConfig(experts=3, top_k=1, every=1, router="noise"))},
    "moe_token": {"dit": DiTConfig(size="tiny", moe=MoEConfig(experts=3, top_k=2, every=2, router="token"))},
    "images": {"cameras": ("front", "wrist")},
}


@pytest.mark.parametrize("case", list(CASES))
def test_fast_path_equals_plain_path(case: str) -> None:
    kw = dict(CASES[case])
    cams = kw.get("cameras", ())
    policy = _policy(**kw)
    obs, instr = _obs(3, cams), ["reach the goal", "open the drawer", "reach the goal"]
    plain = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(4), fast=False)
    fast = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(4), fast=True)
    other = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(5), fast=True)
    norm = policy.normalizer.action
    # compare in normalized units (robot units scale the actions by up to 5 here)
    torch.testing.assert_close(norm.normalize(fast), norm.normalize(plain), rtol=0, atol=TOL)
    assert (norm.normalize(other) - norm.normalize(plain)).abs().max() > 1e-3  # the comparison can fail


def test_fast_path_keeps_the_training_mode_and_is_default() -> None:
    policy = _policy()
    assert policy.cfg.fast_inference
    policy.train()
    policy.predict_action_chunk(_obs(2), ["go", "go"])
    assert policy.training and policy.trunk.training
    policy.eval()
    policy.predict_action_chunk(_obs(2), ["go", "go"])
    assert not policy.training and not policy.trunk.blocks[0].training


def test_features_replace_images_exactly_in_the_encoder() -> None:
    policy = _policy(cameras=("front", "wrist"))
    obs = _obs(2, ("front", "wrist"))
    with torch.no_grad():
        frames = {c: x.flatten(0, 1) for c, x in obs["images"].items()}  # (B*To, 3, h, w)
        feats = {c: f.unflatten(0, (2, TO)) for c, f in policy.vision.frame_features(frames).items()}
        tok_img, pool_img = policy.vision(obs["images"])
        tok_feat, pool_feat = policy.vision(features=feats)
    torch.testing.assert_close(tok_feat, tok_img, rtol=0, atol=1e-5)
    torch.testing.assert_close(pool_feat, pool_img, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="features lack camera"):
        policy.vision(features={"front": feats["front"]})


def test_feature_cache_encodes_only_new_frames_and_matches_uncached() -> None:
    cams = ("front",)
    policy = _policy(cameras=cams)
    counter = _FrameCounter(policy.vision.backbones["shared"])
    cache = FrameFeatureCache()
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (6, 2, 3, HW, HW), generator=g, dtype=torch.uint8)  # 6 steps, 2 episodes
    state = torch.randn(2, TO, S, generator=g)
    for step in range(6):
        idx = [max(0, step - TO + 1 + j) for j in range(TO)]  # the history's frames, padded at the start
        obs = {"state": state, "images": {"front": frames[idx].transpose(0, 1)}}  # (B, To, 3, h, w)
        keys = [[(ep, i) for i in idx] for ep in range(2)]
        before = len(counter.calls)
        cached = policy.predict_action_chunk(obs, ["go"] * 2, generator=torch.Generator().manual_seed(step),
                                             frame_keys=keys, feature_cache=cache)
        plain = policy.predict_action_chunk(obs, ["go"] * 2, generator=torch.Generator().manual_seed(step),
                                            fast=False)
        # one backbone call per chunk with the cache: 1 new frame per episode (the first call: frame 0 only)
        assert counter.calls[before] == 2 and len(counter.calls) == before + 2  # + the uncached call's
        assert counter.calls[before + 1] == 2 * TO
        norm = policy.normalizer.action
        torch.testing.assert_close(norm.normalize(cached), norm.normalize(plain), rtol=0, atol=1e-4)
        assert len(cache) == 2 * len(set(idx))  # only the latest call's frames are kept
    assert cache.encoded == 2 * 6


def _manual_rollout(policy: Policy, states: torch.Tensor, images: torch.Tensor | None, seed: int) -> list:
    """Reference for select_action: the padded history by hand, one predict_action_chunk per Ta steps, the
    plain path, no feature reuse."""
    gen = torch.Generator().manual_seed(seed)
    out, queue = [], []
    for t in range(len(states)):
        idx = [max(0, t - TO + 1 + j) for j in range(TO)]
        if not queue:
            obs = {"state": states[idx].transpose(0, 1)}  # (B, To, S)
            if images is not None:
                obs["images"] = {"front": images[idx].transpose(0, 1)}
            chunk = policy.predict_action_chunk(obs, ["go"], generator=gen, fast=False)
            queue = list(chunk[:, : policy.action_exec].unbind(1))
        out.append(queue.pop(0))
    return out


@pytest.mark.parametrize("action_exec", [1, 3])
def test_select_action_keeps_history_and_queue_across_reset(action_exec: int) -> None:
    cams = ("front",)
    policy = _policy(cameras=cams, action_exec=action_exec)
    counter = _FrameCounter(policy.vision.backbones["shared"])
    g = torch.Generator().manual_seed(1)
    episodes = []
    for _ in range(2):
        steps = 7
        episodes.append((torch.randn(steps, 1, S, generator=g) * 2 + 1,
                         torch.randint(0, 256, (steps, 1, 3, HW, HW), generator=g, dtype=torch.uint8)))
    for e, (states, images) in enumerate(episodes):  # the second episode after reset() starts afresh
        policy.reset(generator=torch.Generator().manual_seed(10 + e))
        got, per_call = [], []
        for t in range(len(states)):
            before = sum(counter.calls)
            got.append(policy.select_action({"state": states[t], "images": {"front": images[t]}}, "go"))
            per_call.append(sum(counter.calls) - before)
        want = _manual_rollout(policy, states, images, 10 + e)
        norm = policy.normalizer.action
        for t, (a, b) in enumerate(zip(got, want)):
            assert a.shape == (1, A)
            torch.testing.assert_close(norm.normalize(a), norm.normalize(b), rtol=0, atol=1e-4, msg=f"step {t}")
        # each frame goes through the backbone at most once, and only if a chunk reads it: with Ta=1 every
        # frame (one per call); with Ta=3 > To=2 the frames of the steps just before and at each replan
        expected = [1] * len(states) if action_exec == 1 else [1, 0, 1, 1, 0, 1, 1]
        assert per_call == expected
    # a reset in the middle of a chunk drops its queue and history: the next action is a fresh chunk's first
    policy.reset(generator=torch.Generator().manual_seed(10))
    states, images = episodes[0]
    first = policy.select_action({"state": states[0], "images": {"front": images[0]}}, "go")
    policy.select_action({"state": states[3], "images": {"front": images[3]}}, "go")
    policy.reset(generator=torch.Generator().manual_seed(10))
    again = policy.select_action({"state": states[0], "images": {"front": images[0]}}, "go")
    torch.testing.assert_close(again, first, rtol=0, atol=0)  # exact: the same calls after the same reset and seed


def test_select_action_state_only_batch() -> None:
    policy = _policy(action_exec=2)
    g = torch.Generator().manual_seed(0)
    states = torch.randn(5, 3, S, generator=g)
    policy.reset(generator=torch.Generator().manual_seed(0))
    got = [policy.select_action({"state": states[t]}, ["go"] * 3) for t in range(5)]
    gen = torch.Generator().manual_seed(0)
    for t in (0, 2, 4):  # replans every Ta = 2 steps
        idx = [max(0, t - TO + 1 + j) for j in range(TO)]
        chunk = policy.predict_action_chunk({"state": states[idx].transpose(0, 1)}, ["go"] * 3, generator=gen)
        for k in range(min(2, 5 - t)):
            torch.testing.assert_close(got[t + k], chunk[:, k], rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="must be \\(B, S\\)"):
        policy.select_action({"state": states[:, :, None]}, "go")


def test_action_exec_set_at_test_time_changes_how_often_select_action_replans() -> None:
    """`dit-eval --action-exec K` sets policy.action_exec: the next rollout replans every K steps."""
    policy = _policy(action_exec=2)  # action_horizon 4
    policy.action_exec = 3
    g = torch.Generator().manual_seed(2)
    states = torch.randn(7, 1, S, generator=g) * 2 + 1
    policy.reset(generator=torch.Generator().manual_seed(5))
    calls = []
    real = policy.predict_action_chunk
    policy.predict_action_chunk = lambda *a, **k: calls.append(1) or real(*a, **k)
    got = [policy.select_action({"state": states[t]}, "go") for t in range(7)]
    del policy.predict_action_chunk
    assert len(calls) == 3  # steps 0, 3 and 6
    want = _manual_rollout(policy, states, None, 5)
    norm = policy.normalizer.action
    for t, (a, b) in enumerate(zip(got, want)):
        torch.testing.assert_close(norm.normalize(a), norm.normalize(b), rtol=0, atol=1e-4, msg=f"step {t}")
    for bad in (0, 5):
        with pytest.raises(ValueError, match="action_exec must be in \\[1, action_horizon=4\\]"):
            policy.action_exec = bad
    assert policy.action_exec == 3


@pytest.mark.slow  # torch.compile of the whole chunk: tens of seconds on a CPU
def test_compiled_fast_path_equals_plain_path_and_compiles_once_for_any_instruction() -> None:
    """policy.compile_inference: the K steps of a chunk as one compiled graph, equal to the plain path; the
    instruction tokens are padded to max_tokens, so instructions of other lengths reuse the same graph."""
    from torch._dynamo.utils import counters

    torch.compiler.reset()
    counters.clear()
    policy = _policy(compile_inference=True)
    obs = _obs(2)
    for instr in (["go", "go"], ["open the top drawer of the cabinet", "go"]):
        plain = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(4), fast=False)
        fast = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(4))
        norm = policy.normalizer.action
        torch.testing.assert_close(norm.normalize(fast), norm.normalize(plain), rtol=0, atol=1e-4)
        assert counters["stats"]["unique_graphs"] == 1  # the same graph for both instruction lengths
    other = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(5))
    assert (other - fast).abs().max() > 1e-2  # the comparison can fail


@pytest.mark.slow  # torch.compile of a (tiny) ViT with frozen weights: ~10 s
def test_compiled_frozen_backbone_equals_eager_and_follows_weight_changes() -> None:
    """policy.vision.compile: gradient-free backbone calls run a compiled graph with the weights frozen in as
    constants; it equals the eager backbone, and a weight change compiles again instead of going stale."""
    cams = ("cam",)
    policy = _policy(cameras=cams)
    policy.vision.cfg.compile = True
    frames = {"cam": torch.randint(0, 256, (3, 3, HW, HW), dtype=torch.uint8)}
    backbone = policy.vision.backbones["shared"]

    def eager() -> torch.Tensor:
        policy.vision.cfg.compile = False
        out = policy.vision.frame_features(frames)["cam"]
        policy.vision.cfg.compile = True
        return out

    with torch.no_grad():
        got = policy.vision.frame_features(frames)["cam"]
        assert policy.vision._compiled, "the no-grad call did not go through the compiled backbone"
        torch.testing.assert_close(got, eager(), rtol=0, atol=1e-4)
        for p in backbone.parameters():
            p.mul_(1.3)  # every weight, in place
        changed = policy.vision.frame_features(frames)["cam"]
        torch.testing.assert_close(changed, eager(), rtol=0, atol=1e-4)
        assert (changed - got).abs().max() > 1e-2  # the new weights are used, not the frozen old ones
        import copy

        twin = copy.deepcopy(policy.vision)
        assert not twin._compiled  # a copy never runs the original's frozen graph
    with pytest.raises(ValueError, match="policy.vision.compile"):
        VisionConfig(model="test_vit", cameras=["cam"], freeze="none", compile=True)


@pytest.mark.slow  # one MetaWorld env worker (~10 s)
def test_runner_reuses_each_episodes_frames_through_stable_keys() -> None:
    from dit_policy.envs.metaworld_env import EMBODIMENT, MetaWorldBackend
    from dit_policy.eval.runner import Episode, run_episodes

    s, a = int(EMBODIMENT["state_dim"]), int(EMBODIMENT["action_dim"])
    stats = {"mean": [0.0], "std": [1.0], "min": [-1.0], "max": [1.0], "q01": [-1.0], "q99": [1.0]}
    norm = Normalizer(EMBODIMENT["name"], {"state": {k: v * s for k, v in stats.items()},
                                           "action": {k: v * a for k, v in stats.items()}}, "mean_std", "min_max")
    cfg = PolicyConfig(dit=DiTConfig(size="tiny"), obs_horizon=2, action_horizon=2, action_exec=1,
                       num_inference_steps=2, vision=VisionConfig(model="test_vit", cameras=["corner2"],
                                                                  image_size=HW, freeze="all"))
    torch.manual_seed(0)
    policy = Policy(cfg, EMBODIMENT, norm).eval()
    counter = _FrameCounter(policy.vision.backbones["shared"])
    seen: dict = {}  # frame key -> its pixels
    predict = policy.predict_action_chunk

    def capture(obs, instruction, embodiment=None, generator=None, *, frame_keys=None, feature_cache=None):
        assert frame_keys is not None and feature_cache is not None
        for row, keys in zip(obs["images"]["corner2"], frame_keys):
            for frame, key in zip(row, keys):
                if key in seen:  # a key always names the same frame
                    assert torch.equal(seen[key], frame), key
                seen[key] = frame.clone()
        return predict(obs, instruction, embodiment, generator, frame_keys=frame_keys, feature_cache=feature_cache)

    policy.predict_action_chunk = capture  # type: ignore[method-assign]
    eps = [Episode("reach-v3", 1_000_000, "reach the red goal"), Episode("reach-v3", 1_000_001, "reach it")]
    results = run_episodes(policy, eps, workers=1, max_steps=5, backend=MetaWorldBackend())
    assert [r.steps for r in results] == [5, 5]
    assert sorted(seen) == [(i, t) for i in range(2) for t in range(5)]  # (slot, env step) of every frame
    assert len(set(map(bytes, (f.numpy().tobytes() for f in seen.values())))) == 10  # distinct frames
    assert sum(counter.calls) == 10 and all(c == 2 for c in counter.calls)  # each frame encoded once


def test_fast_path_follows_weight_changes() -> None:
    """The fast path's transposed weight copies are renewed when a weight changes in place (an optimizer step,
    load_state_dict): after the change it equals the plain path on the new weights, not the old result."""
    policy = _policy()
    obs, instr = _obs(2), ["reach the goal"] * 2

    def chunk(fast: bool) -> torch.Tensor:
        return policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(3), fast=fast)

    before = chunk(True)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.startswith("trunk.blocks.0.") and p.ndim == 2:
                p.mul_(1.5)  # every Linear weight of the first block: adaLN, q|kv (fused), proj, cross, fc1/fc2
    after_fast, after_plain = chunk(True), chunk(False)
    torch.testing.assert_close(after_fast, after_plain, rtol=0, atol=TOL * 100)  # robot units: actions ~100
    assert (after_fast - before).abs().max() > 1e-2
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    with torch.no_grad():
        policy.trunk.blocks[1].mlp.fc2.weight.zero_()
    policy.load_state_dict(state)  # copies in place: the cache sees the versions move
    torch.testing.assert_close(chunk(True), after_plain, rtol=0, atol=TOL * 100)


def test_bf16_backbone_is_close_and_checked() -> None:
    """policy.vision.backbone_dtype=bf16 runs a frozen backbone under bf16 autocast: float32 tokens close to
    fp32's (bf16 has an 8-bit mantissa: ~1e-2 relative), and only a frozen backbone may use it."""
    cams = ("cam",)
    fp32 = _policy(cameras=cams)
    bf16 = _policy(cameras=cams)
    bf16.vision.cfg.backbone_dtype = "bf16"
    frames = {"cam": torch.randint(0, 256, (3, 3, HW, HW), dtype=torch.uint8)}
    a, b = fp32.vision.frame_features(frames)["cam"], bf16.vision.frame_features(frames)["cam"]
    assert b.dtype == torch.float32 and b.shape == a.shape
    rel = ((a - b).norm() / a.norm()).item()
    assert 1e-6 < rel < 5e-2, rel  # really ran in bf16, and stayed close
    with pytest.raises(ValueError, match="policy.vision.backbone_dtype"):
        VisionConfig(model="test_vit", cameras=["cam"], freeze="none", backbone_dtype="bf16")
    with pytest.raises(ValueError, match="policy.vision.backbone_dtype"):
        VisionConfig(model="test_vit", cameras=["cam"], freeze="all", backbone_dtype="fp16")
