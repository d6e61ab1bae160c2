"""Tests of dit_policy.models: DiT trunk (AdaLN-Zero, registry), encoders, the Policy (loss, inference, I/O)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml
from safetensors.torch import load_file, save_file

import dit_policy.models.dit as dit_mod
from dit_policy.config import DiTConfig, PolicyConfig
from dit_policy.data.normalize import Normalizer
from dit_policy.models.dit import DIT_PRESETS, DiT, DiTBlock, dit_dims, register_dit
from dit_policy.models.policy import Policy

S, A, TO = 5, 3, 2
EMB = {"name": "toy", "state_dim": S, "action_dim": A}
ACT_MIN = np.array([100.0, -50.0, 0.0])
ACT_MAX = np.array([110.0, -40.0, 0.5])


pytestmark = pytest.mark.usefixtures("one_thread")


def _stats(lo: np.ndarray, hi: np.ndarray) -> dict:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return {
        "mean": list((lo + hi) / 2),
        "std": list((hi - lo) / 4),
        "min": list(lo),
        "max": list(hi),
        "q01": list(lo + 0.01 * (hi - lo)),
        "q99": list(hi - 0.01 * (hi - lo)),
    }


def _normalizer(action_mode: str = "min_max") -> Normalizer:
    stats = {"state": _stats(np.full(S, -2.0), np.linspace(1.0, 3.0, S)), "action": _stats(ACT_MIN, ACT_MAX)}
    return Normalizer("toy", stats, "mean_std", action_mode)


def _cfg(type: str = "dit", horizon: int = 4, **kw) -> PolicyConfig:
    kw = {
        "obs_horizon": TO,
        "action_horizon": horizon,
        "action_exec": min(2, horizon),
        "num_inference_steps": 5,
        "mlp_hidden": 32,
        "mlp_layers": 2,
        "dit": DiTConfig(size="tiny"),
        **kw,
    }
    return PolicyConfig(type=type, **kw)


def _policy(type: str = "dit", horizon: int = 4, seed: int = 0, **kw) -> Policy:
    torch.manual_seed(seed)
    return Policy(_cfg(type, horizon, **kw), EMB, _normalizer())


@torch.no_grad()
def _perturb(module: torch.nn.Module, seed: int = 1, std: float = 0.1) -> None:
    """Move every parameter off its init (AdaLN-Zero makes the fresh trunk an identity map)."""
    g = torch.Generator().manual_seed(seed)
    for p in module.parameters():
        p.add_(torch.randn(p.shape, generator=g) * std)


def _batch(horizon: int = 4, b: int = 4, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(b, horizon, dtype=torch.bool)
    pad[0, horizon // 2 :] = True  # the first sample runs off its segment halfway through the chunk
    pad[1, horizon - 1 :] = True
    return {
        "obs": {"state": torch.randn(b, TO, S, generator=g)},
        "obs_is_pad": torch.zeros(b, TO, dtype=torch.bool),
        "action": torch.rand(b, horizon, A, generator=g) * 2 - 1,
        "action_is_pad": pad,
        "instruction": ["reach the goal", "close the drawer", "reach the goal", "press the button"][:b],
    }


# ---- DiT trunk ---------------------------------------------------------------------------------------------


def _trunk_inputs(b: int = 3, h: int = 4, d: int = 32, m: int = 6, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, h, d, generator=g)
    c = torch.randn(b, d, generator=g)
    ctx = torch.randn(b, m, d, generator=g)
    mask = torch.ones(b, m, dtype=torch.bool)
    mask[0, :3] = False
    mask[1, 4:] = False
    return x, c, ctx, mask


def test_dit_blocks_are_identity_at_init() -> None:
    torch.manual_seed(0)
    trunk = DiT(width=32, depth=3, heads=2, horizon=4)
    x, c, ctx, mask = _trunk_inputs()
    for block in trunk.blocks:
        assert (
            torch.count_nonzero(block.adaLN[-1].weight) == 0
            and torch.count_nonzero(block.adaLN[-1].bias) == 0
        )
        # exact: x + 0 * f(x), gates start at zero
        torch.testing.assert_close(block(x, c, ctx, mask), x, rtol=0, atol=0)
        torch.testing.assert_close(block(x, c, ctx, None), x, rtol=0, atol=0)
    # and the trunk is final_norm(x + pos), modulated by a zero shift/scale
    t = torch.tensor([0, 17, 99])
    expected = trunk.final_norm(x + trunk.pos)
    # exact: zero shift/scale: h * (1 + 0) + 0
    torch.testing.assert_close(trunk(x, t, c, ctx, mask), expected, rtol=0, atol=0)
    torch.testing.assert_close(expected, F.layer_norm(x + trunk.pos, (32,), eps=1e-6), rtol=1e-6, atol=1e-6)
    assert torch.count_nonzero(trunk.pos) > 0  # the position embedding is not zero-initialized


def test_dit_block_not_identity_once_modulated() -> None:
    torch.manual_seed(0)
    block = DiTBlock(32, 2)
    _perturb(block)
    x, c, ctx, mask = _trunk_inputs()
    assert not torch.allclose(block(x, c, ctx, mask), x)


def test_cross_attention_ignores_masked_context() -> None:
    torch.manual_seed(0)
    block = DiTBlock(32, 2)
    _perturb(block)
    x, c, ctx, mask = _trunk_inputs()
    out = block(x, c, ctx, mask)
    ctx2 = torch.where(mask[..., None], ctx, torch.randn_like(ctx) * 50)  # change only masked-out tokens
    torch.testing.assert_close(block(x, c, ctx2, mask), out, rtol=1e-5, atol=1e-5)
    ctx3 = ctx.clone()
    ctx3[2, 0] = torch.linspace(-3, 3, 32)  # an attended token matters
    assert not torch.allclose(block(x, c, ctx3, mask)[2], out[2])


def test_dit_trunk_shapes_and_horizon_slice() -> None:
    torch.manual_seed(0)
    trunk = DiT(width=32, depth=2, heads=2, horizon=8)
    _perturb(trunk)
    x, c, ctx, mask = _trunk_inputs(h=5)
    out = trunk(x, torch.tensor([1, 2, 3]), c, ctx, mask)
    assert out.shape == (3, 5, 32) and torch.isfinite(out).all()


def test_registry_rejects_duplicates_and_unknown_sizes(monkeypatch) -> None:
    assert {"tiny", "s", "b", "l"} <= set(DIT_PRESETS)
    with pytest.raises(ValueError, match="'tiny' is registered twice"):
        register_dit("tiny")(lambda: {"width": 8, "depth": 1, "heads": 1})
    assert DIT_PRESETS["tiny"]() == {"width": 32, "depth": 2, "heads": 2}  # untouched by the failed attempt

    monkeypatch.setattr(dit_mod, "DIT_PRESETS", DIT_PRESETS.copy())  # keep the real registry clean
    register_dit("unit-test")(lambda: {"width": 16, "depth": 1, "heads": 4})
    assert dit_dims("unit-test") == {"width": 16, "depth": 1, "heads": 4}
    with pytest.raises(ValueError, match="unit-test"):
        register_dit("unit-test")(lambda: {"width": 16, "depth": 1, "heads": 4})

    with pytest.raises(ValueError, match=r"unknown DiT size 'xl'.*tiny"):
        dit_dims("xl")
    with pytest.raises(ValueError, match="'xl'"):
        Policy(_cfg(dit=DiTConfig(size="xl")), EMB, _normalizer())


def test_dit_dims_overrides() -> None:
    assert dit_dims("tiny", depth=3) == {"width": 32, "depth": 3, "heads": 2}
    assert dit_dims("s", width=64, heads=8) == {"width": 64, "depth": 4, "heads": 8}
    with pytest.raises(ValueError, match="not divisible"):
        dit_dims("tiny", heads=3)


def test_policy_uses_dit_overrides() -> None:
    policy = _policy(dit=DiTConfig(size="tiny", width=48, depth=3, heads=4))
    assert len(policy.trunk.blocks) == 3 and policy.trunk.width == 48
    assert policy.trunk.blocks[0].attn.heads == 4


def test_mismatched_normalizer_rejected() -> None:
    norm = _normalizer()
    norm.embodiment = "other"
    with pytest.raises(ValueError, match="'other'.*'toy'"):
        Policy(_cfg(), EMB, norm)


# ---- training loss -----------------------------------------------------------------------------------------


def _nonzero_grad(p: torch.nn.Parameter) -> bool:
    return p.grad is not None and bool(torch.count_nonzero(p.grad))


def _step(policy: Policy, opt: torch.optim.Optimizer, batch: dict) -> torch.Tensor:
    opt.zero_grad(set_to_none=True)
    loss, metrics = policy(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert torch.equal(metrics["loss"], loss.detach())
    loss.backward()
    return loss


@pytest.mark.parametrize("horizon", [1, 6])
@pytest.mark.parametrize("type", ["dit", "mlp_bc"])
def test_forward_loss_and_gradients(type: str, horizon: int) -> None:
    policy = _policy(type, horizon)
    policy.train()
    batch = _batch(horizon)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-2)
    named = dict(policy.named_parameters())
    _step(policy, opt, batch)
    if type == "mlp_bc":
        missing = [n for n, p in named.items() if not _nonzero_grad(p)]
        assert missing == []  # every parameter reaches the loss (no dead weights for DDP)
        return
    # AdaLN-Zero + zero action_out: at step 0 only the output projection gets gradient ...
    adapter = policy.adapters["toy"]
    assert _nonzero_grad(adapter.action_out.weight) and _nonzero_grad(adapter.action_out.bias)
    assert not _nonzero_grad(policy.trunk.blocks[0].attn.q.weight)
    opt.step()
    # ... after one step the gradient reaches the trunk's modulation and the action input projection ...
    _step(policy, opt, batch)
    for block in policy.trunk.blocks:
        assert _nonzero_grad(block.adaLN[-1].weight)
    assert _nonzero_grad(policy.trunk.final_adaLN[-1].weight)
    assert _nonzero_grad(adapter.action_in.weight) and _nonzero_grad(policy.trunk.pos)
    opt.step()
    # ... and after two steps, every parameter (attention, encoders, language projections)
    _step(policy, opt, batch)
    missing = [n for n, p in named.items() if not _nonzero_grad(p)]
    if horizon == 1:
        # One action token: self-attention's softmax is over a single key, so it is constantly 1 and the
        # output does not depend on q (or k). Their gradient is exactly zero in math; float rounding may
        # leave a residue on some CPUs and not on others, so they are excluded here, not asserted either way.
        dead = {n for n in named if re.fullmatch(r"trunk\.blocks\.\d+\.attn\.q\.(weight|bias)", n)}
        assert dead and dead <= set(named)
        missing = [n for n in missing if n not in dead]
    assert missing == []


def test_loss_decreases_on_one_batch() -> None:
    policy = _policy("mlp_bc", 4)
    batch = _batch(4)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    first = _step(policy, opt, batch).item()
    for _ in range(30):
        opt.step()
        last = _step(policy, opt, batch).item()
    assert last < 0.5 * first


def _with_garbage_in_padding(batch: dict) -> dict:
    action = batch["action"].clone()
    action[batch["action_is_pad"]] = 1e3
    return {**batch, "action": action}


def test_mlp_bc_loss_ignores_padded_action_values() -> None:
    policy = _policy("mlp_bc", 4)
    _perturb(policy)  # the regression head never sees actions, so any weights will do
    batch = _batch(4)
    assert batch["action_is_pad"].any()
    loss, _ = policy(batch)
    loss2, _ = policy(_with_garbage_in_padding(batch))
    torch.testing.assert_close(loss2, loss, rtol=0, atol=0)  # same ops; masked terms are exact zeros


def _dit_loss_and_eps(policy: Policy, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Loss and the model output (B, H, A: epsilon or velocity) of one forward under a fixed noise draw."""
    seen: dict = {}
    hook = policy.adapters["toy"].action_out.register_forward_hook(lambda m, i, o: seen.update(eps=o))
    torch.manual_seed(5)
    loss, _ = policy(batch)
    hook.remove()
    return loss.detach(), seen["eps"].detach()


