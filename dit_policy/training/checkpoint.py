"""Atomic, checksummed checkpoints in a run dir; nothing in them is ever unpickled.

    runs/<name>/checkpoints/step_N/
        model.safetensors, config.yaml, normalization.json   EMA weights: Policy.from_pretrained loads them
        train_state/                                          resume only
            model.safetensors        raw (trained) weights, full state dict (FSDP: gathered on the main process)
            optimizer.safetensors    optimizer state tensors, keyed "state/<param name>/<field>"
            ema.safetensors          EMA shadow params ("shadow/<i>")
            sharded/shard-0000<r>-model-00001-of-00001.safetensors    instead of the three above (sharded format)
                                     rank r's own rows of "model/<fqn>", "optim/state/<fqn>/<field>", "ema/<fqn>"
            optimizer.json           param groups and the non-tensor state entries
            ema.json                 the EMA scalars
            scheduler.json           lr schedule state
            rng_rank<r>.json         python, numpy, torch CPU (and CUDA) generator states of rank r
            scaler.json              fp16 grad-scaler state (only with one)
        trainer.json                 {"step", "world_size", "param_groups" (tensors per optimizer group), "grad_accum", "batch_size", "data"}
        manifest.json                sha256 and size of every file above; written LAST
    runs/<name>/checkpoints/last  ->  step_N (symlink, replaced atomically)

Write order: every file goes into a hidden `.tmp-step_N/` and is fsynced, then manifest.json (itself written
to a temp name, fsynced, renamed), then the dir is renamed to `step_N` and the parent fsynced, then `last`
moves. A kill at any moment leaves either no `step_N` or a complete one; a torn or bit-flipped file fails its
checksum, so `latest_checkpoint` never picks it (it falls back to the newest intact one and says so) and
`load_checkpoint` stops with one line naming the file. Resume reads safetensors and JSON only, and only the
files the manifest lists: a pickle planted in train_state/ is never opened.

The model and optimizer states go through torch.distributed.checkpoint's get/set_*_state_dict, which work for
a plain module, DDP and FSDP alike (parameter names as keys, not positions). Two formats (train.checkpoint_format):
  - full: the state dicts gathered whole onto the main process, which writes them (the optimizer's 2x the model
    on one rank);
  - sharded (the default under FSDP): `dcp.save` with the safetensors storage writer, each rank writing its own
    DTensor rows and the offsets of each chunk in its file's header; nothing is gathered. `dcp.load` with the
    safetensors reader reads those headers (no pickled .metadata file) and copies the overlapping chunks into
    this run's own layout, so a sharded checkpoint resumes at any world size, with or without FSDP.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from accelerate import Accelerator
from diffusers.training_utils import EMAModel
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch.distributed.checkpoint import HuggingFaceStorageReader, HuggingFaceStorageWriter
from torch.distributed.checkpoint._hf_utils import CUSTOM_METADATA_KEY, _gen_file_name
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)
from torch.distributed.checkpoint.storage import WriteResult
from torch.futures import Future

from dit_policy.checksums import MANIFEST, CheckpointError, sha256, verify
from dit_policy.training import faults

FORMAT = "dit-policy-checkpoint/2"
SHARDED = "train_state/sharded"  # the sharded format's folder: one safetensors file per rank


@dataclass
class TrainState:
    """What a resume restores besides the data position.

    Args:
        model: the prepared (possibly DDP/FSDP-wrapped) policy.
        optimizer: the prepared optimizer.
        scheduler: the lr scheduler.
        ema: the EMA of the raw weights, or None.
    """

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: object
    ema: object | None = None


def checkpoints_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoints with a manifest (complete writes), oldest first; their contents are not verified here."""
    root = checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    steps = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_") and not p.is_symlink()
             and p.name[5:].isdigit() and (p / MANIFEST).is_file()]
    return sorted(steps, key=lambda p: int(p.name.split("_")[1]))


def verify_checkpoint(ckpt: str | Path) -> dict:
    """The manifest of `ckpt` after checking every listed file's size and sha256; CheckpointError otherwise."""
    return verify(ckpt)


def latest_checkpoint(run_dir: str | Path, verify: bool = True) -> Path | None:
    """The newest intact checkpoint (`last` when it verifies), else None. A damaged newer one is skipped with a
    warning naming the file, so a resume falls back to the newest checkpoint that verifies."""
    ckpts = list_checkpoints(run_dir)
    if not verify:
        return ckpts[-1] if ckpts else None
    for ckpt in reversed(ckpts):
        try:
            verify_checkpoint(ckpt)
        except CheckpointError as err:
            print(f"warning: skipping damaged checkpoint: {err}", flush=True)
            continue
        return ckpt
    return None


