"""Demo generators by source name (`data.generate.source`), contributed by installed packages.

The sources are `dit_policy.generators` entry points (data_tools declares metaworld, ogbench, libero and pusht
in pyproject.toml), so the training job generates its data when absent without dit_policy importing data_tools.
A generator is a module with `from_config(root, gen: GenerateConfig) -> manifest` (see data_tools/generate.py)
and, if it takes options of its own, an `Options` dataclass: its fields are `data.generate.options` in a
training config and flags of `dit-data generate SOURCE`, checked once by its `__post_init__` (`check_fields`
checks what each field's metadata declares: `choices`, `min`, `max`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from dit_policy.registry import Registry
from dit_policy.schema import build, check

__all__ = ["GENERATORS", "OPTIONS_KEY", "check_fields", "generator_options"]

GENERATORS = Registry("demo generator", entry_points="dit_policy.generators")
OPTIONS_KEY = "data.generate.options"


def generator_options(source: str, values: Mapping[str, Any]) -> Any:
    """`source`'s generator `Options` dataclass built from `values` (the rest from its defaults) and checked by
    it (None for a generator without one); a ConfigError naming `data.generate.options.KEY` for an option the
    source does not take or a value it refuses."""
    try:
        schema = getattr(GENERATORS.get(source), "Options", None)
    except ValueError as e:  # its package or simulator library is missing
        raise ValueError(f"config key 'data.generate.source': {e}") from None
    known = [f.name for f in fields(schema)] if schema is not None else []
    for key in values:
        check(key in known, f"{OPTIONS_KEY}.{key}", f"is not an option of the {source} generator "
              f"(its options: {known or 'none'})")
    return build(schema, dict(values), prefix=f"{OPTIONS_KEY}.") if schema is not None else None


def check_fields(options: Any, source: str) -> None:
    """A ConfigError naming `data.generate.options.KEY` for the first field of the `Options` instance `options`
    outside what its metadata declares: `choices` (allowed values), `min` and `max` (inclusive bounds)."""
    for f in fields(options):
        value, meta, key = getattr(options, f.name), f.metadata, f"{OPTIONS_KEY}.{f.name}"
        if "choices" in meta:
            check(value in meta["choices"], key, f"must be one of {list(meta['choices'])} for {source} "
                  f"(got {value!r})")
        low, high = meta.get("min"), meta.get("max")
        if high is not None:
            check(low <= value <= high, key, f"must be in [{low}, {high}] (got {value})")
        elif low is not None:
            check(value >= low, key, f"must be >= {low} (got {value})")
