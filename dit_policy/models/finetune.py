"""Fine-tuning a pretrained checkpoint (`init_from`), possibly on a new robot with other state/action dims.

build_finetune_policy(cfg, specs, normalizers, run_dir) -> Policy
    embodiments  the checkpoint's robots first (adapters and normalizers kept, so the result still serves
                 them), then the data's new robots (fresh adapters, normalizers from their dataset manifests).
                 A data robot with a checkpoint robot's name but other dims is an error naming both.
    weights      every tensor of the new model whose name and shape are in the checkpoint is loaded (trunk,
                 text-side projections, old adapters, vision encoder); new robots' adapters are created;
                 vision tensors whose shapes do not fit are created fresh. Any other shape mismatch is an error
                 naming the tensor and both shapes. The shape-changing policy settings (type, horizons, DiT
                 dims, text encoder, ...) must equal the checkpoint's: a conflict names the config key.
    report       loaded / created / skipped (in the checkpoint, unused) tensors and what trains, written to
                 <run_dir>/init_report.json and summarised in one printed line.

Modes (`finetune.mode`), applied to parameters that would train anyway (a frozen vision backbone stays frozen):
    full               every parameter trains.
    adapters           only the new robots' EmbodimentAdapters (state encoder: mlp, pos, pool; action_in and
                       action_out, or head_out for mlp_bc). Trunk, text projections, vision, old adapters frozen.
    adapters_and_head  adapters + the trunk's output head, `trunk.final_adaLN` (the Linear D -> 2D that gives the
                       shift/scale of the final norm from the condition; the DiT paper's FinalLayer modulation;
                       its output Linear is the per-robot `action_out`, already an adapter).
    lora               adapters + peft LoRA (finetune.lora_rank / lora_alpha) on every Linear of the trunk's
                       self-attention, cross-attention and FFN (q, kv, proj, fc1, fc2; in an MoE FFN the fc1 /
                       fc2 of every expert and of the shared expert, not the router); the base trunk is frozen.
                       Saved checkpoints merge W + (alpha / r) B A into plain weights (`merge_trunk_lora`), so
                       `Policy.from_pretrained` loads them without peft; train_state/ keeps the LoRA form (resume).
In every mode, a tensor created fresh (not in the checkpoint, e.g. a new vision encoder or `null_lang`) trains,
and the adapters of checkpoint robots absent from the data stay frozen (they get no gradient, and DDP needs every
trainable parameter to reach the loss). Frozen parameters are outside the optimizer, and diffusers' EMA copies
them verbatim, so they are bit-identical to the checkpoint's in every saved checkpoint.

Resume (`resume=true` with a checkpoint in the run dir) rebuilds the same model from the run's own newest
checkpoint and <run_dir>/init_report.json, without reading `init_from`; accelerate then restores the weights.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch
from torch import nn

from dit_policy.config import Config, ConfigError, PolicyConfig
from dit_policy.data.normalize import Normalizer
from dit_policy.models.dit import dit_dims
from dit_policy.models.io import read_checkpoint
from dit_policy.models.lora import merge_trunk_lora  # noqa: F401 - re-exported
from dit_policy.models.moe import expert_hidden
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint

REPORT_NAME = "init_report.json"
HEAD_PREFIX = "trunk.final_adaLN."
# q, kv, proj of both attentions; fc1, fc2 of the dense FFN or of every expert (and the shared one) of an MoE
# FFN. Not the MoE router: it stays as pretrained (a rank-r update of a D -> E map is no saving).
LORA_TARGET = re.compile(r"blocks\.\d+\.((attn|cross)\.(q|kv|proj)|mlp\.((experts\.\d+|shared)\.)?fc[12])")


# ---- the checkpoint -------------------------------------------------------------------------------------
def resolve_init_from(path: str | Path) -> Path:
    """A checkpoint dir (model.safetensors + config.yaml + normalization.json), or a run dir -> its newest."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"init_from: checkpoint not found: {path}")
    if (path / "checkpoints").is_dir():  # a run dir
        ckpt = latest_checkpoint(path)
        if ckpt is None:
            raise FileNotFoundError(f"init_from: run dir {path} holds no complete checkpoint")
        return ckpt
    return path.resolve()


def read_init_checkpoint(path: str | Path):
    """read_checkpoint with errors that say they come from init_from (one line, naming the path)."""
    ckpt = resolve_init_from(path)
    try:
        return ckpt, *read_checkpoint(ckpt)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"init_from: {err}") from None
    except ValueError as err:
        raise ValueError(f"init_from: {err}") from None


