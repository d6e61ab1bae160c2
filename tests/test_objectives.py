"""The objective seam (policy.objective = ddpm | flow): registry and config, ddpm unchanged against diffusers,
rectified flow's noising, t densities and Euler sampler, guidance, and the train -> save -> load round trip."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
import yaml
from diffusers import DDIMScheduler, DDPMScheduler, FlowMatchEulerDiscreteScheduler

from dit_policy.config import ConfigError, FlowConfig, load_config
from dit_policy.diffusion import DDPM, OBJECTIVES, RectifiedFlow, build_objective, register_objective
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import train
from tests.conftest import REPO
from tests.models.test_models import A, _batch, _obs, _perturb, _policy

pytestmark = pytest.mark.usefixtures("one_thread")
DEBUG = REPO / "configs" / "debug.yaml"
INSTR = ["reach the goal", "close the drawer", "press the button"]


# ---- registry and config -------------------------------------------------------------------------------

def test_registry_builds_by_name_and_rejects_duplicates() -> None:
    assert set(OBJECTIVES) >= {"ddpm", "flow"}
    cfg = SimpleNamespace(objective="flow", num_train_timesteps=50, num_inference_steps=3, beta_schedule="linear",
                          flow=FlowConfig(t_density="logit_normal", logit_mean=0.5, logit_std=2.0))
    obj = build_objective(cfg)
    assert isinstance(obj, RectifiedFlow) and obj.prediction == "velocity"
    assert (obj.time_scale, obj.num_inference_steps, obj.t_density, obj.logit_mean, obj.logit_std) == (
        50.0, 3, "logit_normal", 0.5, 2.0)
    ddpm = build_objective(SimpleNamespace(**{**vars(cfg), "objective": "ddpm"}))
    assert isinstance(ddpm, DDPM) and ddpm.num_train_timesteps == 50 and ddpm.prediction == "epsilon"
    with pytest.raises(ValueError, match="'ddpm' is registered twice"):
        register_objective("ddpm")(lambda c: ddpm)
    with pytest.raises(ValueError, match="unknown objective 'edm'"):
        build_objective(SimpleNamespace(**{**vars(cfg), "objective": "edm"}))


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["policy.objective=edm"], "policy.objective"),
        (["policy.objective=flow", "policy.flow.t_density=gaussian"], "policy.flow.t_density"),
        (["policy.objective=flow", "policy.flow.beta_alpha=0"], "policy.flow.beta_alpha"),
        (["policy.objective=flow", "policy.flow.beta_beta=-1"], "policy.flow.beta_beta"),
        (["policy.objective=flow", "policy.flow.logit_std=0"], "policy.flow.logit_std"),
        (["policy.objective=flow", "policy.num_inference_steps=0"], "policy.num_inference_steps"),
        (["policy.num_inference_steps=101"], "policy.num_inference_steps"),  # ddpm: at most the train steps
    ],
)
def test_bad_objective_settings_name_the_key(overrides: list[str], key: str) -> None:
    with pytest.raises(ConfigError, match=f"'{key}'"):
        load_config(DEBUG, overrides)


def test_objective_defaults_and_flow_step_bound() -> None:
    cfg = load_config(DEBUG)
    assert cfg.policy.objective == "ddpm"  # the default job is unchanged
    assert (cfg.policy.flow.t_density, cfg.policy.flow.beta_alpha, cfg.policy.flow.beta_beta) == ("beta", 1.5, 1.0)
    # flow integrates continuous t: more Euler steps than DDPM's training timesteps is fine
    assert load_config(DEBUG, ["policy.objective=flow", "policy.num_inference_steps=200"]).policy.num_inference_steps == 200


# ---- ddpm: the pre-seam numerics, against diffusers' schedulers used directly --------------------------

def _diffusers_schedulers():
    common = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, clip_sample_range=1.0,
                  prediction_type="epsilon")
    return DDPMScheduler(**common), DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)


def test_ddpm_loss_equals_diffusers_ddpm_with_the_same_draws() -> None:
    policy = _policy("dit", 4)
    _perturb(policy)
    batch = _batch(4)
    torch.manual_seed(7)
    loss, _ = policy(batch)
    # the same global-RNG draws in the same order: noise, then timesteps; noised by diffusers directly
    torch.manual_seed(7)
    action = batch["action"]
    noise = torch.randn(action.shape, dtype=action.dtype)
    t = torch.randint(0, 100, (action.shape[0],))
    x_t = _diffusers_schedulers()[0].add_noise(action, noise, t)
    c = policy.encode(batch["obs"]["state"], batch["instruction"])
    pred = policy._predict(x_t, t, c, batch["action_is_pad"])[0]  # padded: masked
    valid = (~batch["action_is_pad"]).to(pred.dtype)[..., None].expand_as(pred)
    expected = ((pred - noise) ** 2 * valid).sum() / valid.sum()
    # exact: the same draws through the same ops (diffusers add_noise, _predict)
    torch.testing.assert_close(loss, expected, rtol=0, atol=0)


def _diffusers_ddim_chunk(policy, obs, t_shift: int = 0, clip_sample: bool = True) -> torch.Tensor:
    """The chunk from diffusers' DDIM step over policy._predict, with optional bugs: the model told a timestep
    `t_shift` off the scheduler's, or x0 left unclipped."""
    state = policy.normalizer.state.normalize(torch.as_tensor(obs["state"], dtype=torch.float32))
    c = policy.encode(state, INSTR, torch.zeros(3, dtype=torch.long))
    sched = _diffusers_schedulers()[1]
    if not clip_sample:
        sched = DDIMScheduler.from_config(sched.config, clip_sample=False)
    sched.set_timesteps(5)
    x = torch.randn((3, 4, A), generator=torch.Generator().manual_seed(3))
    for t in sched.timesteps:
        t_model = torch.full((3,), int(t) + t_shift, dtype=torch.long)
        eps = policy._predict(x, t_model, c)[0]
        x = sched.step(eps, t, x).prev_sample
    return policy.normalizer.action.unnormalize(x)


