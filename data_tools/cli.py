"""`dit-data`: generate, convert, inspect and validate episode-shard datasets.

    dit-data generate metaworld --suite mt10 --episodes-per-task 50 --out data/mt10 [--workers 4]
    dit-data generate metaworld ... [--cameras corner2,gripperPOV --image-size 128 --codec h264]
    dit-data generate ogbench --env scene --episodes 500 --out data/scene [--workers 4]
        [--cameras front --image-size 128 --codec h264] [KEY=VALUE ...]
                                     KEY=VALUE: the generator's own options (its Options dataclass, e.g.
                                     oracle=markov action_noise=0.2), as data.generate.options in a config
    dit-data generate SUITE ...      a registered suite's generator with the suite's options fixed, e.g.
                                     dit-data generate metaworld-mt10 --episodes-per-task 50 --out data/mt10
    dit-data generate from-config --config configs/ogbench_scene.yaml [--out DIR] [data.generate.KEY=VALUE ...]
                                     what train.py would generate for that config (its data.generate, the same
                                     dataclass, overrides and checks; --out defaults to its data.root)
    dit-data convert lerobot path/to/lerobot_dataset --out data/mine [--key state=observation.state]
        [--embodiment NAME --instruction TEXT --codec h264|jpeg|png --limit N]   (also hdf5, zarr, calvin, rlds)
    dit-data inspect data/mt10
    dit-data validate data/mt10

Bad input ends with one line, `dit-data: error: ...`, and a non-zero exit status.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from data_tools.convert import FORMATS
from data_tools.generate import GENERATORS, generator, generator_of
from data_tools.generate import non_negative as _non_negative
from data_tools.generate import positive as _positive
from dit_policy.data.codecs import CODEC_IDS, DEFAULT_CODEC
from dit_policy.errors import ReportedError, one_line


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


OPTIONS_EPILOG = ("The generator's own options (its Options dataclass: the flags above, and any others) can also "
                  "be given as KEY=VALUE after the flags, e.g. oracle=markov; they are data.generate.options.KEY in "
                  "a training config.")


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of `dit-data` with its subcommands."""
    parser = argparse.ArgumentParser(prog="dit-data", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="{generate,convert,inspect,validate,embed}")

    gen = sub.add_parser("generate", help="generate demonstrations from a simulator's scripted experts")
    from dit_policy.eval.suites import get_suite, list_suites

    suites = [n for n in list_suites() if get_suite(n).generator is not None and n not in GENERATORS]  # pusht: both
    names = [*GENERATORS, *suites, "from-config"]
    sources = gen.add_subparsers(dest="source", required=True, metavar="{" + ",".join(names) + "}")
    for name in GENERATORS:
        module = generator(name)
        module.add_arguments(sources.add_parser(name, help=module.HELP, epilog=OPTIONS_EPILOG), {})
    for name in suites:
        module, fixed = generator_of(name)
        module.add_arguments(sources.add_parser(name, help=f"suite {name}: {module.HELP}", epilog=OPTIONS_EPILOG),
                             fixed)
    cfg = sources.add_parser("from-config", help="what train.py generates for a training config (data.generate)")
    cfg.add_argument("--config", required=True, help="training config (YAML) whose data.generate to run")
    cfg.add_argument("--out", default=None, help="output dataset directory (default: the config's data.root)")
    cfg.add_argument("overrides", nargs="*", help="config overrides key=value, as for train.py")

    conv = sub.add_parser("convert", help="convert a LeRobot, HDF5, zarr, CALVIN or RLDS (Open X-Embodiment) dataset to shards")
    conv.add_argument("format", choices=FORMATS, help="source format")
    conv.add_argument("src", help="source dataset (directory or file)")
    conv.add_argument("--out", required=True, help="output dataset directory")
    conv.add_argument("--embodiment", default=None, help="embodiment name (default: the source's robot type)")
    conv.add_argument("--key", action="append", default=[], metavar="ROLE=SOURCE_KEY",
                      help="map a role (state, action, cameras, instruction) to a source key; repeatable")
    conv.add_argument("--instruction", default=None, help="one instruction for every episode")
    conv.add_argument("--instruction-key", default=None, metavar="KEY",
                      help="shorthand for --key instruction=KEY")
    conv.add_argument("--codec", choices=sorted(CODEC_IDS), default=DEFAULT_CODEC,
                      help=f"camera frame codec (default: {DEFAULT_CODEC}; png is lossless)")
    conv.add_argument("--fps", type=_positive_float, default=None, help="control rate (sources without one)")
    conv.add_argument("--limit", type=_non_negative, default=0, help="convert the first N episodes (0 = all)")
    conv.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    conv.add_argument("--episodes-per-shard", type=_positive, default=100, help="episodes per tar shard")
    conv.add_argument("--no-progress", action="store_true", help="no progress bar")

    ins = sub.add_parser("inspect", help="print a human summary of a dataset")
    ins.add_argument("dataset", help="dataset directory (holding manifest.json)")
    val = sub.add_parser("validate", help="read every sample and report corrupt samples or shards")
    val.add_argument("dataset", help="dataset directory (holding manifest.json)")
    emb = sub.add_parser("embed", help="cache a frozen vision encoder's per-frame features (data.features)")
    emb.add_argument("dataset", help="dataset directory (holding manifest.json)")
    emb.add_argument("--config", required=True, help="training config whose policy.vision encodes the frames")
    emb.add_argument("--out", default=None, help="cache directory (default: DATASET/features)")
    emb.add_argument("--batch-frames", type=_positive, default=64, help="frames per backbone call")
    emb.add_argument("--views", type=_positive, default=1,
                     help="views per episode: the frames as they are, plus V-1 drawn with the config's data.augment "
                          "(training with augmentation on reads them; default 1)")
    emb.add_argument("--no-progress", action="store_true", help="no progress bar")
    emb.add_argument("overrides", nargs="*", help="config overrides key=value, as for train.py")
    return parser


