import os
import tempfile

# Tests run on the CPU: the CI machine has 2 cores and no accelerator.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

# Many tests compile the same small configurations (the tiny trainer, the 10-segment env): a compilation
# cache shared by the test processes of one run compiles each graph once.
_CACHE = os.environ.setdefault("JAXFORGE_TEST_COMPILE_CACHE", tempfile.mkdtemp(prefix="jaxforge-xla-cache-"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)  # for the examples run in subprocesses
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