def test_ddpm_chunk_equals_a_diffusers_ddim_loop() -> None:
    policy = _policy("dit", 4)
    _perturb(policy)
    obs = _obs()
    chunk = policy.predict_action_chunk(obs, INSTR, generator=torch.Generator().manual_seed(3))
    # Not bit-exact: predict_action_chunk runs the fast path (models/fast.py: DDIM coefficients planned once,
    # every step's time conditioning in one matmul), the reference diffusers' step on policy._predict. The sums
    # round differently by CPU (measured on an AMD EPYC: 13 of 36 elements off, by up to 7.6e-6).
    tol = dict(rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(chunk, _diffusers_ddim_chunk(policy, obs), **tol)
    # ... and the tolerance still catches what this test is for: a timestep off by one, x0 not clipped
    for bug in (dict(t_shift=1), dict(t_shift=-1), dict(clip_sample=False)):
        wrong = _diffusers_ddim_chunk(policy, obs, **bug)
        assert not torch.allclose(chunk, wrong, **tol), bug


# ---- flow: noising, t densities, sampler ---------------------------------------------------------------

def test_flow_add_noise_is_the_straight_path() -> None:
    flow = RectifiedFlow(time_scale=100, t_density="uniform")
    x0 = torch.rand(64, 6, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    x_t, target, t_model = flow.add_noise(x0, generator=torch.Generator().manual_seed(1))
    assert x_t.shape == target.shape == x0.shape and t_model.shape == (64,)
    assert t_model.dtype == torch.float32 and 0 <= float(t_model.min()) and float(t_model.max()) <= 100
    assert len(set(t_model.tolist())) == 64  # continuous times
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))  # drawn first, then t
    torch.testing.assert_close(target, noise - x0, rtol=0, atol=1e-6)  # the velocity eps - a
    t = (t_model / 100)[:, None, None]
    torch.testing.assert_close(x_t, (1 - t) * x0 + t * noise, rtol=0, atol=1e-6)
    again = flow.add_noise(x0, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(a, b) for a, b in zip(again, (x_t, target, t_model)))


def _beta_mean(a: float, b: float) -> float:
    return a / (a + b)


@pytest.mark.parametrize(
    ("density", "kw", "mean", "p_noisy_half"),
    [
        ("uniform", {}, 0.5, 0.5),
        # pi0: density 1.5 sqrt(t) on [0, 1] (t = 1 is noise): mean 0.6, P(t > 1/2) = 1 - 0.5^1.5
        ("beta", {"beta_alpha": 1.5, "beta_beta": 1.0}, 0.6, 1 - 0.5 ** 1.5),
        ("beta", {"beta_alpha": 2.0, "beta_beta": 5.0}, _beta_mean(2, 5), None),
        # logit-normal: P(t > 1/2) = P(N(m, s^2) > 0) = Phi(m / s)
        ("logit_normal", {"logit_mean": 0.8, "logit_std": 0.5}, None, 0.5 * (1 + math.erf(0.8 / 0.5 / 2**0.5))),
    ],
)
def test_flow_t_densities_have_the_intended_shape(density: str, kw: dict, mean, p_noisy_half) -> None:
    flow = RectifiedFlow(time_scale=100, t_density=density, **kw)
    n = 40000
    t = flow.sample_t(n, generator=torch.Generator().manual_seed(0)).double()
    assert float(t.min()) >= 0 and float(t.max()) <= 1
    # standard errors are <= 0.5 / sqrt(n) = 0.0025; the tolerance is four of them
    if mean is not None:
        assert abs(float(t.mean()) - mean) < 0.01
    if p_noisy_half is not None:
        assert abs(float((t > 0.5).double().mean()) - p_noisy_half) < 0.01
    if density == "logit_normal":  # logit(t) is N(m, s^2)
        z = torch.logit(t)
        assert abs(float(z.mean()) - 0.8) < 0.02 and abs(float(z.std()) - 0.5) < 0.02
    # what training sees: the same times, scaled for the trunk, after the noise draw
    _, _, t_model = flow.add_noise(torch.zeros(n, 1, 1), generator=torch.Generator().manual_seed(0))
    if mean is not None:
        assert abs(float(t_model.double().mean()) / 100 - mean) < 0.01


