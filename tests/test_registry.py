"""dit_policy/registry.py: names to objects, duplicates refused, unknown names listed, entry points lazy."""

from __future__ import annotations

import pytest

from dit_policy.data.generators import GENERATORS
from dit_policy.registry import Registry


def test_register_get_and_errors():
    reg = Registry("widget")

    @reg.register("a")
    def make_a(x: int) -> int:
        return x + 1

    reg.register("b", 42)
    assert reg.names() == ["a", "b"] and "a" in reg and "c" not in reg and list(reg) == ["a", "b"]
    assert reg.get("b") == 42 and reg.build("a", 1) == 2
    with pytest.raises(ValueError, match="widget 'a' is registered twice"):
        reg.register("a", 0)
    with pytest.raises(ValueError, match=r"unknown widget 'c', expected one of \['a', 'b'\]"):
        reg.get("c")


def test_generators_come_from_entry_points():
    """data_tools declares its generators in pyproject.toml; the training job finds them by name."""
    assert {"metaworld", "ogbench", "libero"} <= set(GENERATORS.names())
    module = GENERATORS.get("metaworld")
    assert module.__name__ == "data_tools.metaworld_gen" and callable(module.from_config)
    with pytest.raises(ValueError, match=r"unknown demo generator 'nope', expected one of \[.*'metaworld'"):
        GENERATORS.get("nope")
    empty = Registry("demo generator", entry_points="dit_policy.no_such_group")
    with pytest.raises(ValueError, match=r"none registered: `pip install -e .` registers dit_policy.no_such_group"):
        empty.get("metaworld")
