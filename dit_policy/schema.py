"""What every component's config dataclass shares (a leaf module: it imports nothing of dit_policy).

Each component keeps its schema beside itself (`DiTConfig` in models/dit.py, `MoEConfig` in models/moe.py,
`VisionConfig` in models/vision.py, `FlowConfig` in diffusion.py, ...) and validates it in `__post_init__`
with `check`; dit_policy/config.py only composes them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration problem, reported as one line naming the key."""


def check(ok: bool, key: str, msg: str) -> None:
    """Raise ConfigError("config key '<key>': <msg>") unless `ok`."""
    if not ok:
        raise ConfigError(f"config key '{key}': {msg}")


def one_line(err: Exception, prefix: str = "") -> str:
    """An OmegaConf error as one line naming its key (`prefix` + the key: e.g. "eval." for a nested schema)."""
    key = getattr(err, "full_key", None)
    msg = str(err).splitlines()[0]
    return f"config key '{prefix}{key}': {msg}" if key else f"config: {msg}"


def build(schema: type[T], *parts: Any, overrides: Sequence[str] = (), prefix: str = "") -> T:
    """`schema`'s defaults, then each of `parts` (mappings or OmegaConf configs), then `key=value` dotlist
    `overrides`, merged and validated (type checks by OmegaConf, ranges by the dataclasses' `__post_init__`).
    Every problem is one ConfigError line naming the key (`prefix` is prepended to keys OmegaConf names)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value")
    try:
        merged = OmegaConf.merge(OmegaConf.structured(schema), *parts, OmegaConf.from_dotlist(list(overrides)))
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        raise ConfigError(one_line(err, prefix)) from None
