"""CALVIN-protocol instruction chains on OGBench `scene-v0`: sampling, running, scoring, resumable results.

CALVIN (Mees et al., `calvin_agent/evaluation/multistep_sequences.py`) scores a policy on chains of 5
instructions drawn by `get_sequences`: every chain starts from a symbolic scene state, each instruction's
precondition holds after the ones before it (their symbolic effects applied), no task repeats, and the
draw is seeded. A chain stops at its first failure; the figures are the average number of subtasks done in
a row ("avg_len") and the fraction of chains that complete at least k subtasks, k = 1..5.

Here, on the ogbench-scene suite:
  symbolic state  `SymbolicState`: drawer and window open / closed / ajar, both locks, and where the cube is
                  (a named table spot, elsewhere on the table, or in the drawer), read from the env's real
                  scene (`ogbench_env.scene_state`) with the subtasks' own success checks
                  (`ogbench_env.subtask_success`). A subtask's precondition is `ogbench_env.feasible_subtasks`
                  of a representative scene of the state (`representative`); its effect is `EFFECTS`.
  start           chain i resets the scene with eval seed `episode_seed("eval", seed, 6_000_000 + i)` (the
                  data-collection reset randomizes locks, drawer, window and cube) and starts from that
                  reset's symbolic state; the workers run the same reset (the backend's env task
                  "calvin:<subtasks>", `ogbench_backend.reset_chain_env_task`).
  draw            uniform over every valid 5-subtask sequence from the start state, the distribution of
                  CALVIN's rejection sampling (`np.random.choice(tasks, 5, replace=False)` until valid), drawn
                  exactly from the enumerated sequences with `np.random.default_rng([seed, i])`: chain i does
                  not depend on how many chains are drawn, so 50 chains are the first 50 of 1000.
  step limit      CALVIN gives each subtask 360 steps at 30 Hz (12 s); the scene runs at 20 Hz (control
                  timestep 0.05 s), so 12 s = 240 steps (`calvin_step_limit`).
  success         a subtask's success check; every goal but the chain's last must hold for
                  `ogbench_backend.HOLD_STEPS` steps in a row (a drawer pushed within tolerance is still
                  moving), inside the subtask's budget, before the next instruction is given.
  instructions    train paraphrase i (round-robin) of every subtask of chain i.
  avg_len CI      normal approximation: mean +- 1.96 * sd / sqrt(n) (sample sd), clipped to [0, 5].

Results: one JSON line per finished chain (`RESULTS_FILE` in the report dir), flushed as each chain ends; a
rerun reads the finished chains back (a torn last line is dropped) and runs only the rest.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dit_policy.envs import ogbench_env as og
from dit_policy.envs.ogbench_backend import HOLD_STEPS, reset_chain_env_task

CHAIN_LENGTH = 5
DEFAULT_CHAINS = 50  # CALVIN evaluates 1000; 50 fits this CPU
CALVIN_STEPS, CALVIN_FPS = 360, 30  # CALVIN's per-subtask budget (EP_LEN) and control rate
RESULTS_FILE = "calvin_chains.jsonl"
_SEED_OFFSET = 6_000_000  # chain reset seeds: disjoint from the suite's subtask and OGBench-task episodes
CI_METHOD = "normal approximation: mean +- 1.96 sd/sqrt(n), clipped to [0, chain length]"


def calvin_step_limit(fps: float = og.EMBODIMENT["fps"]) -> int:
    """CALVIN's per-subtask budget (360 steps at 30 Hz = 12 s) in steps of an env running at `fps`."""
    return int(round(CALVIN_STEPS * fps / CALVIN_FPS))


# --- symbolic state ------------------------------------------------------------------------------------

SLIDES = ("open", "closed", "ajar")
CUBE_PLACES = (*og.CUBE_SPOTS, "table", "in_drawer")  # a named spot, elsewhere on the table, in the drawer


