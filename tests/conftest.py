"""Test-session settings.

The suite's shapes are tiny, so compiling is most of its time: XLA compiles without its
expensive LLVM passes here (about 40% less CPU for the compile-heavy MFS tests, measured on
tests/test_mfs_options.py). It is set before JAX starts its backend; an XLA_FLAGS of your own
that names either flag keeps its value (`XLA_FLAGS="--xla_backend_optimization_level=2
--xla_llvm_disable_expensive_passes=false"` restores XLA's default code generation).
Subprocesses of the tests inherit it unless they set XLA_FLAGS.
"""

import os

FAST_COMPILE = {"--xla_backend_optimization_level": "0",
                "--xla_llvm_disable_expensive_passes": "true"}
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join(
    [_flags] + [f"{k}={v}" for k, v in FAST_COMPILE.items() if k not in _flags]).strip()