def _velocity_field(calls: list[float] | None = None):
    """A nonlinear stand-in for the model: depends on x and on the trunk's time input."""

    def fn(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        assert t.shape == (x.shape[0],) and t.dtype == torch.float32 and (t == t[0]).all()
        if calls is not None:
            calls.append(float(t[0]))
        s = (t / 100)[:, None, None]
        return torch.tanh(2 * x) * (1 + s) - 0.5 * x * s**2 + torch.sin(3 * s)

    return fn


@pytest.mark.parametrize("steps", [1, 2, 4, 10])
def test_flow_sampler_equals_a_plain_euler_loop(steps: int) -> None:
    flow = RectifiedFlow(time_scale=100, num_inference_steps=7)
    shape = (3, 5, 2)
    calls: list[float] = []
    out = flow.sample(_velocity_field(calls), shape, "cpu", torch.Generator().manual_seed(0), steps)
    # the loop written out: x(1) = noise, x(t - 1/K) = x(t) - (1/K) v(x(t), t), K times
    fn = _velocity_field()
    x = torch.randn(shape, generator=torch.Generator().manual_seed(0))
    for k in range(steps):
        t = 1.0 - k / steps
        x = x - (1.0 / steps) * fn(x, torch.full((shape[0],), 100.0 * t))
    torch.testing.assert_close(out, x, rtol=0, atol=1e-6)
    assert calls == pytest.approx([100.0 * (1 - k / steps) for k in range(steps)], abs=1e-4)


@pytest.mark.parametrize("steps", [1, 4])
def test_flow_sampler_equals_diffusers_flow_match_euler_on_the_same_grid(steps: int) -> None:
    """diffusers' FlowMatchEulerDiscreteScheduler is the same integrator when given the uniform grid (its
    default grid ends with a step from sigma_min = 1/num_train_timesteps to 0, wasting one of few steps)."""
    flow = RectifiedFlow(time_scale=100)
    shape = (2, 4, 3)
    out = flow.sample(_velocity_field(), shape, "cpu", torch.Generator().manual_seed(1), steps)
    sched = FlowMatchEulerDiscreteScheduler(num_train_timesteps=100)
    sched.set_timesteps(sigmas=[1 - k / steps for k in range(steps)])
    fn = _velocity_field()
    x = torch.randn(shape, generator=torch.Generator().manual_seed(1))
    for t in sched.timesteps:
        x = sched.step(fn(x, t.expand(shape[0]).float()), t, x).prev_sample
    torch.testing.assert_close(out, x, rtol=0, atol=1e-5)


@pytest.mark.parametrize("steps", [1, 3])
def test_flow_with_the_exact_velocity_reaches_the_data_in_any_steps(steps: int) -> None:
    """For one data point the straight path's velocity is (x_t - x0) / t; Euler on a straight line is exact."""
    flow = RectifiedFlow(time_scale=100)
    x0 = torch.rand(4, 6, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    out = flow.sample(lambda x, t: (x - x0) / (t / 100)[:, None, None], x0.shape, "cpu",
                      torch.Generator().manual_seed(0), steps)
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-5)


# ---- flow in the policy ---------------------------------------------------------------------------------

def test_flow_policy_loss_is_the_masked_velocity_error(monkeypatch) -> None:
    policy = _policy("dit", 4, objective="flow")
    assert isinstance(policy.diffusion, RectifiedFlow)
    _perturb(policy)
    batch = _batch(4)
    seen: dict = {}
    add_noise = policy.diffusion.add_noise

    def record(x0, generator=None):
        out = add_noise(x0, generator)
        seen["x_t"], seen["target"], seen["t"] = out
        return out

    monkeypatch.setattr(policy.diffusion, "add_noise", record)
    hook = policy.adapters["toy"].action_out.register_forward_hook(lambda m, i, o: seen.update(pred=o))
    loss, _ = policy(batch)
    hook.remove()
    noise = seen["target"] + batch["action"]
    t = (seen["t"] / 100)[:, None, None]
    torch.testing.assert_close(seen["x_t"], (1 - t) * batch["action"] + t * noise, rtol=0, atol=1e-6)
    valid = ~batch["action_is_pad"]
    err = (seen["pred"] - (noise - batch["action"])) ** 2  # (B, H, A)
    torch.testing.assert_close(loss, err[valid].mean(), rtol=1e-6, atol=1e-7)


def test_flow_guidance_combines_the_two_velocities() -> None:
    w = 3.0
    policy = _policy("dit", 4, objective="flow", lang_dropout=0.2, guidance_scale=w, num_inference_steps=3)
    _perturb(policy)
    obs = _obs()
    guided = policy.predict_action_chunk(obs, INSTR, generator=torch.Generator().manual_seed(0))
    assert guided.shape == (3, 4, A) and torch.isfinite(guided).all()
    # by hand: conditional and unconditional velocities, v = v_u + w (v_c - v_u), Euler over 3 steps
    state = policy.normalizer.state.normalize(torch.as_tensor(obs["state"], dtype=torch.float32))
    drop = torch.tensor([False] * 3 + [True] * 3)
    enc = policy.encode(state.repeat(2, 1, 1), INSTR * 2, torch.zeros(6, dtype=torch.long), drop)
    x = torch.randn((3, 4, A), generator=torch.Generator().manual_seed(0))
    for k in range(3):
        t = torch.full((6,), 100.0 * (1 - k / 3))
        v_c, v_u = policy._predict(x.repeat(2, 1, 1), t, enc)[0].chunk(2)
        x = x - (v_u + w * (v_c - v_u)) / 3
    torch.testing.assert_close(guided, policy.normalizer.action.unnormalize(x), rtol=1e-5, atol=1e-4)
    policy.cfg.guidance_scale = 1.0
    plain = policy.predict_action_chunk(obs, INSTR, generator=torch.Generator().manual_seed(0))
    assert (guided - plain).abs().max() > 1e-3  # guidance changes the chunk


def test_checkpoint_without_objective_loads_as_ddpm(tmp_path) -> None:
    policy = _policy("dit", 4)
    _perturb(policy)
    policy.save_pretrained(tmp_path / "ck")
    meta = yaml.safe_load((tmp_path / "ck" / "config.yaml").read_text())
    assert meta["policy"]["objective"] == "ddpm"
    del meta["policy"]["objective"], meta["policy"]["flow"]  # what checkpoints written before the seam hold
    (tmp_path / "ck" / "config.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    loaded = Policy.from_pretrained(tmp_path / "ck")
    assert loaded.cfg.objective == "ddpm" and isinstance(loaded.diffusion, DDPM)
    a = policy.predict_action_chunk(_obs(), INSTR, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(_obs(), INSTR, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b, a, rtol=0, atol=0)  # exact: save -> load, the same ops


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["ddpm", "flow"])
def test_objective_round_trip_train_save_load_finetune(objective: str, debug_overrides, tmp_path) -> None:
    """train() 4 steps (EMA, language dropout), load the checkpoint, predict with guidance, save again and
    reload bit-exactly, then fine-tune from it (init_from) for 2 steps: the objective travels throughout."""
    flow = ["policy.flow.t_density=logit_normal", "policy.flow.logit_mean=0.3"] if objective == "flow" else []
    common = [*debug_overrides, f"policy.objective={objective}", *flow, "policy.lang_dropout=0.2",
              "policy.guidance_scale=2.0", "policy.num_inference_steps=3"]
    summary = train(load_config(DEBUG, [*common, "name=base"]))
    assert summary["end_step"] == 4 and math.isfinite(summary["final_loss"])
    last = latest_checkpoint(tmp_path / "runs" / "base")
    policy = Policy.from_pretrained(last)
    assert policy.cfg.objective == objective and policy.diffusion.name == objective
    if objective == "flow":
        assert (policy.diffusion.t_density, policy.diffusion.logit_mean) == ("logit_normal", 0.3)
    obs, instr = {"state": torch.randn(2, 2, 39, generator=torch.Generator().manual_seed(0))}, ["close the drawer"] * 2
    chunk = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (2, 8, 4) and torch.isfinite(chunk).all()
    policy.save_pretrained(tmp_path / "exported")
    again = Policy.from_pretrained(tmp_path / "exported")
    torch.testing.assert_close(again.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0)),
                               chunk, rtol=0, atol=0)  # exact: save -> load, the same ops
    ft = train(load_config(DEBUG, [*common, "name=ft", f"init_from={tmp_path / 'exported'}", "train.steps=2"]))
    assert ft["end_step"] == 2 and math.isfinite(ft["final_loss"])
    tuned = Policy.from_pretrained(latest_checkpoint(tmp_path / "runs" / "ft"))
    assert tuned.cfg.objective == objective
    assert torch.isfinite(tuned.predict_action_chunk(obs, instr)).all()