@dataclass(frozen=True)
class SymbolicState:
    """What the subtasks' preconditions and success checks see of the scene."""

    drawer: str  # SLIDES
    window: str  # SLIDES
    drawer_unlocked: bool  # button 0
    window_unlocked: bool  # button 1
    cube: str  # CUBE_PLACES


def all_states() -> list[SymbolicState]:
    """Every symbolic state (3 * 3 * 2 * 2 * 5 = 180)."""
    return [
        SymbolicState(d, w, bool(dl), bool(wl), c)
        for d in SLIDES
        for w in SLIDES
        for dl in (0, 1)
        for wl in (0, 1)
        for c in CUBE_PLACES
    ]


def symbolic_state(scene: og.SceneState) -> SymbolicState:
    """The symbolic state of a real scene (`ogbench_env.scene_state(env)`), read with the subtask checks."""

    def slide(name: str) -> str:
        if og.subtask_success(scene, f"open_{name}"):
            return "open"
        return "closed" if og.subtask_success(scene, f"close_{name}") else "ajar"

    if scene.cube_in_drawer:
        cube = "in_drawer"
    else:
        cube = next((s for s in og.CUBE_SPOTS if og.subtask_success(scene, f"move_cube_{s}")), "table")
    return SymbolicState(
        slide("drawer"), slide("window"), scene.button_states[0] == 1, scene.button_states[1] == 1, cube
    )


_SLIDE_POS = {  # "ajar": the middle of the joint range
    "drawer": {"open": og.DRAWER_OPEN, "closed": og.DRAWER_CLOSED, "ajar": og.DRAWER_OPEN / 2},
    "window": {"open": og.WINDOW_OPEN, "closed": og.WINDOW_CLOSED, "ajar": og.WINDOW_OPEN / 2},
}
_OFF_SPOT_XYZ = (0.30, 0.20, og.CUBE_Z)  # on the table, >= 10 cm from every named spot
_IN_DRAWER_XYZ = (og.DRAWER_CUBE_X, -0.30, og.DRAWER_CUBE_Z)


def representative(state: SymbolicState) -> og.SceneState:
    """A scene with this symbolic state (slides at their end or middle, the cube at its spot)."""
    if state.cube in og.CUBE_SPOTS:
        cube = (*og.CUBE_SPOTS[state.cube], og.CUBE_Z)
    else:
        cube = _IN_DRAWER_XYZ if state.cube == "in_drawer" else _OFF_SPOT_XYZ
    return og.SceneState(
        cube_pos=np.array(cube, np.float64),
        button_states=(int(state.drawer_unlocked), int(state.window_unlocked)),
        drawer_pos=float(_SLIDE_POS["drawer"][state.drawer]),
        window_pos=float(_SLIDE_POS["window"][state.window]),
        cube_in_drawer=state.cube == "in_drawer",
    )


# subtask -> the symbolic change it makes (field, value)
EFFECTS: dict[str, tuple[str, Any]] = {
    "open_drawer": ("drawer", "open"),
    "close_drawer": ("drawer", "closed"),
    "open_window": ("window", "open"),
    "close_window": ("window", "closed"),
    "unlock_drawer": ("drawer_unlocked", True),
    "lock_drawer": ("drawer_unlocked", False),
    "unlock_window": ("window_unlocked", True),
    "lock_window": ("window_unlocked", False),
    "put_cube_in_drawer": ("cube", "in_drawer"),
    **{f"move_cube_{s}": ("cube", s) for s in og.CUBE_SPOTS},
}
assert set(EFFECTS) == set(og.SUBTASKS)


@functools.cache
def feasible(state: SymbolicState) -> tuple[str, ...]:
    """Subtasks whose precondition holds in `state` (the env's `feasible_subtasks` rule), SUBTASKS order."""
    return tuple(og.feasible_subtasks(representative(state)))


def apply(state: SymbolicState, subtask: str) -> SymbolicState:
    """The symbolic state after `subtask` succeeded in `state`."""
    key, value = EFFECTS[subtask]
    return dataclasses.replace(state, **{key: value})


