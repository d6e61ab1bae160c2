"""`dit-data generate`: demo generators (scripted experts in a simulator), by source or by suite name.

    dit-data generate metaworld --suite mt10 --episodes-per-task 50 --out data/mt10   # by source
    dit-data generate metaworld-mt10 --episodes-per-task 50 --out data/mt10           # by suite name

Sources (one module each, imported only when asked for):

    metaworld   MetaWorld v3 scripted experts (Sawyer)           data_tools.metaworld_gen
    ogbench     OGBench scene-v0 chains of oracle subtasks       data_tools.ogbench_gen
    libero      LIBERO libero-object pick-and-place (Panda)      data_tools.libero_gen
    pusht       PushT push-planner expert (gym-pusht)            data_tools.pusht_gen

Every module defines `NAME`, `HELP`, `add_arguments(parser, fixed)` (its CLI options, leaving out the dests
in `fixed`, which become the parser's defaults), `run(args) -> exit code` and
`from_config(root, gen: GenerateConfig) -> manifest` (the training job's `data.generate`). Its own options
are one `Options` dataclass (checked in `__post_init__`): `data.generate.options` of a training config, and
flags of `dit-data generate SOURCE` through `add_options` / `options_from_args`, so both take the same
options, defaults and checks. A suite names its
source (or its own generator module's dotted path) in `Suite.generator` and fixes some of its options in `Suite.generate_defaults` (e.g. its task list),
so `dit-data generate SUITE` is that source with the suite's options fixed. `dit-data`'s parser imports every
generator module, so they import their simulators lazily.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from collections.abc import Mapping, Sequence
from types import ModuleType
from typing import Any

from dit_policy.data.generators import GENERATORS  # the sources: entry points declared in pyproject.toml

__all__ = ["GENERATORS", "add_option", "add_options", "camera_list", "generator", "generator_of", "non_negative",
           "options_from_args", "positive"]


def generator(source: str) -> ModuleType:
    """The generator module of `source` (a name in GENERATORS, or a dotted module path, e.g. a suite's own
    generator that no source name points at), imported on first use; ValueError for an unknown one."""
    if source in GENERATORS:
        return GENERATORS.get(source)
    if "." in source:
        try:
            return importlib.import_module(source)
        except ImportError as e:
            raise ValueError(f"demo generator module '{source}' cannot be loaded ({type(e).__name__}: {e})") from None
    return GENERATORS.get(source)  # the error that lists the known sources


def generator_of(name: str) -> tuple[ModuleType, dict[str, Any]]:
    """(generator module, fixed options) of `name`: a source, or a registered suite with a generator."""
    if name in GENERATORS:
        return generator(name), {}
    from dit_policy.eval.suites import get_suite, list_suites

    if name not in list_suites():
        raise ValueError(f"unknown generator or suite '{name}', expected a source {GENERATORS.names()} or a "
                         f"suite {list_suites()}")
    suite = get_suite(name)
    if suite.generator is None:
        raise ValueError(f"suite '{name}' has no demo generator")
    return generator(suite.generator), dict(suite.generate_defaults)


# --- argparse helpers the generator modules share ---------------------------------------------------------


def positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def camera_list(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated camera names, e.g. corner2,gripperPOV")
    return names


def add_option(parser: argparse.ArgumentParser, fixed: Mapping[str, Any], flag: str, **kwargs: Any) -> None:
    """`parser.add_argument(flag, **kwargs)` unless its dest is one of the `fixed` options."""
    dest = kwargs.get("dest") or flag.lstrip("-").replace("-", "_")
    if dest not in fixed:
        parser.add_argument(flag, **kwargs)


def add_options(parser: argparse.ArgumentParser, fixed: Mapping[str, Any], schema: type) -> None:
    """One flag per field of a generator's `Options` dataclass `schema` (leaving out the `fixed` dests): the
    field's metadata gives its help, its choices and its flag (default: --the-field-name); the field's type
    is its default's."""
    for f in dataclasses.fields(schema):
        meta = f.metadata
        kwargs: dict[str, Any] = {"dest": f.name, "default": f.default,
                                  "help": f"{meta.get('help', f.name)} (default: {f.default})"}
        if "choices" in meta:
            kwargs["choices"] = list(meta["choices"])
        else:
            kwargs["type"] = type(f.default)
        add_option(parser, fixed, meta.get("flag", "--" + f.name.replace("_", "-")), **kwargs)


def options_from_args(schema: type, args: argparse.Namespace) -> Any:
    """`schema` (a generator's `Options`) from the parsed flags of `add_options`, then the command line's
    `KEY=VALUE` overrides (`args.overrides`, e.g. `oracle=markov`: every option, flag or not), checked once by
    `schema.build` and its __post_init__; a ConfigError names `data.generate.options.KEY`."""
    from dit_policy.data.generators import OPTIONS_KEY
    from dit_policy.schema import build

    flags = {f.name: getattr(args, f.name) for f in dataclasses.fields(schema)}
    return build(schema, flags, overrides=list(getattr(args, "overrides", [])), prefix=f"{OPTIONS_KEY}.")


def add_output_options(parser: argparse.ArgumentParser, fixed: Mapping[str, Any], cameras: Sequence[str],
                       example: str | None = None) -> None:
    """The options every generator shares after its own: --cameras (of `cameras`), --image-size, --codec,
    --overwrite, --no-progress; then the `fixed` defaults."""
    from dit_policy.data import codecs

    eg = f"e.g. {example}; " if example else ""
    add_option(parser, fixed, "--cameras", type=camera_list, default=None,
               help=f"render these cameras each step, comma-separated ({eg}all: {','.join(cameras)})")
    add_option(parser, fixed, "--image-size", type=positive, default=128,
               help="camera image height=width (default: 128)")
    add_option(parser, fixed, "--codec", choices=sorted(codecs.CODEC_IDS), default=codecs.DEFAULT_CODEC,
               help=f"camera frame codec (default: {codecs.DEFAULT_CODEC}; jpeg needs no PyAV, png is lossless)")
    add_option(parser, fixed, "--overwrite", action="store_true", help="replace a non-empty --out directory")
    add_option(parser, fixed, "--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(**fixed)
