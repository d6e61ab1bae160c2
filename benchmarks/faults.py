"""What each fault does to a debug-sized training run; prints one JSON object (the faults table).

    python benchmarks/faults.py --config configs/debug.yaml [--data DIR] [--kills 3] [--rate 0.25] [--seed 0]
                                [--steps 6] [--only kill9,damaged,...] [key=value ...]

Faults (each a real `train.py` process, driven through DIT_POLICY_FAULT; see dit_policy/training/faults.py):
    kill9       kill -9 at K random points (after a step, or inside a checkpoint write), resume=true after each;
                steps lost per kill, final weights bit-identical to an uninterrupted run
    damaged     the newest checkpoint bit-flipped, the one before torn: never chosen as last, one-line error
                naming the file, resume=true falls back to the newest intact one and says so
    corrupt     corrupt samples and truncated shards injected at rate p into a copy of the data (the ceiling
                data.max_corrupt_fraction lifted, then set to 0.05, where the run must stop): a single pass
                counts exactly the injected ones and yields every other window; training on it continues;
                a source whose shards are all bad is an error
    worker      a DataLoader worker killed mid-run: the run stops at once with one line; resume=true finishes
    nan         a NaN in one batch: the run stops naming the step and the batch keys; the checkpoint before
                stays intact
    disk        an OSError (ENOSPC) inside a checkpoint write: a clear error, earlier checkpoints intact, resume
    ddp_rank    one of two DDP ranks killed: the launch ends (the other rank does not hang), resume finishes
Nothing here is timed except how long the launch of a killed DDP rank took to end.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from dit_policy.training.checkpoint import (  # noqa: E402
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    verify_checkpoint,
)

FAULTS = ("kill9", "damaged", "corrupt", "worker", "nan", "disk", "ddp_rank")
LAUNCH_2 = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(REPO / "launch/cpu_2proc.yaml")]


class Runner:
    """`train.py` runs of one config under a run root, with or without an injected fault."""

    def __init__(self, config: str, run_root: Path, overrides: list[str]):
        self.config, self.run_root, self.overrides = config, run_root, overrides

    def __call__(self, name: str, extra: list[str] = (), fault: str | None = None, rank: int | None = None,
                 world: int = 1, timeout: int = 900) -> subprocess.CompletedProcess:
        env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
        env.pop("DIT_POLICY_FAULT", None)
        env.pop("DIT_POLICY_FAULT_RANK", None)
        if fault:
            env["DIT_POLICY_FAULT"] = fault
        if rank is not None:
            env["DIT_POLICY_FAULT_RANK"] = str(rank)
        launch = LAUNCH_2 if world == 2 else [sys.executable]
        cmd = [*launch, str(REPO / "train.py"), "--config", self.config, *self.overrides,
               f"run_root={self.run_root}", f"name={name}", *extra]
        return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)

    def run_dir(self, name: str) -> Path:
        return self.run_root / name


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in proc.stderr.strip().splitlines() if line.startswith("error:")]


def weights(ckpt: Path) -> dict:
    return load_file(str(ckpt / "train_state" / "model.safetensors")) | {
        f"ema.{k}": v for k, v in load_file(str(ckpt / "model.safetensors")).items()}


def identical(a: Path, b: Path) -> bool:
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def must(proc: subprocess.CompletedProcess, what: str) -> None:
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")


def ckpt_steps(run: Path) -> list[int]:
    return [int(c.name.split("_")[1]) for c in list_checkpoints(run)]


# ---- faults -----------------------------------------------------------------------------------------------
def fault_kill9(run: Runner, steps: int, every: int, kills: int, rng: random.Random, reference: Path) -> dict:
    phases = ("files", "manifest", "link")
    candidates = [(k, "step", None) for k in range(1, steps)] + [
        (k, "ckpt", p) for k in range(every, steps + 1, every) for p in phases]
    # one kill per drawn step (a second kill at a step the resumed run has passed would never fire), each at a
    # random point of that step: after it, or inside its checkpoint write where it writes one
    at = sorted(rng.sample(sorted({c[0] for c in candidates}), min(kills, len({c[0] for c in candidates}))))
    chosen = [rng.choice([c for c in candidates if c[0] == k]) for k in at]
    rows = []
    for k, kind, phase in chosen:
        point = f"step_{k}" if kind == "step" else f"ckpt_{k}_{phase}"
        proc = run("kill9", ["resume=true"], fault=f"kill@{point}")
        saved = ckpt_steps(run.run_dir("kill9"))
        resumed_from = max(saved) if saved else 0
        rows.append({"point": point, "in_checkpoint_write": kind == "ckpt", "returncode": proc.returncode,
                     "killed": proc.returncode == -9, "resumes_from_step": resumed_from,
                     "steps_lost": k - resumed_from})
    final = run("kill9", ["resume=true"])
    must(final, "the final resume after the kills")
    survived = sum(r["killed"] for r in rows)
    return {"injected": len(rows), "survived": survived if final.returncode == 0 else 0, "kills": rows,
            "steps_lost": [r["steps_lost"] for r in rows],
            "bit_identical": identical(run.run_dir("kill9") / "checkpoints" / f"step_{steps}", reference)}


def flip_a_bit(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def fault_damaged(run: Runner, steps: int, every: int, reference_run: Path) -> dict:
    name = "damaged"
    shutil.copytree(reference_run, run.run_dir(name), symlinks=True)
    ckpts = run.run_dir(name) / "checkpoints"
    newest, before = ckpts / f"step_{steps}", ckpts / f"step_{steps - every}"
    flip_a_bit(newest / "train_state" / "optimizer.safetensors")
    torn = before / "model.safetensors"
    torn.write_bytes(torn.read_bytes()[: torn.stat().st_size // 2])
    errors = []
    for ckpt in (newest, before):
        try:
            verify_checkpoint(ckpt)
            errors.append(None)
        except CheckpointError as err:
            errors.append(str(err))
    chosen = latest_checkpoint(run.run_dir(name))
    proc = run(name, ["resume=true"])
    must(proc, "resume after damaging checkpoints")
    fallback = f"step_{steps - 2 * every}"
    return {"injected": 2, "kinds": ["bit flip in the newest", "torn file in the one before"],
            "never_chosen_as_last": chosen is not None and chosen.name == fallback,
            "errors": errors, "errors_one_line": all(e and "\n" not in e for e in errors),
            "errors_name_the_file": bool(errors[0] and "optimizer.safetensors" in errors[0]
                                         and errors[1] and "model.safetensors" in errors[1]),
            "fallback_logged": "skipping damaged checkpoint" in proc.stdout and "Resumed from" in proc.stdout,
            "resumed_from": fallback, "survived": 2 if proc.returncode == 0 else 0, "steps_lost": [2 * every],
            "bit_identical": identical(newest, reference_run / "checkpoints" / f"step_{steps}")}


def _rewrite_shard(path: Path, bad_keys: set[str]) -> None:
    """Rewrite a shard with the state.npy of `bad_keys` replaced by bytes that are no .npy."""
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar if m.isfile()]
    with tarfile.open(path, "w") as out:
        for m, data in members:
            if m.name.split(".", 1)[0] in bad_keys and m.name.endswith(".state.npy"):
                data = b"not a numpy array"
                m.size = len(data)
            out.addfile(m, io.BytesIO(data))


def _single_pass(root: Path, order: str) -> tuple[int, list[str]]:
    """(corrupt records counted, window keys) of one pass with no corrupt ceiling (this measures skipping)."""
    from data_tools.shards import load_manifest
    from dit_policy.data.mixture import build_stream, embodiments_and_normalizers

    m = load_manifest(root)
    specs, norms = embodiments_and_normalizers([m], "mean_std", "min_max")
    stream = build_stream([str(root)], [m], [1.0], "weights", norms, [specs[0]["name"]], 2, 8, 16, 1, seed=0,
                          resample=False, order=order, max_corrupt_fraction=1.0)
    keys = [k for b in stream for k in b["key"]]
    return stream.corrupt, keys


def fault_corrupt(run: Runner, data: Path, rate: float, rng: random.Random, workdir: Path) -> dict:
    from data_tools.shards import load_manifest
    from dit_policy.data.stream import shard_urls

    damaged = workdir / "corrupt_data"
    shutil.copytree(data, damaged)
    shards = [Path(u) for u in shard_urls(damaged, load_manifest(damaged))]
    truncated = [s for s in shards if rng.random() < rate] or [shards[0]]
    truncated = truncated[: max(1, len(shards) - 1)]  # keep one readable shard
    bad_samples: list[str] = []
    for s in shards:
        if s in truncated:
            continue
        with tarfile.open(s) as tar:
            keys = list(dict.fromkeys(m.name.split(".", 1)[0] for m in tar if m.isfile()))
        bad = {k for k in keys if rng.random() < rate}
        if bad:
            _rewrite_shard(s, bad)
            bad_samples += sorted(bad)
    if not bad_samples:  # at least one of each kind
        s = next(s for s in shards if s not in truncated)
        with tarfile.open(s) as tar:
            key = next(m.name.split(".", 1)[0] for m in tar if m.isfile())
        _rewrite_shard(s, {key})
        bad_samples.append(key)
    clean_counts = {o: _single_pass(data, o) for o in ("part", "global")}
    for s in truncated:
        size = s.stat().st_size
        with open(s, "r+b") as f:
            f.truncate(size // 2 - (size // 2) % 512 + 100)
    injected = len(bad_samples) + len(truncated)
    lost = {k for s in truncated for k in _shard_keys(data, s.name)} | set(bad_samples)
    passes = {}
    for order, (_, clean_keys) in clean_counts.items():
        counted, keys = _single_pass(damaged, order)
        expect = [k for k in clean_keys if k.rsplit(":", 1)[0] not in lost]
        passes[order] = {"counted": counted, "windows_kept_exactly": sorted(keys) == sorted(expect),
                         "windows_lost": len(clean_keys) - len(keys)}
    proc = run("corrupt", [f"data.root={damaged}", "train.steps=2", "train.ckpt_every=2",
                           "data.max_corrupt_fraction=1.0"])
    # the same data under a 5% ceiling: the run must stop with one line naming the shards
    ceiling = run("corrupt_ceiling", [f"data.root={damaged}", "train.steps=2", "train.ckpt_every=2",
                                      "data.max_corrupt_fraction=0.05"])
    all_bad = workdir / "all_bad"
    shutil.copytree(data, all_bad)
    for s in shard_urls(all_bad, load_manifest(all_bad)):
        Path(s).write_bytes(Path(s).read_bytes()[:700])
    bad_run = run("all_bad", [f"data.root={all_bad}", "train.steps=2", "train.ckpt_every=2"])
    return {"rate": rate, "injected": injected, "corrupt_samples": len(bad_samples),
            "truncated_shards": len(truncated), "shards": len(shards),
            "skipped_counted": {o: p["counted"] for o, p in passes.items()},
            "skipped_equals_injected": all(p["counted"] == injected for p in passes.values()),
            "other_windows_all_kept": all(p["windows_kept_exactly"] for p in passes.values()),
            "steps_lost": [], "windows_lost": passes["part"]["windows_lost"],
            "training_continued": proc.returncode == 0, "survived": injected if proc.returncode == 0 else 0,
            "ceiling_0.05": {"returncode": ceiling.returncode, "error": (error_lines(ceiling) or [None])[-1]},
            "all_bad_source": {"returncode": bad_run.returncode, "error": (error_lines(bad_run) or [None])[-1]}}


def _shard_keys(root: Path, shard_name: str) -> list[str]:
    shard = next(root.rglob(shard_name))
    with tarfile.open(shard) as tar:
        return list(dict.fromkeys(m.name.split(".", 1)[0] for m in tar if m.isfile()))


def fault_in_run(run: Runner, name: str, fault: str, at_step: int, steps: int, reference: Path,
                 extra: list[str] = ()) -> dict:
    """A fault that stops the run with a one-line error; then resume=true to the end."""
    proc = run(name, list(extra), fault=fault)
    errors = error_lines(proc)
    kept = ckpt_steps(run.run_dir(name))
    intact = True
    for c in list_checkpoints(run.run_dir(name)):
        try:
            verify_checkpoint(c)
        except CheckpointError:
            intact = False
    last = run.run_dir(name) / "checkpoints" / "last"
    last_name = last.resolve().name if last.is_symlink() else None
    resumed = run(name, [*extra, "resume=true"])
    final = run.run_dir(name) / "checkpoints" / f"step_{steps}"
    return {"injected": 1, "returncode": proc.returncode, "error": errors[-1] if errors else None,
            "error_one_line": len(errors) == 1, "checkpoints_left": kept, "checkpoints_intact": intact,
            "steps_lost": [at_step - max(kept, default=0)],
            "last_points_at": last_name,
            "survived": int(resumed.returncode == 0 and proc.returncode == 2),
            "bit_identical": resumed.returncode == 0 and identical(final, reference)}


def fault_ddp_rank(run: Runner, steps: int, kill_step: int) -> dict:
    full = run("ddp_full", world=2)
    must(full, "the uninterrupted 2-process run")
    t0 = time.time()
    proc = run("ddp_kill", fault=f"kill@step_{kill_step}", rank=1, world=2, timeout=600)
    ended_s = time.time() - t0
    tail = [line.strip() for line in proc.stderr.splitlines() if "exitcode" in line or "Signal 9" in line]
    kept = ckpt_steps(run.run_dir("ddp_kill"))
    resumed = run("ddp_kill", ["resume=true"], world=2)
    final = run.run_dir("ddp_kill") / "checkpoints" / f"step_{steps}"
    return {"injected": 1, "killed_rank": 1, "at_step": kill_step, "launch_returncode": proc.returncode,
            "launch_ended_s": round(ended_s, 1), "error": tail[:4],
            "checkpoints_left": kept, "steps_lost": [kill_step - max(kept, default=0)],
            "survived": int(proc.returncode != 0 and resumed.returncode == 0),
            "bit_identical": resumed.returncode == 0 and identical(
                final, run.run_dir("ddp_full") / "checkpoints" / f"step_{steps}")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/debug.yaml")
    ap.add_argument("--data", default=None, help="dataset dir (default: generate a tiny MetaWorld one)")
    ap.add_argument("--kills", type=int, default=3)
    ap.add_argument("--rate", type=float, default=0.25, help="corrupt sample / truncated shard rate p")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--ckpt-every", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=",".join(FAULTS), help=f"comma list of {FAULTS}")
    ap.add_argument("--run-root", default=None)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    only = args.only.split(",")
    unknown = set(only) - set(FAULTS)
    if unknown:
        raise SystemExit(f"error: unknown fault(s) {sorted(unknown)}; choose from {FAULTS}")
    work = Path(args.run_root or tempfile.mkdtemp(prefix="faults_"))
    data = Path(args.data) if args.data else work / "data"
    if not (data / "manifest.json").is_file():
        from data_tools.metaworld_gen import generate_metaworld

        generate_metaworld(data, suite="mt10", episodes_per_task=3, workers=1, seed=0,
                           tasks=["reach-v3", "drawer-close-v3"], episodes_per_shard=2, progress=False)
    steps, every = args.steps, args.ckpt_every
    if steps < 3 * every:
        raise SystemExit(f"error: --steps {steps} must be >= 3 x --ckpt-every ({every}): the damaged fault needs "
                         "three checkpoints")
    base = [f"data.root={data}", "data.generate.enabled=false", f"train.steps={steps}", f"train.ckpt_every={every}",
            "train.keep_checkpoints=0", "train.threads=1", *args.overrides]
    run = Runner(args.config, work / "runs", base)
    rng = random.Random(args.seed)
    ref = run("reference")
    must(ref, "the uninterrupted run")
    reference = run.run_dir("reference")
    ref_last = reference / "checkpoints" / f"step_{steps}"
    out: dict = {"benchmark": "faults", "config": args.config, "steps": steps, "ckpt_every": every,
                 "seed": args.seed, "faults": {}}
    mid = every + 1  # a step after the first checkpoint
    for f in only:
        if f == "kill9":
            res = fault_kill9(run, steps, every, args.kills, rng, ref_last)
        elif f == "damaged":
            res = fault_damaged(run, steps, every, reference)
        elif f == "corrupt":
            res = fault_corrupt(run, data, args.rate, rng, work)
        elif f == "worker":
            ref_w = run("reference_w1", ["data.num_workers=1"])
            must(ref_w, "the uninterrupted run with one DataLoader worker")
            res = fault_in_run(run, "worker", f"kill_worker@batch_{mid - 1}", mid - 1, steps,
                               run.run_dir("reference_w1") / "checkpoints" / f"step_{steps}", ["data.num_workers=1"])
        elif f == "nan":
            res = fault_in_run(run, "nan", f"nan@batch_{mid - 1}", mid - 1, steps, ref_last)
        elif f == "disk":
            res = fault_in_run(run, "disk", f"oserror@ckpt_{2 * every}_files", 2 * every, steps, ref_last)
        else:
            res = fault_ddp_rank(run, steps, mid)
        out["faults"][f] = res
        print(f"{f}: injected {res['injected']}, survived {res['survived']}, bit-identical "
              f"{res.get('bit_identical')}", file=sys.stderr, flush=True)
    out["table"] = [{"fault": f, "injected": r["injected"], "survived": r["survived"],
                     "steps_lost": r["steps_lost"], "bit_identical": r.get("bit_identical")}
                    for f, r in out["faults"].items()]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
