"""Selecting the robot a multi-robot policy serves while a suite evaluates it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

__all__ = ["use_embodiment"]


@contextlib.contextmanager
def use_embodiment(policy: Any, name: str) -> Iterator[None]:
    """Select embodiment `name` on a multi-robot policy for the block, and restore the previous one after.

    A policy that names its robots (`embodiment_names`, or a single `embodiment["name"]`) must serve `name`,
    else ValueError; a policy that names none (a test double) is taken to serve it.
    """
    names = getattr(policy, "embodiment_names", None)
    if names is None:
        emb = getattr(policy, "embodiment", None)
        names = [emb["name"]] if isinstance(emb, dict) and "name" in emb else []
    if list(names) and name not in list(names):
        raise ValueError(
            f"{type(policy).__name__} does not serve the embodiment '{name}' (it serves {list(names)})"
        )
    select = getattr(policy, "select_embodiment", None)
    previous = getattr(policy, "active", None)
    if select is not None:
        select(name)
    try:
        yield
    finally:
        if select is not None and previous is not None and previous != name:
            select(previous)