def is_valid_chain(start: SymbolicState, subtasks: Sequence[str]) -> bool:
    """Whether every subtask's precondition holds after those before it, with no subtask twice."""
    state = start
    for t in subtasks:
        if t not in feasible(state):
            return False
        state = apply(state, t)
    return len(set(subtasks)) == len(subtasks)


@functools.cache
def valid_chains(start: SymbolicState, length: int = CHAIN_LENGTH) -> tuple[tuple[str, ...], ...]:
    """Every valid chain of `length` distinct subtasks from `start` (depth-first, SUBTASKS order)."""
    out: list[tuple[str, ...]] = []

    def extend(state: SymbolicState, prefix: tuple[str, ...]) -> None:
        if len(prefix) == length:
            out.append(prefix)
            return
        for t in feasible(state):
            if t not in prefix:
                extend(apply(state, t), (*prefix, t))

    extend(start, ())
    return tuple(out)


def sample_chain(
    start: SymbolicState, rng: np.random.Generator, length: int = CHAIN_LENGTH
) -> tuple[str, ...]:
    """One chain drawn uniformly from `valid_chains(start, length)` (CALVIN's distribution)."""
    chains = valid_chains(start, length)
    if not chains:
        raise ValueError(f"no valid chain of {length} subtasks starts from {start}")
    return chains[int(rng.integers(len(chains)))]


# --- the plan of an evaluation --------------------------------------------------------------------------


@dataclass(frozen=True)
class ChainSpec:
    """One chain of the evaluation: its reset seed, start state, subtasks and their instructions."""

    index: int
    seed: int
    start: SymbolicState
    subtasks: tuple[str, ...]
    instructions: tuple[str, ...]

    @property
    def env_task(self) -> str:
        return env_task(self.subtasks)


def env_task(subtasks: Sequence[str]) -> str:
    """The OGBench backend's env task of a chain: the reset's own scene, then these goals in turn."""
    return reset_chain_env_task(subtasks)


def chain_seed(seed: int, index: int) -> int:
    """The reset seed of chain `index` of an evaluation with `seed`."""
    return og.episode_seed("eval", seed, _SEED_OFFSET + index)


def reset_start_state(env: Any, seed: int) -> SymbolicState:
    """Reset a scene env to `seed` (as the backend does for a chain) and read its symbolic state."""
    og.reset(env, seed)
    return symbolic_state(og.scene_state(env))


def plan_chains(
    n: int,
    seed: int = 0,
    start_state: Callable[[int], SymbolicState] | None = None,
    length: int = CHAIN_LENGTH,
    split: str = "train",
) -> list[ChainSpec]:
    """The `n` chains of an evaluation with `seed`.

    Chain i: its reset seed (`chain_seed`), its start state (`start_state(reset seed)`; default: a scene env
    reset to it, `reset_start_state`), a draw seeded by (seed, i) and paraphrase i of `split`.
    """
    if not 1 <= n <= 1_000_000:
        raise ValueError(f"the number of chains must be in [1, 1000000], got {n}")
    if not 1 <= length <= len(og.SUBTASKS):
        raise ValueError(f"chain length must be in [1, {len(og.SUBTASKS)}], got {length}")
    env = None
    if start_state is None:
        env = og.make_env()
        start_state = functools.partial(reset_start_state, env)
    try:
        specs = []
        for i in range(n):
            s = chain_seed(seed, i)
            start = start_state(s)
            subtasks = sample_chain(start, np.random.default_rng([seed, i]), length)
            texts = tuple(og.instructions(t, split)[i % len(og.instructions(t, split))] for t in subtasks)
            specs.append(ChainSpec(i, s, start, subtasks, texts))
        return specs
    finally:
        if env is not None:
            env.close()


# --- scoring -------------------------------------------------------------------------------------------


