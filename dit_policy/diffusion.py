"""Training objectives of the denoiser behind one interface: DDPM (epsilon prediction, DDIM sampling, from
diffusers) and rectified flow (velocity prediction, Euler sampling).

An `Objective` does three things:
    add_noise(x0, generator) -> (x_t, target, t_model)   corrupt clean actions; the loss is |model - target|^2
    sample(fn, shape, device, generator, steps) -> x0     integrate from pure noise, calling the model closure
                                                          `fn(x_t, t_model)` once per step
The closure already holds the per-chunk encodings, so observation and language are encoded once per chunk,
never once per denoising step. `t_model` (B,) is what the trunk's sinusoidal time embedding sees: DDPM's
integer timestep in [0, num_train_timesteps), or the flow time t in [0, 1] times num_train_timesteps (a
float), so one trunk serves both. Objectives are built by name from the policy config (`OBJECTIVES`,
`build_objective`); a duplicate registration is an error.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from dit_policy.registry import Registry
from dit_policy.schema import check as _check

ModelFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Generators = torch.Generator | Sequence[torch.Generator] | None

T_DENSITIES = ("uniform", "beta", "logit_normal")


@dataclass
class FlowConfig:
    """Rectified flow (policy.objective=flow); see dit_policy.diffusion.RectifiedFlow.

    Convention: x_t = (1 - t) a + t eps, t = 1 is pure noise and t = 0 the clean actions; the model predicts
    the velocity eps - a and sampling integrates from t = 1 to 0 with policy.num_inference_steps Euler steps.

    Args:
        t_density: density of the training times t: uniform | beta | logit_normal.
        beta_alpha: alpha of Beta(alpha, beta) over t (pi0: 1.5; alpha > beta puts the weight on the noisy end).
        beta_beta: beta of Beta(alpha, beta) over t (pi0: 1).
        logit_mean: mean of logit(t) (t_density=logit_normal; > 0 favours the noisy end).
        logit_std: standard deviation of logit(t) (t_density=logit_normal).
    """

    t_density: str = "beta"
    beta_alpha: float = 1.5
    beta_beta: float = 1.0
    logit_mean: float = 0.0
    logit_std: float = 1.0

    def __post_init__(self) -> None:
        _check(self.t_density in T_DENSITIES, "policy.flow.t_density", f"must be one of {T_DENSITIES}")
        _check(self.beta_alpha > 0, "policy.flow.beta_alpha", "must be > 0")
        _check(self.beta_beta > 0, "policy.flow.beta_beta", "must be > 0")
        _check(self.logit_std > 0, "policy.flow.logit_std", "must be > 0")


class ObjectiveSettings(Protocol):
    """What an objective is built from (PolicyConfig has these fields)."""

    objective: str
    num_train_timesteps: int
    num_inference_steps: int
    beta_schedule: str
    flow: FlowConfig


def start_noise(shape: tuple[int, ...], device: torch.device | str, generator: Generators) -> torch.Tensor:
    """Standard normal noise of `shape` (B, ...). `generator`: one for the whole batch, or one per row (B of
    them; each row is drawn on the CPU from its own generator, so it does not depend on the rest of the batch
    or on the device)."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=device)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"{len(gens)} generators for a batch of {shape[0]}")
    return torch.stack([torch.randn(shape[1:], generator=g) for g in gens]).to(device)  # (B, H, A)