@pytest.mark.parametrize("objective", ["ddpm", "flow"])
def test_dit_padded_action_steps_do_not_reach_real_steps(monkeypatch, objective: str) -> None:
    """Padded steps are masked out of the trunk's self-attention: with trained-like weights, garbage in them
    leaves the loss and every real step's prediction unchanged (1e-5), and without the mask it would not."""
    policy = _policy("dit", 4, objective=objective)
    _perturb(policy)  # at init the zero output layer would hide any leak
    batch = _batch(4)
    pad = batch["action_is_pad"]
    assert pad.any() and (~pad).any()
    garbage = _with_garbage_in_padding(batch)
    loss, eps = _dit_loss_and_eps(policy, batch)
    loss_g, eps_g = _dit_loss_and_eps(policy, garbage)
    torch.testing.assert_close(loss_g, loss, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(eps_g[~pad], eps[~pad], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(eps_g[pad], eps[pad], atol=1e-3)  # the garbage did reach the padded steps

    # the same garbage with the trunk's pad mask switched off (all False) moves the real steps
    trunk_forward = policy.trunk.forward

    def unmasked(tokens, t, cond, ctx, ctx_mask=None, action_pad=None, *moe):
        assert action_pad is not None and torch.equal(action_pad, pad)  # the policy passes action_is_pad
        return trunk_forward(tokens, t, cond, ctx, ctx_mask, torch.zeros_like(action_pad), *moe)

    monkeypatch.setattr(policy.trunk, "forward", unmasked)
    _, eps_clean = _dit_loss_and_eps(policy, batch)
    _, eps_leak = _dit_loss_and_eps(policy, garbage)
    leak = (eps_leak - eps_clean)[~pad].abs().max().item()
    assert leak > 1e-3, leak  # so the check above could fail
    unpadded = ~pad.any(1)  # samples without padding see no mask either way
    torch.testing.assert_close(eps_clean[unpadded], eps[unpadded], rtol=1e-5, atol=1e-6)


def test_dit_trunk_action_pad_mask() -> None:
    torch.manual_seed(0)
    trunk = DiT(width=32, depth=2, heads=2, horizon=4)
    _perturb(trunk)
    x, c, ctx, mask = _trunk_inputs()
    t = torch.tensor([3, 40, 90])
    pad = torch.tensor([[False, False, True, True], [False, False, False, True], [True, True, True, True]])
    out = trunk(x, t, c, ctx, mask, pad)
    x2 = torch.where(pad[..., None], torch.randn_like(x) * 100, x)  # change only the padded tokens
    out2 = trunk(x2, t, c, ctx, mask, pad)
    real = ~pad
    torch.testing.assert_close(out2[real], out[real], rtol=1e-5, atol=1e-6)
    assert torch.isfinite(out).all() and torch.isfinite(out2).all()  # padded queries and the all-padded row
    # an all-padded sample is not masked at all (nothing to protect), the same as passing no mask for it
    torch.testing.assert_close(out[2], trunk(x, t, c, ctx, mask)[2], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(trunk(x2, t, c, ctx, mask)[real], out[real], atol=1e-3)  # unmasked: it leaks


def test_dit_loss_is_the_mean_error_over_valid_steps(monkeypatch) -> None:
    """With modulated (trained-like) weights the loss is exactly the masked mean of the epsilon errors."""
    policy = _policy("dit", 4)
    _perturb(policy)
    batch = _batch(4)
    seen: dict = {}
    add_noise = policy.diffusion.add_noise

    def record_noise(x0, generator=None):
        out = add_noise(x0, generator)  # (x_t, noise, t)
        seen["noise"] = out[1]
        return out

    monkeypatch.setattr(policy.diffusion, "add_noise", record_noise)
    hook = policy.adapters["toy"].action_out.register_forward_hook(lambda m, i, o: seen.update(pred=o))
    loss, _ = policy(batch)
    hook.remove()
    err = (seen["pred"] - seen["noise"]) ** 2  # (B, H, A)
    valid = ~batch["action_is_pad"]
    torch.testing.assert_close(loss, err[valid].mean(), rtol=1e-6, atol=1e-7)
    assert not torch.isclose(loss, err.mean())  # the padded steps' errors would change it


def test_lang_dropout_trains_null_instruction() -> None:
    policy = _policy("mlp_bc", 4, lang_dropout=0.5)
    policy.train()
    batch = {**_batch(4), "instruction": ["reach the goal"] * 4}
    torch.manual_seed(0)
    loss, _ = policy(batch)
    loss.backward()
    assert _nonzero_grad(policy.null_lang)


# ---- inference ---------------------------------------------------------------------------------------------


def _obs(b: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"state": torch.randn(b, TO, S, generator=g) * 2 + 1}


@pytest.mark.parametrize("perturbed", [False, True])
def test_predict_action_chunk_in_robot_units(perturbed: bool) -> None:
    policy = _policy("dit", 4)
    if perturbed:
        _perturb(policy)
    policy.train()
    out = policy.predict_action_chunk(
        _obs(), ["reach the goal"] * 3, generator=torch.Generator().manual_seed(0)
    )
    assert out.shape == (3, 4, A) and out.dtype == torch.float32 and torch.isfinite(out).all()
    assert policy.training  # the mode is restored
    # DDIM clips to [-1, 1] in normalized space, which min_max maps back onto the data's [min, max]
    lo, hi = torch.tensor(ACT_MIN, dtype=torch.float32), torch.tensor(ACT_MAX, dtype=torch.float32)
    assert (out >= lo - 1e-4).all() and (out <= hi + 1e-4).all()
    assert (out[..., 0] > 99).all()  # robot units, not normalized ones
    norm = policy.normalizer.action.normalize(out)
    assert norm.abs().max() <= 1 + 1e-5


def test_predict_mlp_bc_matches_manual_pipeline() -> None:
    policy = _policy("mlp_bc", 4)
    _perturb(policy)
    policy.eval()
    obs = _obs()
    instr = ["reach the goal", "close the drawer", "reach the goal"]
    out = policy.predict_action_chunk({"state": obs["state"].numpy()}, instr)  # numpy input works too
    with torch.no_grad():
        pooled = policy.encode(policy.normalizer.state.normalize(obs["state"]), instr).pooled
        head_out = policy.adapters["toy"].head_out
        expected = policy.normalizer.action.unnormalize(head_out(policy.head(pooled)).view(3, 4, A))
    torch.testing.assert_close(out, expected, rtol=1e-6, atol=1e-5)


def test_predict_is_deterministic_given_generator() -> None:
    policy = _policy("dit", 4)
    _perturb(policy)
    obs, instr = _obs(), ["reach the goal"] * 3
    a = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(7))
    b = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(7))
    c = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(8))
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # exact: the same call with the same seed
    assert not torch.equal(a, c)