def score(records: Sequence[dict[str, Any]], length: int = CHAIN_LENGTH) -> dict[str, Any]:
    """CALVIN's figures from finished chains ({"subtasks", "completed"} each): avg_len with its CI
    (`CI_METHOD`), success at k (chains with >= k subtasks done, k = 1..length) and per-subtask
    attempts/successes (a chain attempts its subtasks up to its first failure)."""
    done = np.array([int(r["completed"]) for r in records], np.float64)  # (n,)
    n = len(done)
    if n == 0:
        raise ValueError("no finished chains to score")
    if ((done < 0) | (done > length)).any():
        raise ValueError(f"completed counts must be in [0, {length}], got {sorted(set(done.tolist()))}")
    mean = float(done.mean())
    if n >= 2:
        half = 1.96 * float(done.std(ddof=1)) / math.sqrt(n)
        ci = [max(0.0, mean - half), min(float(length), mean + half)]
    else:
        ci = [0.0, float(length)]
    per: dict[str, dict[str, Any]] = {t: {"attempts": 0, "successes": 0} for t in og.SUBTASKS}
    for r in records:
        k = int(r["completed"])
        for p, t in enumerate(r["subtasks"][: k + 1]):
            per[t]["attempts"] += 1
            per[t]["successes"] += int(p < k)
    for v in per.values():
        v["rate"] = v["successes"] / v["attempts"] if v["attempts"] else None
    return {
        "num_chains": n,
        "avg_len": mean,
        "avg_len_ci95": ci,
        "ci_method": CI_METHOD,
        "success_at": {str(k): float((done >= k).mean()) for k in range(1, length + 1)},
        "per_subtask": per,
    }


# --- results file --------------------------------------------------------------------------------------


def _key(spec: ChainSpec, max_steps: int, policy: str | None) -> dict[str, Any]:
    return {"chain": spec.index, "seed": spec.seed, "subtasks": list(spec.subtasks), "max_steps": max_steps,
            "policy": policy}


