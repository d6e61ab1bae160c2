"""Tests of dit_policy.diffusion: DDPM forward noising and the DDIM sampling loop."""

from __future__ import annotations

import pytest
import torch

from dit_policy.diffusion import DDPM

pytestmark = pytest.mark.usefixtures("one_thread")


def _x0(shape=(4, 6, 3), seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=g) * 2 - 1) * 0.95  # inside [-1, 1], like min_max actions


def test_schedulers_share_one_schedule() -> None:
    d = DDPM(100, "squaredcos_cap_v2", 10)
    abar_train = d.train_scheduler.alphas_cumprod
    # exact: one diffusers function on the same betas, twice
    torch.testing.assert_close(d.sample_scheduler.alphas_cumprod, abar_train, rtol=0, atol=0)
    assert abar_train.shape == (100,)
    assert (abar_train[1:] < abar_train[:-1]).all()  # monotone decreasing
    assert abar_train[0] > 0.99 and abar_train[-1] < 1e-3


def test_add_noise_matches_closed_form() -> None:
    d = DDPM(100)
    x0 = _x0((8, 6, 3))
    x_t, noise, t = d.add_noise(x0, generator=torch.Generator().manual_seed(0))
    assert x_t.shape == noise.shape == x0.shape and t.shape == (8,)
    assert t.dtype == torch.long and int(t.min()) >= 0 and int(t.max()) < 100
    abar = d.train_scheduler.alphas_cumprod[t].to(x0.dtype)[:, None, None]  # (B, 1, 1)
    expected = abar.sqrt() * x0 + (1 - abar).sqrt() * noise
    torch.testing.assert_close(x_t, expected, rtol=1e-6, atol=1e-6)
    # the generator makes it reproducible
    x_t2, noise2, t2 = d.add_noise(x0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(x_t2, x_t) and torch.equal(noise2, noise) and torch.equal(t2, t)
    _, noise3, _ = d.add_noise(x0, generator=torch.Generator().manual_seed(1))
    assert not torch.equal(noise3, noise)


def test_add_noise_timesteps_cover_the_range() -> None:
    d = DDPM(10)
    _, _, t = d.add_noise(torch.zeros(2000, 1, 1), generator=torch.Generator().manual_seed(0))
    assert set(t.tolist()) == set(range(10))
    _, noise, _ = d.add_noise(torch.zeros(4000, 2, 2), generator=torch.Generator().manual_seed(0))
    assert abs(noise.mean().item()) < 0.05 and abs(noise.std().item() - 1) < 0.05


def _oracle(d: DDPM, x0: torch.Tensor, calls: list[int] | None = None):
    """eps_fn that knows x0: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)."""
    abar_all = d.sample_scheduler.alphas_cumprod

    def eps_fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        assert t.shape == (x_t.shape[0],) and t.dtype == torch.long
        assert (t == t[0]).all()
        if calls is not None:
            calls.append(int(t[0]))
        abar = abar_all[t].to(x_t.dtype)[:, None, None]
        return (x_t - abar.sqrt() * x0) / (1 - abar).sqrt()

    return eps_fn


@pytest.mark.parametrize("steps", [10, 5])
def test_oracle_sampling_recovers_x0(steps: int) -> None:
    d = DDPM(100, "squaredcos_cap_v2", num_inference_steps=steps)
    x0 = _x0()
    calls: list[int] = []
    out = d.sample(_oracle(d, x0, calls), x0.shape, "cpu", generator=torch.Generator().manual_seed(0))
    assert out.shape == x0.shape
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-4)
    assert out.abs().max() <= 1.0
    assert len(calls) == steps  # one denoiser call per inference step, from noisy to clean
    assert calls == sorted(calls, reverse=True) and calls[-1] == 0


def test_sample_steps_argument_overrides_default() -> None:
    d = DDPM(100, num_inference_steps=10)
    x0 = _x0()
    calls: list[int] = []
    out = d.sample(_oracle(d, x0, calls), x0.shape, "cpu", num_inference_steps=4)
    assert len(calls) == 4
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-4)


def test_sample_clips_to_unit_range() -> None:
    d = DDPM(100, num_inference_steps=10)
    x0 = _x0() * 3  # an oracle for targets outside [-1, 1]: DDIM clips its x0 estimates
    out = d.sample(_oracle(d, x0), x0.shape, "cpu", generator=torch.Generator().manual_seed(0))
    assert out.abs().max() <= 1.0 + 1e-6
    torch.testing.assert_close(out, x0.clamp(-1, 1), rtol=0, atol=1e-4)


def test_sample_is_deterministic_given_generator() -> None:
    d = DDPM(100, num_inference_steps=5)

    def eps_fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return 0.3 * x_t  # not an oracle: the result depends on the start noise

    shape = (2, 4, 3)
    a = d.sample(eps_fn, shape, "cpu", generator=torch.Generator().manual_seed(0))
    b = d.sample(eps_fn, shape, "cpu", generator=torch.Generator().manual_seed(0))
    c = d.sample(eps_fn, shape, "cpu", generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # exact: the same call with the same seed
    assert not torch.equal(a, c)
    assert a.abs().max() <= 1.0 + 1e-6