def _shape_settings(p: PolicyConfig) -> dict:
    """The policy settings that decide tensor shapes (or how trunk weights are read), as dotted keys."""
    out = {"policy.type": p.type, "policy.obs_horizon": p.obs_horizon, "policy.action_horizon": p.action_horizon,
           "policy.text_encoder": p.text_encoder}
    if p.type == "dit":
        dims = dit_dims(p.dit.size, p.dit.width, p.dit.depth, p.dit.heads)
        out |= {f"policy.dit.{k}": dims[k] for k in ("width", "depth", "heads")}
        out["policy.dit.mlp_ratio"] = p.dit.mlp_ratio
        moe = p.dit.moe  # expert count / width / placement decide shapes; the router decides how they are read
        out["policy.dit.moe.experts"] = moe.experts
        if moe.enabled:
            out |= {f"policy.dit.moe.{k}": getattr(moe, k)
                    for k in ("top_k", "every", "router", "router_cond", "shared_expert")}
            out["policy.dit.moe.expert_hidden"] = expert_hidden(dims["width"], p.dit.mlp_ratio, moe)
    else:
        out |= {"policy.mlp_hidden": p.mlp_hidden, "policy.mlp_layers": p.mlp_layers}
    return out


def config_conflicts(user: PolicyConfig, ckpt: PolicyConfig) -> list[tuple[str, object, object]]:
    """(key, this run's value, the checkpoint's value) for every shape-changing setting that differs."""
    mine, theirs = _shape_settings(user), _shape_settings(ckpt)
    if mine["policy.type"] != theirs["policy.type"]:
        return [("policy.type", mine["policy.type"], theirs["policy.type"])]
    return [(k, mine.get(k), theirs.get(k)) for k in {**mine, **theirs} if mine.get(k) != theirs.get(k)]


def merge_embodiments(ck_specs: list[dict], ck_norms: dict[str, Normalizer], specs: list[dict],
                      norms: dict[str, Normalizer], where: Path) -> tuple[list[dict], dict[str, Normalizer], list]:
    """The checkpoint's robots (kept as they are) + the data's new ones; returns (specs, normalizers, new)."""
    out_specs, out_norms, new = [dict(e) for e in ck_specs], dict(ck_norms), []
    known = {e["name"]: e for e in ck_specs}
    for e in specs:
        name = e["name"]
        if name not in known:
            out_specs.append(dict(e))
            out_norms[name] = norms[name]
            new.append(name)
            continue
        have = (int(known[name]["state_dim"]), int(known[name]["action_dim"]))
        got = (int(e["state_dim"]), int(e["action_dim"]))
        if got != have:
            raise ValueError(f"embodiment '{name}' has state/action dims {got[0]}/{got[1]} in the data but "
                             f"{have[0]}/{have[1]} in the init_from checkpoint {where}; give the new robot "
                             f"its own name (manifest embodiment.name)")
        ck_norms[name].warn_if_differs(norms[name], f"the dataset of '{name}'")
    return out_specs, out_norms, new


# ---- which tensors come from where ------------------------------------------------------------------------
def load_plan(own: dict[str, torch.Tensor], ckpt: dict[str, torch.Tensor], new: list[str]) -> dict:
    """Sort the new model's tensors into loaded / created and the checkpoint's unused ones into skipped.

    Returns {"loaded", "created", "skipped", "notes", "mismatched"}; `mismatched` lists (name, checkpoint shape,
    model shape) of needed tensors no rule covers (the caller raises).
    """
    new_prefixes = tuple(f"adapters.{n}." for n in new)
    loaded, created, notes, mismatched = [], [], {}, []
    for k, v in own.items():
        if k.startswith(new_prefixes):
            created.append(k)
            notes[k] = "new embodiment adapter"
        elif k not in ckpt:
            created.append(k)
            notes[k] = "not in the checkpoint"
        elif tuple(ckpt[k].shape) == tuple(v.shape):
            loaded.append(k)
        elif k.startswith("vision."):  # vision encoders load where shapes fit (e.g. another camera count)
            created.append(k)
            notes[k] = f"shape {tuple(v.shape)} != checkpoint {tuple(ckpt[k].shape)}: created fresh"
        else:
            mismatched.append((k, tuple(ckpt[k].shape), tuple(v.shape)))
    skipped = [k for k in ckpt if k not in own or (k in notes and k.startswith("vision."))]
    mismatched.sort(key=lambda m: not m[0].startswith("trunk."))  # name the trunk first: it is what must fit
    return {"loaded": loaded, "created": created, "skipped": skipped, "notes": notes, "mismatched": mismatched}