def test_per_sample_generators_make_each_row_independent_of_its_batch() -> None:
    policy = _policy("dit", 4)
    _perturb(policy)
    obs, instr = _obs(), ["reach the goal", "open the drawer", "reach the goal"]

    def gens(*seeds):
        return [torch.Generator().manual_seed(s) for s in seeds]

    batch = policy.predict_action_chunk(obs, instr, generator=gens(1, 2, 3))  # (3, H, A)
    alone = policy.predict_action_chunk({"state": obs["state"][1:2]}, instr[1:2], generator=gens(2))
    torch.testing.assert_close(batch[1:2], alone, rtol=1e-5, atol=1e-6)  # row 1 as if it ran alone
    flipped = policy.predict_action_chunk({"state": obs["state"].flip(0)}, instr[::-1], generator=gens(3, 2, 1))
    torch.testing.assert_close(flipped.flip(0), batch, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(batch[0], policy.predict_action_chunk(
        {"state": obs["state"][:1]}, instr[:1], generator=gens(4)))  # another seed, another sample
    with pytest.raises(ValueError, match="2 generators for a batch of 3"):
        policy.predict_action_chunk(obs, instr, generator=gens(1, 2))


def test_predict_rejects_bad_inputs() -> None:
    policy = _policy("dit", 4)
    with pytest.raises(ValueError, match=r"expected \[B, 2, 5\]"):
        policy.predict_action_chunk({"state": torch.zeros(3, 1, S)}, ["x"] * 3)
    with pytest.raises(ValueError, match="2 instructions for a batch of 3"):
        policy.predict_action_chunk(_obs(), ["x"] * 2)


class _Counter:
    """Batch sizes of the forward calls of `module` (its first positional or `input_ids` argument)."""

    def __init__(self, module: torch.nn.Module):
        self.calls: list[int] = []
        self.handle = module.register_forward_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs, output) -> None:
        self.calls.append((args[0] if args else kwargs["input_ids"]).shape[0])


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("guided", [False, True])
def test_encodings_once_per_chunk(monkeypatch, guided: bool, fast: bool) -> None:
    kw = {"lang_dropout": 0.1, "guidance_scale": 2.0} if guided else {}
    policy = _policy("dit", 4, fast_inference=fast, **kw)
    _perturb(policy)
    # the trunk's time embedding runs once per denoising step on the plain path, once per chunk for all the
    # steps' times on the fast one; the cross-attention keys/values of the context once per step and block on
    # the plain path, once per chunk and block on the fast one
    state_enc, trunk = _Counter(policy.adapters["toy"].state_enc), _Counter(policy.trunk.t_proj)
    cross_kv = [_Counter(block.cross.kv) for block in policy.trunk.blocks]
    text_calls: list[int] = []
    encode = policy.text.encode

    def counting_encode(texts, **kw):
        text_calls.append(len(texts))
        return encode(texts, **kw)

    monkeypatch.setattr(policy.text, "encode", counting_encode)
    b, mult = 3, 2 if guided else 1
    policy.predict_action_chunk(_obs(b), ["reach the goal"] * b, generator=torch.Generator().manual_seed(0))
    assert state_enc.calls == [b * mult]
    assert text_calls == [b * mult]
    assert trunk.calls == ([b * mult * 5] if fast else [b * mult] * 5)  # num_inference_steps = 5
    assert all(c.calls == [b * mult] * (1 if fast else 5) for c in cross_kv)
    policy.num_inference_steps = 3
    policy.predict_action_chunk(_obs(b), ["reach the goal"] * b)
    assert len(state_enc.calls) == 2 and len(text_calls) == 2
    assert trunk.calls[-1:] == [b * mult * 3] if fast else len(trunk.calls) == 5 + 3


