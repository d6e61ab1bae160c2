"""Fault injection for the fault tests and benchmarks/faults.py, driven by one environment variable.

    DIT_POLICY_FAULT="<action>@<point>[,<action>@<point> ...]"   DIT_POLICY_FAULT_RANK=<r> (default: every rank)

Points are named where the loop and the checkpoint writer call `point(name)`:
    step_<K>            after step K's optimizer update (before its checkpoint, if any)
    batch_<K>           step K's batch, before the forward (only the "nan" and "kill_worker" actions)
    ckpt_<K>_files      inside checkpoint K's write: the raw weights written, the optimizer state not yet
    ckpt_<K>_manifest   every file written and fsynced, the manifest not yet
    ckpt_<K>_link       step_K renamed into place, `last` not yet moved
Actions:
    kill         SIGKILL this process (kill -9: no handler, no cleanup, nothing flushed)
    oserror      raise OSError(ENOSPC), as a full disk would
    nan          put a NaN into the batch's observation (batch points)
    kill_worker  SIGKILL one DataLoader worker process (batch points)

Unset (always, outside these tests), `point` is one dict lookup and does nothing.
"""

from __future__ import annotations

import errno
import os
import signal

ENV, ENV_RANK = "DIT_POLICY_FAULT", "DIT_POLICY_FAULT_RANK"
ACTIONS = ("kill", "oserror", "nan", "kill_worker")


def planned(rank: int | None = None) -> dict[str, str]:
    """{point: action} for this process (empty when the variable is unset or names another rank)."""
    spec = os.environ.get(ENV, "")
    if not spec:
        return {}
    only = os.environ.get(ENV_RANK)
    if only is not None and rank is not None and int(only) != rank:
        return {}
    out = {}
    for item in spec.split(","):
        action, _, where = item.strip().partition("@")
        if action not in ACTIONS or not where:
            raise ValueError(f"{ENV}: bad entry '{item}', expected <action>@<point> with action in {ACTIONS}")
        out[where] = action
    return out


def point(name: str, rank: int | None = None) -> str | None:
    """Carry out the kill / oserror planned at `name`; returns the action ("nan", "kill_worker" are the
    caller's to do), or None."""
    if ENV not in os.environ:
        return None
    if rank is None:
        rank = int(os.environ.get("RANK", 0))
    action = planned(rank).get(name)
    if action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if action == "oserror":
        raise OSError(errno.ENOSPC, f"No space left on device (injected at {name})")
    return action
