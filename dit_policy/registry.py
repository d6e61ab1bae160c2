"""One small registry for everything picked by name from a config or a command line.

    SUITES = Registry("suite")
    SUITES.register("metaworld-mt10", factory)     # a second "metaworld-mt10" is an error
    SUITES.get("metaworld-mt10")                   # an unknown name lists the known ones

A registry may also take entries from installed packages through a Python entry-point group (declared in
their pyproject.toml), loaded only when asked for: that is how `data_tools` hands its demo generators to the
training job without dit_policy importing data_tools.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from importlib import metadata
from typing import Any


class Registry:
    """name -> object (a factory, a class, a module). Args: kind (the word errors use), entry_points (an
    entry-point group whose entries join the registry, loaded on first `get`)."""

    def __init__(self, kind: str, entry_points: str | None = None):
        self.kind, self.group = kind, entry_points
        self._items: dict[str, Any] = {}

    def register(self, name: str, obj: Any = None) -> Any:
        """Register `obj` under `name` (or use as a decorator: `@REG.register("name")`)."""
        if obj is None:
            return lambda o: self.register(name, o)
        if name in self._items:
            raise ValueError(f"{self.kind} '{name}' is registered twice")
        self._items[name] = obj
        return obj

    def _entry_points(self) -> dict[str, metadata.EntryPoint]:
        if self.group is None:
            return {}
        return {ep.name: ep for ep in metadata.entry_points(group=self.group)}

    def names(self) -> list[str]:
        return list(dict.fromkeys([*self._items, *self._entry_points()]))

    def __contains__(self, name: str) -> bool:
        return name in self._items or name in self._entry_points()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def get(self, name: str) -> Any:
        if name in self._items:
            return self._items[name]
        eps = self._entry_points()
        if name in eps:
            try:
                return self._items.setdefault(name, eps[name].load())
            except ImportError as e:  # the package behind it, or a library it needs, is missing
                raise ValueError(f"{self.kind} '{name}' cannot be loaded ({type(e).__name__}: {e})") from None
        known = self.names()
        hint = "" if known or self.group is None else f" (none registered: `pip install -e .` registers {self.group})"
        raise ValueError(f"unknown {self.kind} '{name}', expected one of {known}{hint}")

    def __getitem__(self, name: str) -> Any:
        return self.get(name)

    def copy(self) -> Registry:
        """A registry with the same entries (tests register into a copy and leave the real one clean)."""
        out = Registry(self.kind, self.group)
        out._items = dict(self._items)
        return out

    def build(self, name: str, *args, **kwargs) -> Any:
        """get(name)(*args, **kwargs): for registries of factories."""
        factory: Callable[..., Any] = self.get(name)
        return factory(*args, **kwargs)