def test_guidance_runs_and_changes_the_chunk() -> None:
    policy = _policy("dit", 4, lang_dropout=0.2, guidance_scale=3.0)
    _perturb(policy)
    obs, instr = _obs(), ["reach the goal", "close the drawer", "press the button"]
    guided = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    assert guided.shape == (3, 4, A) and torch.isfinite(guided).all()
    policy.cfg.guidance_scale = 1.0
    plain = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(guided, plain)


def test_guidance_needs_lang_dropout() -> None:
    with pytest.raises(ValueError, match="guidance_scale"):
        _cfg("dit", 4, guidance_scale=2.0)
    policy = _policy("dit", 4)
    assert policy.null_lang is None  # no null instruction was trained
    policy.cfg.guidance_scale = 2.0  # e.g. set at eval time
    with pytest.raises(ValueError, match="lang_dropout"):
        policy.predict_action_chunk(_obs(), ["reach the goal"] * 3)
    with pytest.raises(ValueError, match="guidance_scale 1.5 needs a DiT policy trained with lang_dropout"):
        policy.guidance_scale = 1.5  # the setter dit-eval --guidance-scale uses refuses it up front
    policy.guidance_scale = 1.0
    assert policy.cfg.guidance_scale == 1.0
    guided = _policy("dit", 4, lang_dropout=0.2)
    guided.guidance_scale = 2.5
    assert guided.cfg.guidance_scale == 2.5


