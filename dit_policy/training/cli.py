"""`accelerate launch train.py [--config FILE] [key=value ...]` (also the `dit-train` console script)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from dit_policy.config import ConfigError, load_config

DEFAULT_CONFIG = Path("configs/default.yaml")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="train.py", description="Train a DiT policy. Overrides are OmegaConf dotlist: train.steps=500")
    parser.add_argument("--config", default=None,
                        help=f"YAML experiment config (default: {DEFAULT_CONFIG} when it exists)")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. policy.dit.size=b")
    args = parser.parse_args(argv)
    config = args.config or (str(DEFAULT_CONFIG) if DEFAULT_CONFIG.is_file() else None)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from dit_policy.errors import ReportedError, one_line
    from dit_policy.training.loop import train

    try:
        cfg = load_config(config, args.overrides)
        train(cfg)
    except (ConfigError, ReportedError, OSError, ValueError) as err:  # FileNotFoundError is an OSError
        if os.environ.get("DIT_POLICY_DEBUG"):
            raise
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
