"""timm vision encoders for multi-camera observations.

VisionConfig     which timm model, where its weights come from (random | the hub | a local .safetensors file),
                 what trains (all | nothing | the last stage | LoRA adapters), shared or per-camera encoders.
build_backbone   timm model without classifier or pooling (it returns feature maps or tokens), weights
                 loaded, norm layers converted, freezing / LoRA applied.
VisionEncoder    images {camera: (B, To, 3, H, W)} -> observation tokens (B, N, D) and a pooled vector (B, D).

Order inside `build_backbone`: create -> load weights -> convert norm layers -> freeze -> LoRA. Weights are
loaded into the model as timm defines it (a timm checkpoint has BatchNorm statistics), so norm conversion
comes after; LoRA renames the wrapped layers' keys (`conv1.base_layer.weight`), so it comes last.
"""

from __future__ import annotations

import copy
import itertools
import logging
from dataclasses import dataclass, field
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from einops import rearrange
from safetensors import SafetensorError
from safetensors.torch import load_file
from timm.layers import BatchNormAct2d, GroupNormAct, freeze_batch_norm_2d
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

from dit_policy.schema import check

log = logging.getLogger(__name__)

FREEZE_MODES = ("none", "all", "all_but_last_stage")
NORM_MODES = ("auto", "batch", "group", "frozen")


class _CompiledBackbones(dict):
    """id(backbone) -> (backbone, weight stamp, compiled forward). A copy or a pickle of the encoder starts
    empty: a compiled graph belongs to the weights it froze, not to a copy's."""

    def __deepcopy__(self, memo: dict) -> _CompiledBackbones:
        return type(self)()

    def __reduce__(self):
        return (type(self), ())


def _check(ok: bool, key: str, msg: str) -> None:
    check(ok, f"policy.vision.{key}", msg)


@dataclass
class VisionConfig:
    """Camera encoders.

    Args:
        model: any timm model name (e.g. resnet18, vit_tiny_patch16_224, efficientnet_b0).
        pretrained: "false" (random init) | "true" (timm's hub download) | a path to a .safetensors file
            holding the backbone's state_dict. A string, so one OmegaConf field carries all three.
        freeze: none (all trains) | all (nothing trains; the backbone stays in eval mode) |
            all_but_last_stage (the last timm feature stage and what follows it train, e.g. resnet layer4,
            ViT last block + final norm).
        lora_rank: > 0 adds LoRA adapters (peft) of this rank to the backbone's Linear layers (transformers) or
            its non-grouped Conv2d layers (CNNs); the base weights are frozen. Needs freeze=none.
        shared: one encoder for all cameras (else one per camera, initialised identically).
        image_size: square side the images are resized to before encoding (fixed-size models such as ViTs are
            built for it).
        norm: what happens to BatchNorm layers: batch (keep, running statistics update in training) |
            group (GroupNorm, 16 channels a group; statistics are lost) | frozen (FrozenBatchNorm: pretrained
            statistics and affine kept fixed) | auto (frozen when pretrained, group when trained from scratch:
            small per-GPU batches and EMA weights make batch statistics a poor fit for policies). Models
            without BatchNorm are unaffected.
        cameras: camera names, in token order (empty = no vision).
        backbone_dtype: fp32 | bf16: the dtype a frozen backbone (freeze=all) runs in, through autocast; its
            tokens come out as float32. bf16 uses the bf16 matrix units of CPUs that have them (AMX, e.g.
            Sapphire Rapids Xeons) and of GPUs; the policy's own layers stay fp32 (train.mixed_precision is
            the switch for those). A feature cache records it (`dit-data embed`).
        compile: torch.compile a frozen backbone (freeze=all) for every gradient-free call (rollouts,
            `dit-data embed`, training on the fly), with inductor's weight freezing: the weights become
            constants, prepacked for the CPU's matrix units. ViT-B/16 at 128 px in bf16 on a 2-core AMX CPU:
            ~18 ms a frame against ~55 ms eager. The first call compiles (~15 s); a change of the backbone's
            weights after that is detected and compiles again.
    """

    model: str = "resnet18"
    pretrained: str = "false"
    freeze: str = "none"
    lora_rank: int = 0
    shared: bool = True
    image_size: int = 128
    norm: str = "auto"
    cameras: list[str] = field(default_factory=list)
    backbone_dtype: str = "fp32"
    compile: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.pretrained, bool):
            self.pretrained = str(self.pretrained).lower()
        self.pretrained = str(self.pretrained).strip()
        if self.pretrained.lower() in ("true", "false"):  # a CLI `pretrained=true` arrives as "True"
            self.pretrained = self.pretrained.lower()
        _check(bool(self.pretrained), "pretrained", "must be 'false', 'true' or a path to a .safetensors file")
        is_hub_name = self.model.startswith(("hf-hub:", "hf_hub:"))
        _check(is_hub_name or timm.is_model(self.model), "model",
               f"unknown timm model '{self.model}' (see timm.list_models('*{self.model[:6]}*'))")
        _check(self.freeze in FREEZE_MODES, "freeze", f"must be one of {FREEZE_MODES}")
        _check(self.norm in NORM_MODES, "norm", f"must be one of {NORM_MODES}")
        _check(self.lora_rank >= 0, "lora_rank", "must be >= 0")
        _check(self.lora_rank == 0 or self.freeze == "none", "lora_rank",
               f"LoRA freezes the base weights itself; use freeze=none with it (got freeze={self.freeze})")
        _check(self.image_size >= 16, "image_size", "must be >= 16")
        _check(self.backbone_dtype in ("fp32", "bf16"), "backbone_dtype", "must be 'fp32' or 'bf16'")
        _check(self.backbone_dtype == "fp32" or self.freeze == "all", "backbone_dtype",
               f"bf16 is for a frozen backbone (freeze=all), got freeze={self.freeze}; a trained one uses "
               "train.mixed_precision")
        _check(not self.compile or self.freeze == "all", "compile",
               f"compiles a frozen backbone (freeze=all) only, got freeze={self.freeze}")
        _check(len(set(self.cameras)) == len(self.cameras), "cameras", f"duplicate names in {self.cameras}")
        _check(all(c and "." not in c for c in self.cameras), "cameras", "names must be non-empty, without '.'")

    @property
    def enabled(self) -> bool:
        return bool(self.cameras)