def read_results(path: str | os.PathLike[str], specs: Sequence[ChainSpec], max_steps: int,
                 policy: str | None) -> dict[int, dict[str, Any]]:
    """Finished chains of `specs` in the results file (chain index -> record); {} if there is none.

    A last line without its newline (a write cut short) is dropped and cut off the file. A record of a chain
    in `specs` must match it (seed, subtasks, step limit, policy), else ValueError: the file belongs to
    another evaluation. Records of chains beyond `specs` (a longer earlier run) stay in the file, unreturned.
    """
    path = Path(path)
    if not path.exists():
        return {}
    data = path.read_bytes()
    good = data.rfind(b"\n") + 1  # everything after the last newline is a torn write
    by_index = {s.index: s for s in specs}
    out: dict[int, dict[str, Any]] = {}
    for lineno, line in enumerate(data[:good].decode().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            index = int(rec["chain"])
        except (ValueError, KeyError, TypeError):
            raise ValueError(
                f"chain results file {path} line {lineno} is not a chain record: {line[:80]!r}"
            ) from None
        spec = by_index.get(index)
        if spec is None or index in out:
            continue
        want = _key(spec, max_steps, policy)
        got = {k: rec.get(k) for k in want}
        if got != want:
            raise ValueError(
                f"chain results file {path} belongs to another evaluation (chain {index}: {got} != {want}); "
                "delete it or write to another directory"
            )
        out[index] = rec
    if good < len(data):  # cut the torn write only once the file is known to be this evaluation's
        with open(path, "r+b") as f:
            f.truncate(good)
    return out


def _append(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


# --- running -------------------------------------------------------------------------------------------


def run_chains(
    policy: Any,
    pool: Any,
    n_chains: int = DEFAULT_CHAINS,
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    max_steps: int | None = None,
    max_concurrent: int | None = None,
    progress: bool = False,
    checkpoint: str | None = None,
    specs: Sequence[ChainSpec] | None = None,
) -> dict[str, Any]:
    """Run CALVIN-protocol chains on an OGBench `EnvPool` (chains spread over its workers); return the
    report section: `score` figures plus "protocol", "seed", "chain_length", "max_steps", "hold_steps",
    "fps", "results_file", "resumed" (chains read back from the file) and "chains" (every record).

    With `out_dir`, each finished chain is appended to out_dir/RESULTS_FILE at once and a rerun skips the
    chains already there. `specs` replaces the default plan (`plan_chains(n_chains, seed)`).
    """
    from dit_policy.eval.runner import Episode, EpisodeResult, run_episodes

    max_steps = calvin_step_limit() if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise ValueError(f"the per-subtask step limit must be >= 1, got {max_steps}")
    specs = list(specs) if specs is not None else plan_chains(n_chains, seed)
    path = Path(out_dir) / RESULTS_FILE if out_dir is not None else None
    done = read_results(path, specs, max_steps, checkpoint) if path is not None else {}
    resumed = len(done)
    todo = [s for s in specs if s.index not in done]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)

    def on_result(j: int, r: EpisodeResult) -> None:
        spec = todo[j]
        rec = {**_key(spec, max_steps, checkpoint), "completed": int(r.completed), "success": bool(r.success),
               "steps": int(r.steps), "start": dataclasses.asdict(spec.start),
               "instructions": list(spec.instructions)}
        done[spec.index] = rec
        if path is not None:
            _append(path, rec)

    if todo:
        episodes = [
            Episode(s.env_task, s.seed, s.instructions[0], s.env_task, s.instructions[1:]) for s in todo
        ]
        run_episodes(policy, episodes, pool=pool, max_concurrent=max_concurrent, max_steps=max_steps,
                     progress=progress, desc="calvin chains", on_result=on_result)
    records = [done[s.index] for s in specs]
    length = max(len(s.subtasks) for s in specs)
    return {
        "protocol": "calvin",
        "seed": seed,
        "chain_length": length,
        "max_steps": max_steps,
        "hold_steps": HOLD_STEPS,
        "fps": og.EMBODIMENT["fps"],
        **score(records, length),
        "results_file": str(path) if path is not None else None,
        "resumed": resumed,
        "chains": records,
    }


# --- table ---------------------------------------------------------------------------------------------


def format_calvin(section: dict[str, Any] | None, markdown: bool = False) -> list[str]:
    """Lines of the CALVIN table (success at 1..5, avg_len with CI) and the per-subtask success."""
    if not section:
        return []
    ks = list(section["success_at"])
    lo, hi = section["avg_len_ci95"]
    title = (
        f"CALVIN-protocol chains: {section['num_chains']} chains of {section['chain_length']}, "
        f"{section['max_steps']} steps per subtask ({section['fps']} Hz); "
        f"avg_len {section['avg_len']:.2f}, 95% CI [{lo:.2f}, {hi:.2f}] (normal approx.)"
    )
    rates = [f"{section['success_at'][k]:.2f}" for k in ks]
    subtask_rows = [(t, f"{v['successes']}/{v['attempts']}", "-" if v["rate"] is None else f"{v['rate']:.2f}")
                    for t, v in section["per_subtask"].items()]
    if markdown:
        lines = ["", "## CALVIN-protocol chains", "", title, "",
                 "| tasks completed in a row | " + " | ".join(ks) + " | avg_len |",
                 "|---|" + "---:|" * (len(ks) + 1),
                 "| success | " + " | ".join(rates) + f" | {section['avg_len']:.2f} |",
                 "", "| subtask | successes/attempts | rate |", "|---|---:|---:|"]
        return lines + [f"| {t} | {a} | {r} |" for t, a, r in subtask_rows]
    width = max(len(t) for t, _, _ in subtask_rows)
    return ["", title,
            "  completed in a row  " + "  ".join(k.rjust(4) for k in ks),
            "  success             " + "  ".join(r.rjust(4) for r in rates),
            "  per subtask (successes/attempts, rate):",
            *(f"    {t.ljust(width)}  {a.rjust(7)}  {r}" for t, a, r in subtask_rows)]