def test_text_encoder_caches_instructions() -> None:
    policy = _policy("dit", 4)
    text = policy.text
    calls = _Counter(text.model)
    try:
        a = "cache test: open the window"
        b = "cache test: close the window"
        tok, mask = text.encode([a, a, b])
        assert calls.calls == [2]  # one transformer pass over the two unique strings
        longest = int(mask.sum(1).max())
        assert tok.shape == (3, longest, text.dim) and mask.dtype == torch.bool
        assert longest <= policy.cfg.max_tokens and mask[:, -1].any()  # all-padding columns are dropped
        torch.testing.assert_close(tok[0], tok[1], rtol=0, atol=0)  # exact: one encoding, indexed twice
        tok2, mask2 = text.encode([b, a])
        assert calls.calls == [2]  # cached: no transformer pass
        torch.testing.assert_close(tok2[0], tok[2], rtol=0, atol=0)  # exact: served from the cache
        torch.testing.assert_close(tok2[1], tok[0], rtol=0, atol=0)
        assert torch.equal(mask2[1], mask[0])
        text.encode([b, "cache test: a third one"])
        assert calls.calls == [2, 1]
    finally:
        calls.handle.remove()
    # the cached rows are what the frozen transformer gives for the instruction
    enc = text.tokenizer(
        [a], padding="max_length", truncation=True, max_length=text.max_tokens, return_tensors="pt"
    )
    with torch.no_grad():
        direct = text.model(**enc).last_hidden_state
    torch.testing.assert_close(tok[0], direct[0, :longest], rtol=1e-5, atol=1e-5)
    assert torch.equal(mask[0], enc["attention_mask"][0, :longest].bool())
    assert not any(p.requires_grad for p in text.model.parameters())
    assert not any(k.startswith("text") for k in policy.state_dict())  # frozen encoder stays out of ckpts