def _generate(args: argparse.Namespace) -> int:
    if args.source == "from-config":
        return _generate_from_config(args)
    module, _ = generator_of(args.source)
    return module.run(args)


def _generate_from_config(args: argparse.Namespace) -> int:
    """The training job's own generation (`ensure_datasets`): the config's GenerateConfig, built and checked
    by `load_config` with the overrides, into --out (default data.root), which must not hold a dataset yet."""
    from pathlib import Path

    from dit_policy.config import load_config

    cfg = load_config(args.config, args.overrides)
    gen, out = cfg.data.generate, Path(args.out or cfg.data.root)
    if (out / "manifest.json").exists():
        raise ValueError(f"{out} already holds a dataset (manifest.json): pass another --out")
    start = time.perf_counter()
    manifest = generator(gen.source).from_config(out, gen)
    print(f"wrote {manifest['num_episodes']} {gen.source} episodes ({manifest['num_frames']} frames) in "
          f"{len(manifest['shards'])} shards to {out} in {time.perf_counter() - start:.1f} s")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from data_tools.convert import convert
    from data_tools.convert.common import ConvertOptions, parse_key_overrides

    keys = parse_key_overrides(args.key)
    if args.instruction_key is not None:
        if keys.get("instruction", args.instruction_key) != args.instruction_key:
            raise ValueError(f"--instruction-key {args.instruction_key} contradicts --key "
                             f"instruction={keys['instruction']}")
        keys["instruction"] = args.instruction_key
    opts = ConvertOptions(embodiment=args.embodiment, keys=keys, instruction=args.instruction,
                          codec=args.codec, fps=args.fps, limit=args.limit)
    start = time.perf_counter()
    manifest = convert(args.format, args.src, args.out, opts, overwrite=args.overwrite,
                       progress=not args.no_progress, episodes_per_shard=args.episodes_per_shard)
    prov = manifest["provenance"]
    print(
        f"converted {manifest['num_episodes']} {args.format} episodes ({manifest['num_frames']} frames) "
        f"from {args.src} into {len(manifest['shards'])} shards at {args.out} in "
        f"{time.perf_counter() - start:.1f} s ({prov.get('episodes_per_second', '?')} episodes/s)"
    )
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from data_tools.inspect_tools import inspect_dataset

    print(inspect_dataset(args.dataset))
    return 0


def _validate(args: argparse.Namespace) -> int:
    from data_tools.inspect_tools import validate_dataset

    report = validate_dataset(args.dataset)
    for where, reason in report.problems:
        print(f"CORRUPT {where}: {reason}")
    status = "OK" if report.ok else f"{len(report.problems)} problem(s)"
    print(f"validated {report.episodes} episodes, {report.frames} frames in {report.shards} shards: {status}")
    return 0 if report.ok else 1


def _embed(args: argparse.Namespace) -> int:
    from data_tools.embed import embed

    meta = embed(args.dataset, args.config, args.out, args.overrides, args.batch_frames, not args.no_progress,
                 args.views)
    ident = meta["identity"]
    views = f" x {meta['views']} views" if meta["views"] > 1 else ""
    print(f"embedded {meta['num_frames']} frames x {len(ident['cameras'])} camera(s){views} with {ident['model']}: "
          f"{ident['tokens']}x{ident['dim']} float16 tokens, {meta['bytes_per_frame']} bytes per frame")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `dit-data` console script."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    takes_overrides = args.command in ("embed", "generate")
    if takes_overrides and all("=" in x and not x.startswith("-") for x in extra):
        args.overrides = [*getattr(args, "overrides", []), *extra]  # key=value overrides after the options
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    handlers = {"generate": _generate, "convert": _convert, "inspect": _inspect, "validate": _validate,
                "embed": _embed}
    try:
        code = handlers[args.command](args)
    except (ValueError, OSError, ReportedError) as e:  # FileNotFoundError, FileExistsError: OSErrors
        raise SystemExit(f"dit-data: error: {one_line(e)}") from None
    except KeyboardInterrupt:
        raise SystemExit("dit-data: interrupted; nothing was written to the output directory") from None
    if code:
        raise SystemExit(code)
    return code


if __name__ == "__main__":
    main()