class Objective(abc.ABC):
    """What the denoiser learns and how it is sampled. Subclasses set `name` and `prediction`."""

    name: str
    prediction: str  # what the model outputs: "epsilon" | "velocity"
    num_inference_steps: int

    @abc.abstractmethod
    def add_noise(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """x0 [B, H, A] -> (x_t [B, H, A], target [B, H, A], t_model [B]) at random times."""

    @abc.abstractmethod
    def sample(self, fn: ModelFn, shape: tuple[int, ...], device: torch.device | str,
               generator: Generators = None, num_inference_steps: int | None = None) -> torch.Tensor:
        """From noise of `shape` [B, H, A] to x0, calling `fn(x_t, t_model)` once per step."""


OBJECTIVES = Registry("objective")  # name -> factory(ObjectiveSettings) -> Objective


def register_objective(name: str):
    """Decorator: register an objective factory under `name` (a second one of that name is an error)."""
    return OBJECTIVES.register(name)


def build_objective(cfg: ObjectiveSettings) -> Objective:
    """The objective `cfg.objective` names, with its settings from the policy config."""
    return OBJECTIVES.build(cfg.objective, cfg)


class DDPM(Objective):
    """DDPM training noise (epsilon prediction) + DDIM sampling sharing one beta schedule.

    Args:
        num_train_timesteps: DDPM steps.
        beta_schedule: diffusers schedule name (squaredcos_cap_v2 = the cosine schedule).
        num_inference_steps: DDIM steps used by `sample`.
    """

    name, prediction = "ddpm", "epsilon"

    def __init__(self, num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                 num_inference_steps: int = 10):
        common = dict(num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule,
                      clip_sample=True, clip_sample_range=1.0, prediction_type="epsilon")
        self.train_scheduler = DDPMScheduler(**common)
        self.sample_scheduler = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
        self.num_train_timesteps = num_train_timesteps
        self.num_inference_steps = num_inference_steps

    def add_noise(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """x0 [B, H, A] -> (x_t [B, H, A], noise [B, H, A], t [B] long) at uniformly random timesteps."""
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        t = torch.randint(0, self.num_train_timesteps, (x0.shape[0],), device=x0.device, generator=generator)
        return self.train_scheduler.add_noise(x0, noise, t), noise, t

    @torch.no_grad()
    def sample(self, fn: ModelFn, shape: tuple[int, ...], device: torch.device | str,
               generator: Generators = None, num_inference_steps: int | None = None) -> torch.Tensor:
        """DDIM from pure noise to x0 of `shape` [B, H, A]; eta = 0 (deterministic given the start noise);
        x0 estimates are clipped to [-1, 1]."""
        sched = self.sample_scheduler
        sched.set_timesteps(num_inference_steps or self.num_inference_steps, device=device)
        x = start_noise(shape, device, generator)
        for t in sched.timesteps:
            t_batch = torch.full((shape[0],), int(t), device=device, dtype=torch.long)
            eps = fn(x, t_batch)
            x = sched.step(eps, t, x).prev_sample
        return x


class RectifiedFlow(Objective):
    """Rectified flow (flow matching on straight paths), velocity prediction, Euler sampling.

    Convention (openpi's pi0 code and diffusers' flow-matching schedulers): t = 1 is pure noise, t = 0 the clean
    actions. x_t = (1 - t) x0 + t eps, so dx_t/dt = eps - x0 is the velocity the model learns; sampling
    integrates dx/dt = v from t = 1 to t = 0 with K Euler steps on the uniform grid t_k = 1 - k/K:
    x <- x + (t_{k+1} - t_k) v(x, t_k). The trunk sees t * time_scale (time_scale = num_train_timesteps, the
    range DDPM's timesteps span), as diffusers' FlowMatchEulerDiscreteScheduler does with its `timesteps`.

    Training times t come from `t_density`:
        uniform       U(0, 1)
        beta          Beta(beta_alpha, beta_beta) of t itself; pi0's Beta(1.5, 1) has density 1.5 sqrt(t), mean
                      0.6: more weight on the noisy end (t near 1), where few-step sampling starts.
        logit_normal  sigmoid(N(logit_mean, logit_std^2)) (SD3); mean 0 puts the weight in the middle.

    Args:
        time_scale: factor from t in [0, 1] to the trunk's time input.
        num_inference_steps: Euler steps used by `sample`.
        t_density: uniform | beta | logit_normal.
        beta_alpha, beta_beta: Beta parameters (t_density=beta).
        logit_mean, logit_std: normal parameters of logit(t) (t_density=logit_normal).
    """

    name, prediction = "flow", "velocity"

    def __init__(self, time_scale: float = 100.0, num_inference_steps: int = 10, t_density: str = "beta",
                 beta_alpha: float = 1.5, beta_beta: float = 1.0, logit_mean: float = 0.0, logit_std: float = 1.0):
        if t_density not in T_DENSITIES:
            raise ValueError(f"unknown flow t_density '{t_density}', expected one of {T_DENSITIES}")
        self.time_scale = float(time_scale)
        self.num_inference_steps = num_inference_steps
        self.t_density = t_density
        self.beta_alpha, self.beta_beta = float(beta_alpha), float(beta_beta)
        self.logit_mean, self.logit_std = float(logit_mean), float(logit_std)

    def sample_t(self, n: int, device: torch.device | str = "cpu",
                 generator: torch.Generator | None = None) -> torch.Tensor:
        """n training times t in [0, 1] from `t_density`, (n,) float32."""
        if self.t_density == "uniform":
            return torch.rand(n, generator=generator, device=device)
        if self.t_density == "logit_normal":
            z = torch.randn(n, generator=generator, device=device)
            return torch.sigmoid(self.logit_mean + self.logit_std * z)
        # Beta(a, b) = X / (X + Y) with X ~ Gamma(a), Y ~ Gamma(b); torch.distributions.Beta takes no generator,
        # the gamma sampler it is built on (torch._standard_gamma) does
        x = torch._standard_gamma(torch.full((n,), self.beta_alpha, device=device), generator=generator)
        y = torch._standard_gamma(torch.full((n,), self.beta_beta, device=device), generator=generator)
        return x / (x + y).clamp(min=torch.finfo(x.dtype).tiny)

    def add_noise(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """x0 [B, H, A] -> (x_t [B, H, A], velocity eps - x0 [B, H, A], t * time_scale [B] float)."""
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        t = self.sample_t(x0.shape[0], x0.device, generator).to(x0.dtype)  # (B,)
        tb = t[:, None, None]  # (B, 1, 1)
        return (1 - tb) * x0 + tb * noise, noise - x0, t * self.time_scale

    @torch.no_grad()
    def sample(self, fn: ModelFn, shape: tuple[int, ...], device: torch.device | str,
               generator: Generators = None, num_inference_steps: int | None = None) -> torch.Tensor:
        """Euler from pure noise (t = 1) to x0 (t = 0) of `shape` [B, H, A] in K steps; no clipping."""
        k = num_inference_steps or self.num_inference_steps
        ts = torch.linspace(1.0, 0.0, k + 1)  # t_0 = 1 > t_1 > ... > t_K = 0, on the CPU (python floats below)
        x = start_noise(shape, device, generator)
        for t, t_next in zip(ts[:-1].tolist(), ts[1:].tolist()):
            t_batch = torch.full((shape[0],), t * self.time_scale, device=device, dtype=torch.float32)
            x = x + (t_next - t) * fn(x, t_batch)
        return x


@register_objective("ddpm")
def _ddpm(cfg: ObjectiveSettings) -> Objective:
    return DDPM(cfg.num_train_timesteps, cfg.beta_schedule, cfg.num_inference_steps)


@register_objective("flow")
def _flow(cfg: ObjectiveSettings) -> Objective:
    f = cfg.flow
    return RectifiedFlow(cfg.num_train_timesteps, cfg.num_inference_steps, f.t_density, f.beta_alpha,
                         f.beta_beta, f.logit_mean, f.logit_std)