# ---- a new robot's adapter from an old one's ----------------------------------------------------------------
def _match(kind: str, new_names: list[str], old_names: list[str], given: dict[str, str], old: str) -> dict:
    """new dim index -> (old dim index, sign): equal names, then the explicit map (which overrides); an old
    name written '-name' means the opposite direction (e.g. a gripper opening vs a gripper closure)."""
    key, a = f"finetune.{kind}_map", "an" if kind == "action" else "a"
    for n, o in given.items():
        if n not in new_names:
            raise ConfigError(f"config key '{key}': '{n}' is not {a} {kind} name of the new robot (it has "
                              f"{new_names})")
        if o.removeprefix("-") not in old_names:
            raise ConfigError(f"config key '{key}': '{o}' is not {a} {kind} name of '{old}' (it has {old_names})")
    pairs = {n: n for n in new_names if n in old_names} | dict(given)
    return {new_names.index(n): (old_names.index(o.removeprefix("-")), -1.0 if o.startswith("-") else 1.0)
            for n, o in pairs.items()}


def init_adapter_from(policy: Policy, new: str, old: str, state_map: dict, action_map: dict) -> dict:
    """Start robot `new`'s adapter as a copy of checkpoint robot `old`'s (finetune.adapter_init).

    Tensors that do not depend on a robot's dims are copied whole; per matched dim (equal names, then
    state_map / action_map), the state encoder's input column, action_in's column and action_out's (or
    head_out's) row, negated for a '-name' match. Both robots' states and actions are normalized, so a matched
    dim means the same units to the trunk. Unmatched new dims keep their fresh weights.
    Returns {"from", "state", "action" (new name -> old name), "copied" (tensor names)} for the load report.
    """
    if old not in policy.adapters:
        raise ConfigError(f"config key 'finetune.adapter_init': '{old}' is not a robot of the init_from "
                          f"checkpoint (it has {[n for n in policy.embodiment_names if n != new]})")
    e_new, e_old = policy.embodiments[new], policy.embodiments[old]
    s_idx = _match("state", list(e_new["state_names"]), list(e_old["state_names"]), state_map, old)
    a_idx = _match("action", list(e_new["action_names"]), list(e_old["action_names"]), action_map, old)
    src, dst = policy.adapters[old].state_dict(), policy.adapters[new].state_dict()
    s_new, s_old, s_sign = _columns(s_idx)
    a_new, a_old, a_sign = _columns(a_idx)
    horizon = policy.action_horizon
    copied = []
    with torch.no_grad():
        for k, v in dst.items():
            w = src[k]
            if k == "state_enc.mlp.0.weight":  # (D, S): input columns (a flipped dim, a negated column)
                v[:, s_new] = w[:, s_old] * s_sign
            elif k == "action_in.weight":  # (D, A): input columns
                v[:, a_new] = w[:, a_old] * a_sign
            elif k == "action_out.weight":  # (A, D): output rows
                v[a_new] = w[a_old] * a_sign[:, None]
            elif k == "action_out.bias":  # (A,)
                v[a_new] = w[a_old] * a_sign
            elif k.startswith("head_out."):  # (H * A, hidden), (H * A,): output rows per horizon step
                vv, ww = v.view(horizon, -1, *v.shape[1:]), w.view(horizon, -1, *w.shape[1:])
                sign = a_sign.view(-1, *([1] * (ww.dim() - 2)))
                vv[:, a_new] = ww[:, a_old] * sign
            elif v.shape == w.shape:
                v.copy_(w)
            else:
                continue
            copied.append(f"adapters.{new}.{k}")
    return {"from": old, "copied": copied,
            "state": {e_new["state_names"][n]: ("-" if sg < 0 else "") + e_old["state_names"][o]
                      for n, (o, sg) in s_idx.items()},
            "action": {e_new["action_names"][n]: ("-" if sg < 0 else "") + e_old["action_names"][o]
                       for n, (o, sg) in a_idx.items()}}


def _columns(idx: dict[int, tuple[int, float]]) -> tuple[list[int], list[int], torch.Tensor]:
    """{new: (old, sign)} -> new indices, old indices, signs (n,)."""
    return list(idx), [o for o, _ in idx.values()], torch.tensor([sg for _, sg in idx.values()])


# ---- what trains --------------------------------------------------------------------------------------------
def lora_targets(trunk: nn.Module) -> list[str]:
    """Names (inside the trunk) of the attention and FFN Linear layers of every DiT block (LoRA-wrapped or not)."""
    return [n for n, m in trunk.named_modules() if LORA_TARGET.fullmatch(n)
            and isinstance(getattr(m, "base_layer", m), nn.Linear)]


