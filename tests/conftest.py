import os

# Tests run on the CPU with a small, deterministic thread pool: the CI machine has 2 cores.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
