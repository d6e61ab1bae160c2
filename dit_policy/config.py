"""Typed configuration: dataclass schemas merged with YAML and CLI dotlist overrides by OmegaConf.

`load_config(path, overrides)` returns a validated `Config` dataclass (never a DictConfig). An unknown key,
a wrong type or an out-of-range value raises `ConfigError` with one line naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dit_policy.data.config import NORM_MODES, AugmentConfig, DataConfig, GenerateConfig, SourceConfig
from dit_policy.diffusion import OBJECTIVES, FlowConfig
from dit_policy.eval.suite import EvalOptions
from dit_policy.eval.suites import DEFAULT_SUITE
from dit_policy.models.dit import DiTConfig
from dit_policy.models.moe import MoEConfig
from dit_policy.models.vision import VisionConfig
from dit_policy.schema import ConfigError, build, check, one_line

__all__ = ["AugmentConfig", "Config", "ConfigError", "DataConfig", "DiTConfig", "EvalConfig", "FinetuneConfig",
           "FlowConfig", "GenerateConfig", "MoEConfig", "PolicyConfig", "SourceConfig", "TrainConfig",
           "VisionConfig", "NORM_MODES", "config_from_dict", "load_config", "to_yaml"]

FINETUNE_MODES = ("full", "adapters", "adapters_and_head", "lora")


_check = check


@dataclass
class PolicyConfig:
    """The policy and the data contract it owns (observation history and action horizon).

    Args:
        type: dit (diffusion transformer) | mlp_bc (MSE regression baseline on the same inputs).
        obs_horizon: To, observations per sample (oldest first).
        action_horizon: H, actions predicted per chunk. H = 1 works but wastes the trunk's self-attention:
            over one action token its softmax is constantly 1, so each block's self-attention reduces to a
            linear map of that token and its q/k weights never get gradient.
        action_exec: Ta, actions executed before replanning.
        dit: denoiser trunk.
        text_encoder: a packaged offline encoder, minilm (all-MiniLM-L6-v2, the default) or mpnet
            (all-mpnet-base-v2; `dit_policy.models.text_models` says how to install it), or any transformers
            model name or local folder.
        max_tokens: language tokens kept per instruction.
        text_pooling: what the trunk cross-attends to: tokens (the encoder's token embeddings) | sentence (its
            one pooled, normalized sentence embedding, as sentence-transformers computes it: close for
            paraphrases by the encoder's training).
        lang_dropout: probability of dropping the instruction in training (enables guidance).
        guidance_scale: classifier-free guidance at inference (1.0 = off).
        objective: ddpm (epsilon prediction, DDIM sampling) | flow (rectified flow, velocity, Euler sampling).
        num_train_timesteps: DDPM steps in training; the range of the trunk's time input for both objectives
            (flow feeds t * num_train_timesteps).
        beta_schedule: diffusers beta schedule name (ddpm).
        num_inference_steps: denoising steps at inference (DDIM steps, or flow Euler steps).
        flow: rectified-flow settings (objective=flow).
        mlp_hidden: hidden width of the mlp_bc head.
        mlp_layers: hidden layers of the mlp_bc head.
        vision: camera encoders (timm); no cameras = state-only.
        fast_inference: predict_action_chunk projects the context to cross-attention keys/values once per
            chunk and runs trunk and sampler without per-step module overhead (dit_policy.models.fast); the
            same ops as the plain path, so the same actions to float rounding. false = the plain path.
        compile_inference: torch.compile the fast path's whole chunk (all denoising steps, one graph; the first
            chunk compiles, ~35 s on a 2-core CPU, seconds from inductor's cache later; MoE trunks stay eager).
            State-only default chunk at batch 1: ~9.5 ms against ~13.5 eager. See also vision.compile.
    """

    type: str = "dit"
    obs_horizon: int = 1
    action_horizon: int = 16
    action_exec: int = 8
    dit: DiTConfig = field(default_factory=DiTConfig)
    text_encoder: str = "minilm"
    max_tokens: int = 16
    text_pooling: str = "tokens"
    lang_dropout: float = 0.0
    guidance_scale: float = 1.0
    objective: str = "ddpm"
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 10
    flow: FlowConfig = field(default_factory=FlowConfig)
    mlp_hidden: int = 512
    mlp_layers: int = 3
    vision: VisionConfig = field(default_factory=VisionConfig)
    fast_inference: bool = True
    compile_inference: bool = False

    def __post_init__(self) -> None:
        _check(self.type in ("dit", "mlp_bc"), "policy.type", "must be 'dit' or 'mlp_bc'")
        _check(self.obs_horizon >= 1, "policy.obs_horizon", "must be >= 1")
        _check(self.action_horizon >= 1, "policy.action_horizon", "must be >= 1")
        _check(
            1 <= self.action_exec <= self.action_horizon,
            "policy.action_exec",
            f"must be in [1, action_horizon={self.action_horizon}]",
        )
        _check(0.0 <= self.lang_dropout < 1.0, "policy.lang_dropout", "must be in [0, 1)")
        _check(self.text_pooling in ("tokens", "sentence"), "policy.text_pooling", "must be 'tokens' or 'sentence'")
        _check(self.guidance_scale == 1.0 or self.lang_dropout > 0, "policy.guidance_scale",
               "classifier-free guidance needs policy.lang_dropout > 0 in training")
        _check(self.objective in OBJECTIVES, "policy.objective", f"must be one of {sorted(OBJECTIVES)}")
        _check(self.num_train_timesteps >= 1, "policy.num_train_timesteps", "must be >= 1")
        if self.objective == "ddpm":  # DDIM visits a subset of the training timesteps
            _check(
                1 <= self.num_inference_steps <= self.num_train_timesteps,
                "policy.num_inference_steps",
                f"must be in [1, num_train_timesteps={self.num_train_timesteps}] for objective=ddpm",
            )
        else:  # Euler steps on continuous t: any number
            _check(self.num_inference_steps >= 1, "policy.num_inference_steps", "must be >= 1")
        _check(self.type == "dit" or not self.dit.moe.enabled, "policy.dit.moe.experts",
               "the MoE FFN is part of the DiT trunk; it needs policy.type=dit")


@dataclass
class TrainConfig:
    """The optimisation loop.

    Args:
        steps: optimizer steps of the whole run (the lr schedule spans them).
        stop_at: end this invocation early at this step, checkpointed, e.g. for time-sliced jobs (null = run on).
        batch_size: samples per process per micro-batch.
        grad_accum: micro-batches per optimizer step. The loss of every micro-batch on every rank is divided
            by the whole step's count of valid (unpadded) action entries (one all-reduce per step), so k
            micro-batches on P ranks give the gradient of one batch of k*P*b samples, padding or not (tested).
        lr: peak learning rate (AdamW).
        min_lr_ratio: final lr / peak lr at the end of the cosine.
        warmup_steps: linear warm-up steps.
        weight_decay: AdamW weight decay.
        weight_decay_on: all (every trainable tensor) | weights (the weight matrices only: no decay on norm
            scales, biases and learned embeddings, `training.loop.decayed`). A resumed run must keep the setting
            it was started with (it fixes the optimizer's parameter groups).
        grad_clip: max gradient norm (0 = off).
        mixed_precision: no | bf16 | fp16, or null (the default): the launcher decides (a launch file's
            `mixed_precision`, `accelerate launch --mixed_precision`; fp32 when neither says). Set here it
            overrides the launcher. The precision in effect is logged at start-up and in summary.json.
        ema_decay: max EMA decay of the weights used for evaluation (warms up as 1-(1+step)^-2/3; 0 = off).
        seed: global seed.
        log_every: steps between logged metrics.
        ckpt_every: steps between checkpoints (a checkpoint is always written at the end).
        keep_checkpoints: newest checkpoints kept on disk (0 = all).
        checkpoint_format: how train_state/ holds the model, optimizer and EMA: `sharded` (each rank writes its
            own rows with torch.distributed.checkpoint as safetensors; no rank gathers the optimizer state; all
            ranks must see one filesystem), `full` (the main process writes gathered tensors), or `auto` (the
            default: sharded under FSDP, full otherwise). Resume reads either, at any world size.
        compile: torch.compile the denoiser.
        threads: torch intra-op threads per process (0 = CPU cores / local processes on CPU, torch's default on GPU).
    """

    steps: int = 3000
    stop_at: int | None = None
    batch_size: int = 256
    grad_accum: int = 1
    lr: float = 1e-3
    min_lr_ratio: float = 0.02
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    weight_decay_on: str = "all"
    grad_clip: float = 1.0
    mixed_precision: str | None = None
    ema_decay: float = 0.995
    seed: int = 0
    log_every: int = 50
    ckpt_every: int = 1000
    keep_checkpoints: int = 3
    checkpoint_format: str = "auto"
    compile: bool = False
    threads: int = 0

    def __post_init__(self) -> None:
        _check(self.steps >= 1, "train.steps", "must be >= 1")
        _check(self.batch_size >= 1, "train.batch_size", "must be >= 1")
        _check(self.grad_accum >= 1, "train.grad_accum", "must be >= 1")
        _check(self.lr > 0, "train.lr", "must be > 0")
        _check(self.weight_decay >= 0, "train.weight_decay", f"must be >= 0 (got {self.weight_decay})")
        _check(self.weight_decay_on in ("all", "weights"), "train.weight_decay_on",
               f"all | weights (got {self.weight_decay_on!r})")
        if self.mixed_precision == "False":  # YAML reads a bare `no` (train.mixed_precision=no) as false
            self.mixed_precision = "no"
        _check(self.mixed_precision in (None, "no", "bf16", "fp16"), "train.mixed_precision",
               "no | bf16 | fp16 | null (the launcher decides)")
        _check(0.0 <= self.ema_decay < 1.0, "train.ema_decay", "must be in [0, 1)")
        _check(self.ckpt_every >= 1, "train.ckpt_every", "must be >= 1")
        _check(self.stop_at is None or self.stop_at >= 1, "train.stop_at",
               f"must be >= 1, or null to run to train.steps (got {self.stop_at})")
        _check(0.0 <= self.min_lr_ratio <= 1.0, "train.min_lr_ratio",
               f"must be in [0, 1]: outside it the cosine ends below zero or rises (got {self.min_lr_ratio})")
        _check(self.keep_checkpoints >= 0, "train.keep_checkpoints",
               f"must be >= 0 (0 keeps all; got {self.keep_checkpoints})")
        _check(self.checkpoint_format in ("auto", "full", "sharded"), "train.checkpoint_format",
               f"auto | full | sharded (got {self.checkpoint_format!r})")
        _check(self.warmup_steps >= 0, "train.warmup_steps", f"must be >= 0 (got {self.warmup_steps})")
        _check(self.log_every >= 1, "train.log_every", "must be >= 1")


@dataclass
class EvalConfig(EvalOptions):
    """Evaluation run by the training job after its last step: the evaluation schema (`EvalOptions`: episodes,
    seed, workers, heldout, swap, tasks, max_steps, calvin_chains, perturb, videos, ...; the options dit-eval
    takes as flags or `eval.KEY=VALUE`) plus what only a training run needs. `tasks` is checked before training;
    `out_dir` defaults to the run's eval/ folder and `checkpoint` to the evaluated checkpoint.

    Args:
        after_train: evaluate the final EMA checkpoint when training ends.
        suite: evaluation suite, a name registered in `dit_policy.eval.suites` (`dit-eval --list-suites`).
    """

    after_train: bool = False
    suite: str = DEFAULT_SUITE


@dataclass
class FinetuneConfig:
    """What trains when a run starts from a pretrained checkpoint (`init_from`); see dit_policy.models.finetune.

    Args:
        mode: full (everything) | adapters (only the new robots' adapters) | adapters_and_head (those plus the
            trunk's final AdaLN modulation, `trunk.final_adaLN`) | lora (peft LoRA on the trunk's attention and
            FFN Linear layers plus the new adapters; merged into plain weights in every saved checkpoint).
        lora_rank: LoRA rank r (mode lora).
        lora_alpha: LoRA alpha (the update is scaled by alpha / r).
        pretrained_lr_scale: the learning rate of tensors loaded from the checkpoint is train.lr times this;
            tensors created fresh (new robots' adapters, LoRA) train at train.lr. 1 = one lr for all; below 1
            keeps a fully fine-tuned trunk nearer the pretrained one (discriminative fine-tuning).
        adapter_init: "" = new robots' adapters start fresh; a checkpoint robot's name = they start as a copy
            of that robot's adapter: every tensor that does not depend on the robot's dims (the state encoder's
            hidden layer, position and pooling, the action projections' biases), plus, per matched dim, the
            state encoder's input column and the action projections' column / row (see the maps).
        state_map: new robot's state name -> the adapter_init robot's state name (dims with equal names match
            without an entry); unmatched new dims keep their fresh weights.
        action_map: the same for action names.
    """

    mode: str = "full"
    lora_rank: int = 8
    lora_alpha: float = 16.0
    pretrained_lr_scale: float = 1.0
    adapter_init: str = ""
    state_map: dict[str, str] = field(default_factory=dict)
    action_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check(self.mode in FINETUNE_MODES, "finetune.mode", f"must be one of {FINETUNE_MODES}")
        _check(self.lora_rank >= 1, "finetune.lora_rank", "must be >= 1")
        _check(self.lora_alpha > 0, "finetune.lora_alpha", "must be > 0")
        _check(0 < self.pretrained_lr_scale <= 1, "finetune.pretrained_lr_scale", "must be in (0, 1]")


@dataclass
class Config:
    """One experiment.

    Args:
        name: run name; the run dir is `<run_root>/<name>`.
        run_root: parent of run dirs.
        logger: wandb | none (wandb runs offline unless WANDB_MODE says otherwise).
        resume: continue from the newest checkpoint of the run dir.
        init_from: start from this pretrained checkpoint (a checkpoint dir such as runs/X/checkpoints/last, an
            exported save_pretrained dir, or a run dir = its newest checkpoint); "" = train from scratch.
        finetune: what trains when `init_from` is set.
    """

    name: str = "default"
    run_root: str = "runs"
    logger: str = "wandb"
    resume: bool = False
    init_from: str = ""
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    data: DataConfig = field(default_factory=DataConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        _check(self.logger in ("wandb", "none"), "logger", "must be 'wandb' or 'none'")
        _check(bool(self.name) and "/" not in self.name, "name", "must be a non-empty name without '/'")
        _check(self.finetune.mode == "full" or bool(self.init_from), "finetune.mode",
               f"'{self.finetune.mode}' freezes pretrained weights, so it needs init_from (a checkpoint)")
        _check(not self.finetune.adapter_init or bool(self.init_from), "finetune.adapter_init",
               "copies a checkpoint robot's adapter, so it needs init_from (a checkpoint)")
        for key in ("state_map", "action_map"):
            _check(not getattr(self.finetune, key) or bool(self.finetune.adapter_init), f"finetune.{key}",
                   "matches dims for finetune.adapter_init, which is not set")
        _check(self.finetune.mode in ("full", "adapters") or self.policy.type == "dit", "finetune.mode",
               f"'{self.finetune.mode}' needs policy.type=dit (it acts on the DiT trunk)")

    @property
    def run_dir(self) -> Path:
        return Path(self.run_root) / self.name


MOVED = {f"data.generate.{key}": f"data.generate.options.{key}"
         for key in ("state_layout", "oracle", "action_noise", "subtasks_per_episode")}
"""Keys that moved (old -> new): the sources' own options live in their generators' `Options`."""


def _check_moved(parts: list, overrides: list[str]) -> None:
    """A ConfigError naming the new key for a key of MOVED in a YAML part or an override."""
    given = {item.split("=", 1)[0].lstrip("+") for item in overrides}
    for old, new in MOVED.items():
        in_parts = any(OmegaConf.select(part, old, default=None) is not None for part in parts)
        _check(not in_parts and old not in given, old, f"has moved to {new} (the generator's own options)")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Merge schema defaults, the YAML file at `path` and `key=value` overrides into a validated Config."""
    parts = []
    if path is not None:
        if not Path(path).is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            parts.append(OmegaConf.load(path))
        except OmegaConfBaseException as err:
            raise ConfigError(one_line(err)) from None
    _check_moved(parts, list(overrides or []))
    return build(Config, *parts, overrides=list(overrides or []))


def config_from_dict(data: dict) -> Config:
    """A Config from a plain dict (e.g. a checkpoint's config.yaml), validated against the schema."""
    _check_moved([OmegaConf.create(data)], [])
    return build(Config, data)


def to_yaml(cfg: Config) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))