def add_trunk_lora(policy: Policy, rank: int, alpha: float) -> list[str]:
    """Inject peft LoRA into the trunk's attention/FFN Linears in place; returns the new (lora_) tensor names."""
    from peft import LoraConfig, inject_adapter_in_model

    before = set(policy.state_dict())
    targets = lora_targets(policy.trunk)
    frozen = {n: p.requires_grad for n, p in policy.named_parameters()}
    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=targets),
                            policy.trunk)
    for name, p in policy.named_parameters():  # peft touches requires_grad: restore, then open the lora_ ones
        p.requires_grad_("lora_" in name or frozen.get(name.replace(".base_layer.", "."), False))
    return sorted(set(policy.state_dict()) - before - {k for k in policy.state_dict() if ".base_layer." in k})


def apply_mode(policy: Policy, mode: str, new: list[str], in_data: list[str], created: list[str]) -> None:
    """Set requires_grad for `mode` (see the module doc); LoRA itself is added by `add_trunk_lora`."""
    absent = tuple(f"adapters.{n}." for n in policy.embodiment_names if n not in in_data)
    new_prefixes = tuple(f"adapters.{n}." for n in new)
    fresh = set(created)
    for name, p in policy.named_parameters():
        if not p.requires_grad:  # frozen by the policy config itself (e.g. policy.vision.freeze)
            continue
        if name.startswith(absent):
            train = False
        elif mode == "full":
            train = True
        else:
            train = name in fresh or name.startswith(new_prefixes) or (
                mode == "adapters_and_head" and name.startswith(HEAD_PREFIX))
        p.requires_grad_(train)


def param_groups(policy: nn.Module, lr: float, pretrained_lr_scale: float = 1.0) -> list[dict]:
    """AdamW groups of the trainable parameters: those loaded from init_from at lr * pretrained_lr_scale, the
    rest (fresh adapters, LoRA, anything created) at lr. One group when nothing was loaded or the scale is 1."""
    loaded = getattr(policy, "pretrained_tensors", set())
    named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
    old = [p for n, p in named if n in loaded]
    fresh = [p for n, p in named if n not in loaded]
    if pretrained_lr_scale == 1.0 or not old:
        return [{"params": [p for _, p in named], "lr": lr}]
    return [g for g in ({"params": fresh, "lr": lr}, {"params": old, "lr": lr * pretrained_lr_scale})
            if g["params"]]


def count_params(policy: nn.Module) -> tuple[int, int]:
    """(trainable, total) parameter elements."""
    params = list(policy.parameters())
    return sum(p.numel() for p in params if p.requires_grad), sum(p.numel() for p in params)


