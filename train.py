#!/usr/bin/env python
"""Train a PPO controller for zones 3-5 of the heating line: ``python train.py --num-envs 2048``.

``python train.py --help`` lists every option; see jaxforge/training.py.  ``--distributed`` (several processes,
docs/training.md) starts JAX's multi-process runtime before the trainer is imported: importing jaxforge
creates arrays, and jax.distributed must come before the first.
"""

import sys

if __name__ == "__main__" and "--distributed" in sys.argv[1:]:
    from jaxforge.agents.distributed import initialize

    try:
        initialize()
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)

from jaxforge.training import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