def count_trainable(module: nn.Module) -> int:
    """Number of parameter elements with requires_grad."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# ---- building ---------------------------------------------------------------------------------------------
def _create(cfg: VisionConfig, pretrained: bool) -> nn.Module:
    kwargs: dict = {"num_classes": 0, "global_pool": ""}
    pcfg = timm.models.get_pretrained_cfg(cfg.model) if timm.is_model(cfg.model) else None
    if pcfg is not None and pcfg.fixed_input_size:  # ViT-like: position embeddings are sized for img_size
        kwargs["img_size"] = cfg.image_size
    return timm.create_model(cfg.model, pretrained=pretrained, **kwargs)


def build_backbone(cfg: VisionConfig) -> nn.Module:
    """timm model returning feature maps (B, C, h, w) or tokens (B, N, C), ready to train as `cfg` says."""
    if cfg.pretrained == "true":
        try:
            model = _create(cfg, pretrained=True)
        except Exception as err:  # hub errors have many types (offline, DNS, HTTP, missing weights)
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise OSError(
                f"cannot get pretrained weights for timm model '{cfg.model}': the model hub is unreachable or "
                f"has none ({type(err).__name__}: {first[:200]}); download a .safetensors file elsewhere and pass "
                "it as a local file: policy.vision.pretrained=/path/to/weights.safetensors"
            ) from err
    else:
        model = _create(cfg, pretrained=False)
        if cfg.pretrained != "false":
            load_backbone_weights(model, cfg.pretrained)
    norm = cfg.norm
    if norm == "auto":
        norm = "frozen" if cfg.pretrained != "false" else "group"
    if norm == "group":
        model = batchnorm_to_groupnorm(model)
    elif norm == "frozen":
        model = freeze_batch_norm_2d(model)
    freeze_backbone(model, cfg.freeze)
    if cfg.lora_rank > 0:
        add_lora(model, cfg.lora_rank)
    return model


def load_backbone_weights(model: nn.Module, path: str | Path) -> None:
    """Load a .safetensors state_dict into `model`, strictly.

    Tolerated: classifier-head keys in the file (the backbone has no head), missing BatchNorm
    `num_batches_tracked` counters, and a ViT `pos_embed` of another grid size (resampled, as timm does).
    Anything else that does not match raises one ValueError line naming the keys.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights file not found: {path} (policy.vision.pretrained)")
    if path.suffix != ".safetensors":
        raise ValueError(f"pretrained weights must be a .safetensors file (never pickle), got {path}")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"cannot read safetensors file {path}: {err}") from None
    heads = model.pretrained_cfg.get("classifier") or ()
    heads = (heads,) if isinstance(heads, str) else tuple(heads)
    state = {k: v for k, v in state.items() if not any(k == h or k.startswith(h + ".") for h in heads)}
    own = model.state_dict()
    pos = state.get("pos_embed")
    if pos is not None and "pos_embed" in own and pos.shape != own["pos_embed"].shape and pos.ndim == 3:
        from timm.layers import resample_abs_pos_embed

        prefix = 0 if getattr(model, "no_embed_class", False) else getattr(model, "num_prefix_tokens", 1)
        state["pos_embed"] = resample_abs_pos_embed(pos, list(model.patch_embed.grid_size),
                                                    num_prefix_tokens=prefix)  # (1, prefix + h*w, C)
    missing = [k for k in own if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in own]
    mismatched = [f"{k} {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                  for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or mismatched:
        def _few(keys: list[str]) -> str:
            return ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")

        parts = [f"{name} [{_few(keys)}]" for name, keys in
                 (("missing", missing), ("unexpected", unexpected), ("mismatched", mismatched)) if keys]
        raise ValueError(f"weights in {path} do not fit timm model "
                         f"'{model.pretrained_cfg.get('architecture', type(model).__name__)}': " + "; ".join(parts))
    model.load_state_dict(state, strict=False)  # strictness checked above, num_batches_tracked may be absent


def _group_count(channels: int) -> int:
    groups = max(1, channels // 16)
    while channels % groups:
        groups -= 1
    return groups


def batchnorm_to_groupnorm(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm2d (and timm BatchNormAct2d) by GroupNorm of 16 channels a group, affine kept."""
    if isinstance(module, nn.BatchNorm2d):  # BatchNormAct2d is one too
        c = module.num_features
        gn = GroupNormAct(c, _group_count(c), eps=module.eps, affine=module.affine, apply_act=False)
        if isinstance(module, BatchNormAct2d):  # keep its fused activation / drop-block
            gn.act, gn.drop = module.act, module.drop
        if module.affine:
            gn.weight.data.copy_(module.weight.data)
            gn.bias.data.copy_(module.bias.data)
        return gn
    for name, child in module.named_children():
        new = batchnorm_to_groupnorm(child)
        if new is not child:
            module.add_module(name, new)
    return module


def last_stage(model: nn.Module) -> str:
    """Module name of the last timm feature stage that owns parameters (resnet: layer4; ViT: blocks.<L-1>)."""
    info = getattr(model, "feature_info", None)
    if not info:
        raise ValueError(f"timm model {type(model).__name__} has no feature_info; cannot find its last stage")
    names = [n for n, _ in model.named_parameters()]
    for entry in reversed(list(info)):
        if any(n.startswith(entry["module"] + ".") for n in names):
            return entry["module"]
    raise ValueError(f"no feature stage of timm model {type(model).__name__} owns parameters")


def freeze_backbone(model: nn.Module, mode: str) -> None:
    """none: all trainable; all: nothing; all_but_last_stage: the last stage and every parameter after it."""
    if mode not in FREEZE_MODES:
        raise ValueError(f"config key 'policy.vision.freeze': must be one of {FREEZE_MODES}")
    if mode == "none":
        return
    if mode == "all":
        model.requires_grad_(False)
        return
    stage = last_stage(model)
    params = list(model.named_parameters())
    # timm registers modules in forward order, so the last stage is followed only by the final norm / head
    start = next(i for i, (n, _) in enumerate(params) if n.startswith(stage + "."))
    for i, (_, p) in enumerate(params):
        p.requires_grad_(i >= start)


def lora_targets(model: nn.Module) -> list[str]:
    """Linear layers when the model has any (transformer blocks: qkv, proj, fc1, fc2), else Conv2d layers
    without groups (peft's conv LoRA cannot take depthwise convs)."""
    linear = [n for n, m in model.named_modules() if isinstance(m, nn.Linear)]
    if linear:
        return linear
    return [n for n, m in model.named_modules() if isinstance(m, nn.Conv2d) and m.groups == 1]


def add_lora(model: nn.Module, rank: int) -> nn.Module:
    """Inject peft LoRA adapters (alpha = rank, so scale 1) in place; only `lora_` parameters train."""
    try:
        from peft import LoraConfig, inject_adapter_in_model
    except ImportError:
        raise ImportError("policy.vision.lora_rank > 0 needs peft: pip install peft") from None
    targets = lora_targets(model)
    if not targets:
        raise ValueError(f"timm model {type(model).__name__} has no Linear or Conv2d layer for LoRA")
    model.requires_grad_(False)
    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=rank, lora_dropout=0.0, target_modules=targets), model)
    for name, p in model.named_parameters():
        p.requires_grad_("lora_" in name)
    return model


# ---- encoder ----------------------------------------------------------------------------------------------
class VisionEncoder(nn.Module):
    """Multi-camera, multi-timestep images -> observation tokens and a pooled vector.

    Per camera c and timestep t the backbone gives P spatial tokens (CNN feature map cells h*w, or ViT patch
    tokens; prefix tokens such as CLS are dropped so both kinds mean the same). Each token is projected to D
    and gets three learned embeddings added: camera c, timestep t and spatial position p (cross-attention is
    order-blind, so without them the DiT could not tell cameras, frames or image regions apart).
        tokens  (B, n_cam * To * P, D), ordered camera-major, then time, then space
        pooled  (B, D) = MLP(concat over cameras of the mean of that camera's tokens)
    Images are (B, To, 3, H, W), uint8 or float in [0, 1]; they are resized to image_size if needed and
    normalized with the backbone's pretrained mean/std.

    Robots with different camera sets (`masked`): per camera a presence mask (B,) says which samples have it.
    The backbone only sees the present samples' images (an absent camera's pixels are never read, so batch
    statistics cannot leak either), an absent camera's tokens are flagged False in the returned token mask
    (the policy masks them out of the cross-attention), its slot in the pooling MLP's input is zero, and a
    sample with no camera at all gets a zero pooled vector. So an absent camera contributes exactly nothing.
    """

    def __init__(self, cfg: VisionConfig, out_dim: int, obs_horizon: int):
        super().__init__()
        if not cfg.cameras:
            raise ValueError("config key 'policy.vision.cameras': a VisionEncoder needs at least one camera")
        self.cfg, self.cameras, self.obs_horizon = cfg, list(cfg.cameras), obs_horizon
        self._compiled = _CompiledBackbones()  # policy.vision.compile's graphs, per backbone
        first = build_backbone(cfg)
        if cfg.shared:
            self.backbones = nn.ModuleDict({"shared": first})
        else:  # one load (or download), then copies
            self.backbones = nn.ModuleDict({c: first if i == 0 else copy.deepcopy(first)
                                            for i, c in enumerate(self.cameras)})
        data = timm.data.resolve_model_data_config(first)
        self.register_buffer("mean", torch.tensor(data["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(data["std"]).view(1, 3, 1, 1), persistent=False)
        self.num_prefix = int(getattr(first, "num_prefix_tokens", 0))
        self.output_fmt = str(getattr(first, "output_fmt", "NCHW"))
        was_training = first.training
        with torch.no_grad():  # one dry run finds the token count P and width C of any timm model
            probe = self._tokens(first.eval(), torch.zeros(1, 3, cfg.image_size, cfg.image_size),
                                 compiled=False)  # (1, P, C)
        first.train(was_training)
        self.num_patches, feat_dim = int(probe.shape[1]), int(probe.shape[2])
        n = len(self.cameras)
        self.proj = nn.Linear(feat_dim, out_dim)
        self.cam_emb = nn.Parameter(torch.zeros(n, out_dim))
        self.time_emb = nn.Parameter(torch.zeros(obs_horizon, out_dim))
        self.pos_emb = nn.Parameter(torch.zeros(self.num_patches, out_dim))
        self.pool = nn.Sequential(nn.Linear(n * out_dim, out_dim), nn.SiLU(), nn.Linear(out_dim, out_dim))
        self.initialize_weights()
        self.train()

    def initialize_weights(self) -> None:
        """Init outside the backbone (which timm or the checkpoint initialised)."""
        for emb in (self.cam_emb, self.time_emb, self.pos_emb):
            nn.init.normal_(emb, std=0.02)

    @property
    def num_tokens(self) -> int:
        return len(self.cameras) * self.obs_horizon * self.num_patches

    def train(self, mode: bool = True) -> VisionEncoder:
        """Frozen parts stay in eval mode: a fully frozen backbone entirely, and BatchNorm layers whose affine
        parameters are frozen (so their running statistics do not drift either)."""
        super().train(mode)
        for backbone in self.backbones.values():
            if self.cfg.freeze == "all":
                backbone.eval()
                continue
            for m in backbone.modules():
                if isinstance(m, _BatchNorm) and m.weight is not None and not m.weight.requires_grad:
                    m.eval()
        return self

    def _backbone_fn(self, backbone: nn.Module):
        """The backbone's forward: compiled with frozen weights (cfg.compile, no gradient), else the module.
        The compiled graph holds the weights as constants, so a weight change (version or storage of any
        parameter or buffer) drops every compiled graph (torch.compiler.reset) and compiles again."""
        if not (self.cfg.compile and not torch.is_grad_enabled()):
            return backbone
        stamp = tuple((t._version, t.data_ptr()) for t in itertools.chain(backbone.parameters(), backbone.buffers()))
        hit = self._compiled.get(id(backbone))
        if hit is None or hit[0] is not backbone or hit[1] != stamp:
            if hit is not None:
                log.info("vision backbone weights changed since it was compiled: compiling again")
                torch.compiler.reset()
                self._compiled.clear()
            compiled = torch.compile(backbone.forward)

            def frozen(x: torch.Tensor) -> torch.Tensor:
                # inductor reads `freezing` when it compiles (first call, recompiles), and only from its
                # global config: torch.compile(options={"freezing": True}) does not reach it
                with torch._inductor.config.patch(freezing=True):
                    return compiled(x)

            hit = (backbone, stamp, frozen)
            self._compiled[id(backbone)] = hit
        return hit[2]

    def _tokens(self, backbone: nn.Module, x: torch.Tensor, compiled: bool = True) -> torch.Tensor:
        """Pixels (M, 3, S, S) -> spatial tokens (M, P, C) float32 (the backbone runs in cfg.backbone_dtype)."""
        grad = torch.is_grad_enabled() and self.cfg.freeze != "all"  # a frozen backbone needs no graph
        with torch.set_grad_enabled(grad):
            fn = self._backbone_fn(backbone) if compiled else backbone
            if self.cfg.backbone_dtype == "bf16":
                with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16):
                    feat = fn(x)
                feat = feat.float()
            else:
                feat = fn(x)
        if feat.ndim == 4 and self.output_fmt == "NHWC":  # e.g. swin
            return rearrange(feat, "m h w c -> m (h w) c")  # (M, P, C)
        if feat.ndim == 4:
            return rearrange(feat, "m c h w -> m (h w) c")  # (M, P, C)
        if feat.ndim == 3:
            return feat[:, self.num_prefix:]  # (M, P, C) patch tokens, CLS / register tokens dropped
        raise ValueError(f"timm model '{self.cfg.model}' returned features of shape {tuple(feat.shape)}")

    def _pixels(self, cam: str, images: torch.Tensor) -> torch.Tensor:
        """(B, To, 3, H, W) uint8 or float in [0, 1] -> normalized (B*To, 3, S, S)."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"camera '{cam}': images must be (B, To, 3, H, W), got {tuple(images.shape)}")
        if images.shape[1] != self.obs_horizon:
            raise ValueError(f"camera '{cam}': {images.shape[1]} frames, obs_horizon is {self.obs_horizon}")
        return self._frames(rearrange(images, "b t c h w -> (b t) c h w"))  # (B*To, 3, S, S)

    def _frames(self, x: torch.Tensor) -> torch.Tensor:
        """Frames (M, 3, H, W) uint8 or float in [0, 1] -> normalized (M, 3, S, S)."""
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        s = self.cfg.image_size
        if x.shape[-2:] != (s, s):
            x = F.interpolate(x, size=(s, s), mode="bilinear", antialias=True, align_corners=False)  # (M, 3, S, S)
        return (x - self.mean) / self.std

    # ---- the two halves: per-frame backbone features (frozen or not) and the trainable rest --------------
    @property
    def feature_dim(self) -> int:
        """C, the width of the backbone's per-frame tokens (the input of `proj`)."""
        return self.proj.in_features

    def frame_features(self, frames: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Single frames {camera: (M_c, 3, H, W)} -> backbone tokens {camera: (M_c, P, C)}: everything of the
        encoder that looks at one frame alone, before any projection. One backbone call for all cameras when
        the backbone is shared. These are what a rollout reuses across calls and what `dit-data embed`
        stores; `head` turns them into the policy's tokens and pooled vector."""
        cams = [c for c in self.cameras if c in frames]
        pixels = [self._frames(frames[c]) for c in cams]
        if not cams:
            return {}
        if self.cfg.shared:
            feats = self._tokens(self.backbones["shared"], torch.cat(pixels)).split([len(x) for x in pixels])
        else:
            feats = [self._tokens(self.backbones[c], x) for c, x in zip(cams, pixels)]
        return dict(zip(cams, feats))

    def head(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone tokens (B, n, To, P, C) -> tokens (B, n_cam * To * P, D), pooled (B, D)."""
        tokens = self.proj(feats.to(self.proj.weight.dtype))  # (B, n, To, P, D)
        tokens = (tokens + self.cam_emb[:, None, None] + self.time_emb[:, None]
                  + self.pos_emb)  # (B, n, To, P, D) + (n, 1, 1, D) + (To, 1, D) + (P, D)
        per_cam = tokens.mean(dim=(2, 3))  # (B, n, D)
        pooled = self.pool(rearrange(per_cam, "b n d -> b (n d)"))  # (B, D)
        return rearrange(tokens, "b n t p d -> b (n t p) d"), pooled  # (B, N, D), (B, D)

    def stack_features(self, features: dict[str, torch.Tensor]) -> torch.Tensor:
        """{camera: (B, To, P, C)} (e.g. cached) -> (B, n, To, P, C), checking shapes."""
        missing = [c for c in self.cameras if c not in features]
        if missing:
            raise ValueError(f"features lack camera(s) {missing}; got {sorted(features)}")
        want = (self.obs_horizon, self.num_patches, self.feature_dim)
        for c in self.cameras:
            if features[c].ndim != 4 or tuple(features[c].shape[1:]) != want:
                raise ValueError(f"camera '{c}': features must be (B, {', '.join(map(str, want))}), "
                                 f"got {tuple(features[c].shape)}")
        return torch.stack([features[c] for c in self.cameras], dim=1)  # (B, n, To, P, C)

    def forward(self, images: dict[str, torch.Tensor] | None = None,
                features: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """images {camera: (B, To, 3, H, W)} -> tokens (B, n_cam * To * P, D), pooled (B, D).
        Cameras not in cfg.cameras are ignored. `features` {camera: (B, To, P, C)} (the backbone's tokens,
        e.g. cached or reused from an earlier call) replace the images and the backbone call."""
        if features is not None:
            return self.head(self.stack_features(features))
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"images lack camera(s) {missing}; got {sorted(images)}")
        batch = images[self.cameras[0]].shape[0]
        pixels = [self._pixels(c, images[c]) for c in self.cameras]  # n x (B*To, 3, S, S)
        if self.cfg.shared:  # one backbone call for every camera
            feats = self._tokens(self.backbones["shared"], torch.cat(pixels))  # (n*B*To, P, C)
        else:
            feats = torch.cat([self._tokens(self.backbones[c], x) for c, x in zip(self.cameras, pixels)])
        feats = rearrange(feats, "(n b t) p c -> b n t p c", n=len(self.cameras), b=batch)  # (B, n, To, P, C)
        return self.head(feats)

    def masked(self, images: dict[str, torch.Tensor] | None, present: dict[str, torch.Tensor],
               features: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`forward` for batches where some samples lack some cameras (see the class doc).

        present {camera: (B,) bool}; images {camera: (B, To, 3, H, W)} for every camera some sample has (rows
        of absent samples are ignored), or `features` {camera: (B, To, P, C)} instead (backbone tokens).
        Returns tokens (B, N, D), pooled (B, D), token mask (B, N) bool.
        """
        n, to, p = len(self.cameras), self.obs_horizon, self.num_patches
        mask = torch.stack([present[c] for c in self.cameras], dim=1)  # (B, n) bool
        b = mask.shape[0]
        rows = [present[c].nonzero(as_tuple=True)[0] for c in self.cameras]  # n x (n_c,) present samples
        given = features if features is not None else (images or {})
        missing = [c for c, r in zip(self.cameras, rows) if len(r) and c not in given]
        if missing:
            what = "features" if features is not None else "images"
            raise ValueError(f"this policy needs camera {what} {missing} in obs['{what}'] (some samples have them)")
        if features is not None:
            feats = [features[c][r] for c, r in zip(self.cameras, rows) if len(r)]  # (n_c, To, P, C) each
        else:
            pixels = [self._pixels(c, images[c][r]) if len(r) else None for c, r in zip(self.cameras, rows)]
            used = [x for x in pixels if x is not None]
            if not used:  # no sample has a camera: no backbone call
                flat = []
            elif self.cfg.shared:  # one backbone call for the present images of every camera
                flat = list(self._tokens(self.backbones["shared"], torch.cat(used)).split([len(x) for x in used]))
            else:
                flat = [self._tokens(self.backbones[c], x) for c, x in zip(self.cameras, pixels) if x is not None]
            feats = [rearrange(f, "(m t) p c -> m t p c", t=to) for f in flat]  # (n_c, To, P, C) each
        full = mask.new_zeros((b, n, to, p, self.feature_dim), dtype=self.proj.weight.dtype)  # (B, n, To, P, C)
        it = iter(feats)
        for k, r in enumerate(rows):
            if len(r):
                full[r, k] = next(it).to(full.dtype)  # (n_c, To, P, C)
        tokens = self.proj(full) + self.cam_emb[:, None, None] + self.time_emb[:, None] + self.pos_emb
        per_cam = tokens.mean(dim=(2, 3)) * mask[..., None]  # (B, n, D), absent cameras zeroed
        pooled = self.pool(rearrange(per_cam, "b n d -> b (n d)")) * mask.any(1, keepdim=True)  # (B, D)
        token_mask = mask[:, :, None].expand(b, n, to * p).reshape(b, n * to * p)  # (B, N) camera-major
        return rearrange(tokens, "b n t p d -> b (n t p) d"), pooled, token_mask


def camera_presence(cameras: list[str], serves: torch.Tensor, emb_ids: torch.Tensor,
                    image_mask: dict[str, torch.Tensor] | None) -> dict[str, torch.Tensor] | None:
    """Which samples see which camera: {camera: (B,) bool}, or None when every sample sees every camera.

    serves (E, n_cam) bool: the cameras of each embodiment; emb_ids (B,) long; image_mask {camera: (B,)} from
    the stream (padded cameras are False), optional. A sample sees a camera its robot has and its batch holds.
    """
    have = serves[emb_ids]  # (B, n_cam)
    if image_mask is not None:
        extra = [image_mask[c].to(have.device, torch.bool) if c in image_mask else torch.ones_like(have[:, k])
                 for k, c in enumerate(cameras)]
        have = have & torch.stack(extra, dim=1)
    if bool(have.all()):
        return None
    return {c: have[:, k] for k, c in enumerate(cameras)}


def embodiment_camera_sets(cameras: list[str], specs: dict[str, dict],
                           given: dict[str, list[str]] | None = None) -> dict[str, list[str]]:
    """The cameras each embodiment has, in `cameras` (policy.vision.cameras) order.

    `given[name]` (from the training data's manifests) wins; else the spec's `vision_cameras` (what a checkpoint
    recorded), limited to `cameras`; else all of `cameras` (one robot, or a policy built without camera sets).
    """
    given = dict(given or {})
    unknown = sorted(set(given) - set(specs))
    if unknown:
        raise ValueError(f"camera sets given for unknown embodiment(s) {unknown}; the policy has {sorted(specs)}")
    out = {}
    for name, spec in specs.items():
        if name in given:
            extra = [c for c in given[name] if c not in cameras]
            if extra:
                raise ValueError(f"embodiment '{name}' has camera(s) {extra} not in policy.vision.cameras {cameras}")
            have = set(given[name])
        else:
            have = set(spec.get("vision_cameras", cameras))
        out[name] = [c for c in cameras if c in have]
    return out
