"""Entry point: `accelerate launch train.py [--config configs/X.yaml] [key=value ...]`.

With no arguments it runs configs/default.yaml: generate MT10 demos if absent, train, evaluate.
"""

import sys

from dit_policy.training.cli import main

if __name__ == "__main__":
    sys.exit(main())
