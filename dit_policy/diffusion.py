"""Noise schedules and sampling: DDPM (training, epsilon prediction) and DDIM (inference), from diffusers.

`add_noise` corrupts clean actions at random timesteps for the training loss; `sample` runs the DDIM loop,
calling a denoiser closure `eps_fn(x_t, t)` that already holds the per-chunk encodings, so observation and
language are encoded once per chunk, never once per denoising step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from diffusers import DDIMScheduler, DDPMScheduler


class Diffusion:
    """DDPM training noise + DDIM sampling sharing one beta schedule.

    Args:
        num_train_timesteps: DDPM steps.
        beta_schedule: diffusers schedule name (squaredcos_cap_v2 = the cosine schedule).
        num_inference_steps: DDIM steps used by `sample`.
    """

    def __init__(self, num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                 num_inference_steps: int = 10):
        common = dict(num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule,
                      clip_sample=True, clip_sample_range=1.0, prediction_type="epsilon")
        self.train_scheduler = DDPMScheduler(**common)
        self.sample_scheduler = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
        self.num_train_timesteps = num_train_timesteps
        self.num_inference_steps = num_inference_steps

    def add_noise(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """x0 [B, H, A] -> (x_t [B, H, A], noise [B, H, A], t [B]) at uniformly random timesteps."""
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        t = torch.randint(0, self.num_train_timesteps, (x0.shape[0],), device=x0.device, generator=generator)
        return self.train_scheduler.add_noise(x0, noise, t), noise, t

    @torch.no_grad()
    def sample(self, eps_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], shape: tuple[int, ...],
               device: torch.device | str, generator: torch.Generator | Sequence[torch.Generator] | None = None,
               num_inference_steps: int | None = None) -> torch.Tensor:
        """DDIM from pure noise to x0 of `shape` [B, H, A]; eta = 0 (deterministic given the start noise).

        `generator`: one for the whole batch, or one per row (B of them; each row's start noise is drawn on
        the CPU from its own generator, so it does not depend on the rest of the batch or on the device).
        """
        sched = self.sample_scheduler
        sched.set_timesteps(num_inference_steps or self.num_inference_steps, device=device)
        if generator is None or isinstance(generator, torch.Generator):
            x = torch.randn(shape, generator=generator, device=device)
        else:
            gens = list(generator)
            if len(gens) != shape[0]:
                raise ValueError(f"{len(gens)} generators for a batch of {shape[0]}")
            x = torch.stack([torch.randn(shape[1:], generator=g) for g in gens]).to(device)  # (B, H, A)
        for t in sched.timesteps:
            t_batch = torch.full((shape[0],), int(t), device=device, dtype=torch.long)
            eps = eps_fn(x, t_batch)
            x = sched.step(eps, t, x).prev_sample
        return x