# ---- the entry point used by the training loop ------------------------------------------------------------
def build_finetune_policy(cfg: Config, specs: list[dict], normalizers: dict[str, Normalizer], run_dir: Path,
                          resume_from: Path | None = None, main_process: bool = True,
                          embodiment_cameras: dict[str, list[str]] | None = None) -> Policy:
    """The policy of a run with `cfg.init_from`: checkpoint robots + the data's new ones, weights loaded,
    `cfg.finetune.mode` applied. `resume_from` (the run's own newest checkpoint) rebuilds the same model
    without reading init_from (accelerate restores the weights). `embodiment_cameras` (the data's robots'
    cameras) overrides what the checkpoint recorded; a state-only checkpoint's robots have no cameras."""
    ft, in_data = cfg.finetune, [e["name"] for e in specs]
    report_path = Path(run_dir) / REPORT_NAME
    if resume_from is not None:
        try:
            prev = json.loads(report_path.read_text())
            new, created, mode = list(prev["embodiments"]["new"]), list(prev["created"]), prev["mode"]
        except (OSError, ValueError, KeyError) as err:
            raise ValueError(f"resuming fine-tune run {run_dir} needs its {REPORT_NAME}: {err}") from None
        if mode != ft.mode:
            raise ConfigError(f"config key 'finetune.mode': '{ft.mode}' but run {run_dir} was started with "
                              f"'{mode}'; a resumed run keeps its mode")
        scale = prev.get("pretrained_lr_scale", 1.0)
        if scale != ft.pretrained_lr_scale:  # the optimizer's param groups would not match train_state/
            raise ConfigError(f"config key 'finetune.pretrained_lr_scale': {ft.pretrained_lr_scale} but run "
                              f"{run_dir} was started with {scale}; a resumed run keeps it")
        _, all_specs, all_norms, _ = read_checkpoint(resume_from)
        policy = Policy(cfg.policy, all_specs, all_norms, embodiment_cameras)
        apply_mode(policy, ft.mode, new, in_data, created)
        if ft.mode == "lora":
            add_trunk_lora(policy, ft.lora_rank, ft.lora_alpha)
        policy.pretrained_tensors = set(prev.get("loaded", []))
        return policy

    ckpt_path, ck_cfg, ck_specs, ck_norms, ck_sd = read_init_checkpoint(cfg.init_from)
    if not ck_cfg.vision.cameras:  # its robots never saw a camera
        ck_specs = [{**e, "vision_cameras": []} for e in ck_specs]
    all_specs, all_norms, new = merge_embodiments(ck_specs, ck_norms, specs, normalizers, ckpt_path)
    policy = Policy(cfg.policy, all_specs, all_norms, embodiment_cameras)
    plan = load_plan(policy.state_dict(), ck_sd, new)
    conflicts = config_conflicts(cfg.policy, ck_cfg)
    if conflicts:
        key, mine, theirs = conflicts[0]
        shown = f"; e.g. tensor '{plan['mismatched'][0][0]}' is {plan['mismatched'][0][1]} there but " \
                f"{plan['mismatched'][0][2]} here" if plan["mismatched"] else ""
        raise ConfigError(f"config key '{key}': {mine!r} conflicts with the init_from checkpoint {ckpt_path} "
                          f"({theirs!r}); it must match the pretrained trunk{shown}")
    if plan["mismatched"]:
        k, theirs, mine = plan["mismatched"][0]
        more = f" (+{len(plan['mismatched']) - 1} more)" if len(plan["mismatched"]) > 1 else ""
        raise ValueError(f"init_from {ckpt_path}: tensor '{k}' has shape {theirs} in the checkpoint but {mine} "
                         f"in the model{more}")
    missing, unexpected = policy.load_state_dict({k: ck_sd[k] for k in plan["loaded"]}, strict=False)
    assert sorted(missing) == sorted(plan["created"]) and not unexpected, (missing, unexpected)
    adapter_init = None
    if ft.adapter_init:
        if not new:
            raise ConfigError("config key 'finetune.adapter_init': the data has no new robot to initialize "
                              f"(its robots {in_data} are all in the checkpoint)")
        inits = [init_adapter_from(policy, n, ft.adapter_init, ft.state_map, ft.action_map) for n in new]
        adapter_init = inits[0] if len(inits) == 1 else inits

    apply_mode(policy, ft.mode, new, in_data, plan["created"])
    lora_tensors = add_trunk_lora(policy, ft.lora_rank, ft.lora_alpha) if ft.mode == "lora" else []
    policy.pretrained_tensors = set(plan["loaded"])  # for finetune.pretrained_lr_scale (param_groups)
    n_train, n_total = count_params(policy)
    if n_train == 0:
        raise ConfigError(f"config key 'finetune.mode': '{ft.mode}' leaves nothing to train (the data's robots "
                          f"{in_data} are all in the checkpoint); use mode=full, adapters_and_head or lora")
    report = {
        "init_from": str(ckpt_path), "mode": ft.mode, "pretrained_lr_scale": ft.pretrained_lr_scale,
        "embodiments": {"checkpoint": [e["name"] for e in ck_specs], "new": new, "in_data": in_data},
        "adapter_init": adapter_init,
        "loaded": plan["loaded"], "created": plan["created"], "skipped": plan["skipped"], "notes": plan["notes"],
        "lora": {"rank": ft.lora_rank, "alpha": ft.lora_alpha, "targets": lora_targets(policy.trunk),
                 "tensors": lora_tensors} if ft.mode == "lora" else None,
        "trainable": {"params": n_train, "total": n_total,
                      "tensors": [n for n, p in policy.named_parameters() if p.requires_grad]},
    }
    if main_process:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=1))
        print(f"init_from {ckpt_path}: loaded {len(plan['loaded'])} tensors, created {len(plan['created'])} "
              f"(new embodiments {new}), skipped {len(plan['skipped'])}; finetune.mode={ft.mode}: "
              f"{n_train:,} of {n_total:,} parameters train ({100 * n_train / n_total:.1f}%); "
              + (f"adapters start from '{ft.adapter_init}' ({len(inits[0]['state'])} state, "
                 f"{len(inits[0]['action'])} action dims matched); " if ft.adapter_init else "") +
              f"report: {report_path}", flush=True)
    return policy