# ---- persistence -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("type", ["dit", "mlp_bc"])
def test_save_load_exact(tmp_path: Path, type: str) -> None:
    policy = _policy(type, 4, lang_dropout=0.1)
    _perturb(policy)  # so that equality cannot come from a shared init seed
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = Policy.from_pretrained(tmp_path / "ckpt")
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys()
    for k in sd:
        torch.testing.assert_close(sd2[k], sd[k], rtol=0, atol=0, msg=k)  # exact: save -> load
    assert loaded.cfg == policy.cfg and loaded.embodiment == policy.embodiment
    assert loaded.normalizer.to_dict() == policy.normalizer.to_dict()
    assert not loaded.training
    obs, instr = _obs(), ["reach the goal"] * 3
    a = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b, a, rtol=0, atol=0)  # exact: save -> load, the same ops


def test_checkpoint_has_no_pickle(tmp_path: Path) -> None:
    _policy("dit", 4).save_pretrained(tmp_path / "ckpt")
    files = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert files == ["config.yaml", "model.safetensors", "normalization.json"]
    for p in (tmp_path / "ckpt").iterdir():
        assert not p.read_bytes().startswith(b"\x80")  # pickle protocol 2+ magic
    meta = yaml.safe_load((tmp_path / "ckpt" / "config.yaml").read_text())  # plain YAML, no python tags
    assert meta["policy"]["type"] == "dit" and meta["embodiments"] == [EMB]
    norms = json.loads((tmp_path / "ckpt" / "normalization.json").read_text())
    assert norms["toy"]["action_mode"] == "min_max"
    assert (
        load_file(str(tmp_path / "ckpt" / "model.safetensors")).keys()
        == _policy("dit", 4).state_dict().keys()
    )


