#!/usr/bin/env python
"""Train a PPO controller for zones 3-5 of the heating line: ``python train.py --num-envs 2048``.

``python train.py --help`` lists every option; see jaxforge/training.py.
"""

import sys

from jaxforge.training import main

if __name__ == "__main__":
    sys.exit(main())