# ---- writing ----------------------------------------------------------------------------------------------
def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj))


def rng_state() -> dict:
    """This process's generator states as JSON-able lists."""
    np_state = np.random.get_state()
    out = {"python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
           "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
           "torch": torch.get_rng_state().tolist()}
    if torch.cuda.is_available():
        out["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return out


def set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


def _flatten_optimizer(osd: dict, to_cpu: bool = True) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, scalars = {}, {}
    for name, fields in osd["state"].items():
        for field, value in fields.items():
            if torch.is_tensor(value):
                tensors[f"state/{name}/{field}"] = value.detach().cpu().contiguous() if to_cpu else value
            else:
                scalars.setdefault(str(name), {})[field] = value
    return tensors, {"param_groups": osd["param_groups"], "scalar_state": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict = {}
    for key, value in tensors.items():
        _, rest = key.split("/", 1)
        name, field = rest.rsplit("/", 1)
        state.setdefault(name, {})[field] = value
    for name, fields in meta["scalar_state"].items():
        state.setdefault(name, {}).update(fields)
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def _base_optimizer(optimizer):
    return getattr(optimizer, "optimizer", optimizer)  # accelerate's AcceleratedOptimizer wraps the real one


def is_sharded(checkpoint_format: str, fsdp: bool) -> bool:
    """train.checkpoint_format resolved: `auto` is sharded under FSDP, full otherwise."""
    return checkpoint_format == "sharded" or (checkpoint_format == "auto" and fsdp)


def local_state(state: TrainState) -> tuple[dict[str, torch.Tensor], dict, dict | None]:
    """This rank's own rows of the model, optimizer and EMA, with no collective (DTensor shards under FSDP, whole
    tensors otherwise), flat: {"model/<fqn>", "optim/state/<fqn>/<field>", "ema/<param fqn>": tensor}; plus the
    optimizer's param groups and non-tensor entries, and the EMA's scalars (None without an EMA)."""
    opts = StateDictOptions(full_state_dict=False)
    flat = {f"model/{k}": v for k, v in get_model_state_dict(state.model, options=opts).items()}
    osd = get_optimizer_state_dict(state.model, _base_optimizer(state.optimizer), options=opts)
    tensors, optim_meta = _flatten_optimizer(osd, to_cpu=False)
    flat |= {f"optim/{k}": v for k, v in tensors.items()}
    ema_meta = None
    if state.ema is not None:
        ema_meta = {k: v for k, v in EMAModel.state_dict(state.ema).items() if k != "shadow_params"}  # no gather
        names = [n.removeprefix("module.") for n, _ in state.model.named_parameters()]  # DDP's prefix
        flat |= {f"ema/{n}": p for n, p in zip(names, state.ema.shadow_params, strict=True)}
    return flat, optim_meta, ema_meta


def _no_dist() -> bool:
    """True in a single process without a process group (dcp then warns that it assumes so: silenced)."""
    single = not (dist.is_available() and dist.is_initialized())
    if single:
        warnings.filterwarnings("ignore", message="torch.distributed is disabled, unavailable or uninitialized")
    return single


class _StreamingShardWriter(HuggingFaceStorageWriter):
    """DCP's sharded safetensors writer (the same files, names and chunk offsets in the header, which
    HuggingFaceStorageReader reads back), but each rank's file is written straight from its tensors by
    `safetensors.torch.save_file`. The stock writer first builds the whole file in memory with
    `safetensors.torch.save`, twice over (the serialized buffer, then its bytes copy): measured 2.4 GB above
    resident per rank for a 123M-parameter state (benchmarks/checkpoint_memory.py), more than the gathered save."""

    def write_data(self, plan, planner):
        tensors, offsets, results = {}, {}, []
        for item in plan.items:  # this rank's chunks; a replicated tensor is planned on one rank only
            tensor = planner.resolve_data(item).detach()
            tensor = tensor if tensor.is_cpu and tensor.is_contiguous() else tensor.cpu().contiguous()
            fqn = item.index.fqn
            tensors[fqn] = tensor
            offsets[fqn] = {"saved_offsets": list(item.tensor_data.chunk.offsets)}
            results.append(WriteResult(index=item.index, size_in_bytes=tensor.numel() * tensor.element_size(),
                                       storage_data=fqn))
        if tensors:
            name = _gen_file_name(1, 1, plan.storage_data.get("shard_index"))
            save_file(tensors, str(Path(self.path) / name), metadata={CUSTOM_METADATA_KEY: json.dumps(offsets)})
        fut: Future = Future()
        fut.set_result(results)
        return fut


def _save_sharded(flat: dict[str, torch.Tensor], folder: Path) -> None:
    """Collective: every rank writes its rows of `flat` into its own safetensors file under `folder`."""
    try:
        dcp.save(flat, storage_writer=_StreamingShardWriter(str(folder), save_distributed=True),
                 no_dist=_no_dist())
    except CheckpointException as err:  # raised on every rank when any rank's write failed
        causes = [f[0] if isinstance(f, tuple) else f for f in err.failures.values()]  # (exception, traceback)
        raise next((c for c in causes if isinstance(c, OSError)), None) or OSError(
            f"a rank failed to write its shard: {causes[0] if causes else err}") from None


def check_fits(ckpt: Path, saved: dict[str, tuple], live: dict[str, tuple]) -> None:
    """One line naming the first tensor this run has and the checkpoint lacks, or holds in another shape, or
    that the checkpoint holds and this run has not (a deeper model's blocks must not be dropped silently)."""
    first = lambda keys: sorted(keys, key=lambda k: not k.startswith("model/"))  # noqa: E731 (weights first)
    missing = first(k for k in live if k not in saved)
    extra = first(k for k in saved if k not in live)
    wrong = first(k for k in live if k in saved and tuple(saved[k]) != live[k])
    if missing or extra or wrong:
        more = len(missing) + len(extra) + len(wrong) - 1
        why = (f"it has no {missing[0]}" if missing else f"it holds {extra[0]}, which this run has not" if extra
               else f"{wrong[0]} is {list(saved[wrong[0]])} there and {list(live[wrong[0]])} here")
        raise CheckpointError(f"checkpoint {ckpt}: its train_state does not fit this run's model: {why}"
                              + (f" (and {more} more)" if more else ""))


def _load_sharded(ckpt: Path, listed: set[str], state: TrainState, groups: list[int] | None = None) -> None:
    """Collective: fill `state` from the sharded train_state of `ckpt`, at this run's world size and layout
    (`groups`: the checkpoint's tensors per optimizer group, checked against this run's)."""
    folder = ckpt / SHARDED
    on_disk = sorted(str(p.relative_to(ckpt)) for p in folder.iterdir())
    stray = [f for f in on_disk if f not in listed]
    if stray:  # the reader opens every *.safetensors in the folder: only manifest-checked files may be there
        raise CheckpointError(f"checkpoint {ckpt} holds {stray[0]}, which its manifest does not list; not "
                              "reading it")
    flat, _, _ = local_state(state)  # the targets: this run's own rows, loaded in place
    reader = HuggingFaceStorageReader(str(folder))
    try:
        saved = {k: tuple(m.size) for k, m in reader.read_metadata().state_dict_metadata.items()}  # headers only
        kinds = {k.split("/", 1)[0] for k in flat}  # an EMA the run no longer keeps is not a mismatch
        saved = {k: v for k, v in saved.items() if k.split("/", 1)[0] in kinds}
    except (OSError, SafetensorError, ValueError, KeyError) as err:
        raise CheckpointError(f"checkpoint {ckpt}: its sharded train_state is unreadable: {err}") from None
    check_fits(ckpt, saved, {k: tuple(v.shape) for k, v in flat.items()})
    _check_groups(ckpt, groups, state.optimizer)
    dcp.load(flat, storage_reader=reader, no_dist=_no_dist())
    opts = StateDictOptions(full_state_dict=False)
    set_model_state_dict(state.model, {k[6:]: v for k, v in flat.items() if k.startswith("model/")}, options=opts)
    osd = _unflatten_optimizer({k[6:]: v for k, v in flat.items() if k.startswith("optim/")},
                               _read_json(ckpt / "train_state" / "optimizer.json"))
    set_optimizer_state_dict(state.model, _base_optimizer(state.optimizer), osd, options=opts)
    if state.ema is not None:
        shadow = [v for k, v in flat.items() if k.startswith("ema/")]  # in parameter order, as local_state made it
        state.ema.load_state_dict({**_read_json(ckpt / "train_state" / "ema.json"), "shadow_params": shadow})


def save_checkpoint(accelerator: Accelerator, run_dir: str | Path, step: int, write_inference, state: TrainState,
                    trainer: dict | None = None, keep: int = 0, sharded: bool = False) -> Path:
    """Collective: every process calls it. `write_inference(dir)` writes the EMA policy (main process only);
    `trainer` (JSON) joins {"step", "world_size"} in trainer.json; `sharded` picks the format (module doc).
    A failing write (e.g. a full disk) raises CheckpointError naming the file and leaves every earlier checkpoint
    and `last` as they were."""
    root = checkpoints_dir(run_dir)
    final, tmp = root / f"step_{step}", root / f".tmp-step_{step}"
    if sharded:  # this rank's rows only: nothing is gathered
        flat, optim_meta, ema_meta = local_state(state)
    else:
        opts = StateDictOptions(full_state_dict=True, cpu_offload=True)
        model_sd = get_model_state_dict(state.model, options=opts)  # collective under FSDP
        optim_sd = get_optimizer_state_dict(state.model, _base_optimizer(state.optimizer), options=opts)
        esd = state.ema.state_dict() if state.ema is not None else None  # collective: FSDP shadows are gathered
        ema_meta = {k: v for k, v in esd.items() if k != "shadow_params"} if esd is not None else None
    ts = tmp / "train_state"

    def prepare() -> None:
        if accelerator.is_main_process:
            root.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(tmp, ignore_errors=True)
            ts.mkdir(parents=True)  # before any rank writes its RNG state into it

    def write_files() -> None:
        _write_json(ts / f"rng_rank{accelerator.process_index}.json", rng_state())
        if sharded:
            _save_sharded(flat, tmp / SHARDED)  # collective: every rank writes its own file
        if not accelerator.is_main_process:
            return
        if not sharded:
            save_file({k: v.contiguous() for k, v in model_sd.items()}, str(ts / "model.safetensors"))
        faults.point(f"ckpt_{step}_files")  # a kill or failing write half-way through the files
        if sharded:
            meta = optim_meta
        else:  # the full state dicts are on the main process only (cpu_offload)
            tensors, meta = _flatten_optimizer(optim_sd)
            save_file(tensors, str(ts / "optimizer.safetensors"))
            if esd is not None:
                save_file({f"shadow/{i}": p.detach().cpu().contiguous() for i, p in enumerate(esd["shadow_params"])},
                          str(ts / "ema.safetensors"))
        _write_json(ts / "optimizer.json", meta)
        _write_json(ts / "scheduler.json", state.scheduler.state_dict())
        if ema_meta is not None:
            _write_json(ts / "ema.json", ema_meta)
        if accelerator.scaler is not None:
            _write_json(ts / "scaler.json", accelerator.scaler.state_dict())
        write_inference(tmp)
        _write_json(tmp / "trainer.json", {"step": step, "world_size": accelerator.num_processes,
                                           "format": FORMAT, "state": "sharded" if sharded else "full",
                                           "param_groups": _group_sizes(state.optimizer), **(trainer or {})})

    def commit() -> None:
        if accelerator.is_main_process:
            _commit(root, tmp, final, step, keep)

    for phase in (prepare, write_files, commit):  # every rank learns after each phase whether all succeeded
        error = None
        try:
            phase()
        except OSError as err:
            error = CheckpointError(f"writing checkpoint file {getattr(err, 'filename', None) or tmp} failed: "
                                    f"{err.strerror or err}; earlier checkpoints are untouched")
        ok = accelerator.reduce(torch.tensor([0.0 if error else 1.0], device=accelerator.device), reduction="sum")
        if error is None and float(ok) < accelerator.num_processes:
            error = CheckpointError(f"another process failed to write checkpoint {tmp}; earlier checkpoints are "
                                    "untouched")
        if error is not None:
            if accelerator.is_main_process and not final.exists():
                shutil.rmtree(tmp, ignore_errors=True)
            raise error
    accelerator.wait_for_everyone()
    return final


def _commit(root: Path, tmp: Path, final: Path, step: int, keep: int) -> None:
    """manifest.json last (temp + fsync + rename), then the dir rename, then `last` (main process)."""
    files = {}
    for path in sorted(p for p in tmp.rglob("*") if p.is_file()):
        _fsync(path)
        files[str(path.relative_to(tmp))] = {"sha256": sha256(path), "bytes": path.stat().st_size}
    faults.point(f"ckpt_{step}_manifest")
    part = tmp / (MANIFEST + ".part")
    _write_json(part, {"format": FORMAT, "step": step, "files": files})
    _fsync(part)
    os.replace(part, tmp / MANIFEST)
    _fsync(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    _fsync(root)
    faults.point(f"ckpt_{step}_link")
    point_last(final)
    if keep > 0:
        for old in list_checkpoints(root.parent)[:-keep]:
            shutil.rmtree(old)


def point_last(ckpt: Path) -> None:
    """Move `last` to `ckpt` atomically (a symlink renamed over the old one); main process only."""
    root = ckpt.parent
    link_tmp = root / ".last-tmp"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    link_tmp.symlink_to(ckpt.name)
    os.replace(link_tmp, root / "last")
    _fsync(root)


# ---- reading ----------------------------------------------------------------------------------------------
def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint file {path} is unreadable: {err}") from None


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as err:
        raise CheckpointError(f"checkpoint file {path} is unreadable: {err}") from None


def read_trainer(ckpt: str | Path) -> dict:
    """trainer.json of a verified checkpoint: {"step", "world_size", ...}."""
    info = _read_json(Path(ckpt) / "trainer.json")
    if not isinstance(info, dict) or not isinstance(info.get("step"), int):
        raise CheckpointError(f"checkpoint file {Path(ckpt) / 'trainer.json'} has no integer 'step'")
    return info


def _group_sizes(optimizer) -> list[int]:
    """Tensors per parameter group of the (accelerate-wrapped) optimizer: what a resume must rebuild."""
    return [len(g["params"]) for g in _base_optimizer(optimizer).param_groups]


def _check_groups(ckpt: Path, saved: list[int] | None, optimizer) -> None:
    """CheckpointError unless the checkpoint's optimizer groups (None: not recorded) are this run's."""
    live = _group_sizes(optimizer)
    if saved is not None and saved != live:
        raise CheckpointError(f"checkpoint {ckpt} holds optimizer parameter groups of {saved} tensors, this run "
                              f"builds {live}: resume with the settings the run started with "
                              f"(train.weight_decay_on, finetune.pretrained_lr_scale, finetune.mode)")


def load_checkpoint(accelerator: Accelerator, ckpt: Path, state: TrainState) -> dict:
    """Verify `ckpt`, restore `state` and this rank's RNG (when the checkpoint has this rank's); returns
    trainer.json plus "rng_restored". Only manifest-listed safetensors/JSON files are read."""
    ckpt = Path(ckpt)
    manifest = verify_checkpoint(ckpt)
    ts = ckpt / "train_state"
    listed = set(manifest["files"])
    sharded = any(f.startswith(SHARDED + "/") for f in listed)
    tensors = () if sharded else ("model.safetensors", "optimizer.safetensors")
    for name in (*tensors, "optimizer.json", "scheduler.json"):
        if f"train_state/{name}" not in listed:
            raise CheckpointError(f"checkpoint {ckpt} has no train_state/{name} to resume from")
    if state.ema is not None and "train_state/ema.json" not in listed:
        raise CheckpointError(f"checkpoint {ckpt} has no train_state/ema.json but the run has an EMA")
    info = read_trainer(ckpt)
    if sharded:
        _load_sharded(ckpt, listed, state, info.get("param_groups"))
    else:
        opts = StateDictOptions(full_state_dict=True)
        model_sd = _read_tensors(ts / "model.safetensors")
        live = get_model_state_dict(state.model, options=StateDictOptions(full_state_dict=False))  # no gather
        check_fits(ckpt, {k: tuple(v.shape) for k, v in model_sd.items()}, {k: tuple(v.shape) for k, v in live.items()})
        _check_groups(ckpt, info.get("param_groups"), state.optimizer)
        set_model_state_dict(state.model, model_sd, options=opts)
        osd = _unflatten_optimizer(_read_tensors(ts / "optimizer.safetensors"), _read_json(ts / "optimizer.json"))
        set_optimizer_state_dict(state.model, _base_optimizer(state.optimizer), osd, options=opts)
        if state.ema is not None:
            if "train_state/ema.safetensors" not in listed:
                raise CheckpointError(f"checkpoint {ckpt} has no train_state/ema.safetensors but the run has an EMA")
            shadow = _read_tensors(ts / "ema.safetensors")
            params = [shadow[f"shadow/{i}"].to(accelerator.device) for i in range(len(shadow))]
            state.ema.load_state_dict({**_read_json(ts / "ema.json"), "shadow_params": params})
    state.scheduler.load_state_dict(_read_json(ts / "scheduler.json"))
    if accelerator.scaler is not None and "train_state/scaler.json" in listed:
        accelerator.scaler.load_state_dict(_read_json(ts / "scaler.json"))
    rng = f"train_state/rng_rank{accelerator.process_index}.json"
    info["rng_restored"] = rng in listed and info.get("world_size") == accelerator.num_processes
    if info["rng_restored"]:
        set_rng_state(_read_json(ckpt / rng))
    return info