def test_corrupt_weights_file(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    _policy("dit", 4).save_pretrained(ckpt)
    data = (ckpt / "model.safetensors").read_bytes()
    (ckpt / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"model\.safetensors"):
        Policy.from_pretrained(ckpt)


def test_missing_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere"):
        Policy.from_pretrained(tmp_path / "nowhere")
    ckpt = tmp_path / "ckpt"
    _policy("dit", 4).save_pretrained(ckpt)
    (ckpt / "normalization.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"normalization\.json"):
        Policy.from_pretrained(ckpt)


def test_corrupt_metadata(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    _policy("dit", 4).save_pretrained(ckpt)
    (ckpt / "normalization.json").write_text("{")
    with pytest.raises(ValueError, match="corrupt checkpoint metadata"):
        Policy.from_pretrained(ckpt)


def test_checkpoint_shape_mismatch_names_tensor(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    _policy("dit", 4).save_pretrained(ckpt)
    sd = load_file(str(ckpt / "model.safetensors"))
    key = "adapters.toy.action_out.weight"
    sd[key] = torch.zeros(A + 1, sd[key].shape[1])
    save_file(sd, str(ckpt / "model.safetensors"))
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        Policy.from_pretrained(ckpt)


def test_checkpoint_for_other_horizon_does_not_fit(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    _policy("dit", 4).save_pretrained(ckpt)
    meta = yaml.safe_load((ckpt / "config.yaml").read_text())
    meta["policy"]["action_horizon"] = 6
    (ckpt / "config.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(ValueError, match=r"trunk\.pos"):
        Policy.from_pretrained(ckpt)


def test_sentence_pooling_gives_sentence_transformers_embedding_as_one_context_token() -> None:
    from sentence_transformers import SentenceTransformer

    from dit_policy.models.encoders import TextEncoder, resolve_text_encoder

    texts = ["pick up the ketchup and place it in the basket", "put the ketchup bottle into the basket",
             "open the top drawer"]
    enc = TextEncoder("minilm", max_tokens=16, pooling="sentence")
    tokens, mask = enc.encode(texts)
    assert tokens.shape == (3, 1, enc.dim) and mask.all()
    reference = SentenceTransformer(resolve_text_encoder("minilm"), device="cpu").encode(texts, convert_to_tensor=True)
    torch.testing.assert_close(tokens[:, 0], reference.float(), rtol=1e-4, atol=1e-5)
    sim = tokens[:, 0] @ tokens[:, 0].T  # unit vectors: cosine similarity
    assert sim[0, 1] > sim[0, 2] + 0.2  # a paraphrase sits nearer than another task
    policy = _policy("dit", 4, text_pooling="sentence")
    assert policy.text.pooling == "sentence"
    loss, _ = policy(_batch(4))
    assert torch.isfinite(loss)
    assert policy.predict_action_chunk(_obs(), ["reach the goal"] * 3).shape == (3, 4, A)
    with pytest.raises(ValueError, match="text pooling"):
        TextEncoder("minilm", pooling="cls")
