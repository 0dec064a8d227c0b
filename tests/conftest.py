"""Test-session settings.

The suite's shapes are tiny, so compiling is most of its time: XLA compiles here with its
older elemental emitters instead of the fusion emitters, at LLVM optimisation level 1 and
without LLVM's expensive passes (the rollout and SAC update of test_train's trainer compile in
about 5 s each instead of 8-9 s). Level 0 compiles faster still but, with these emitters,
rounds differently in differently fused programs, which breaks the tests that compare two
compiled forms of one computation bit for bit. The flags are set before JAX starts its
backend; an XLA_FLAGS of your own that names a flag keeps its value (`XLA_FLAGS=
"--xla_backend_optimization_level=2 --xla_llvm_disable_expensive_passes=false
--xla_cpu_use_fusion_emitters=true"` restores XLA's default code generation). Subprocesses of
the tests inherit them unless they set XLA_FLAGS.

Every compiled program also goes to a persistent compilation cache that lives as long as the
session: trainers and rollouts built again with the same shapes (another module's, another
fixture's) load the program instead of compiling it. The cache starts empty, so a run's time
does not depend on earlier runs; subprocesses do not inherit it.
"""

import atexit
import os
import shutil
import tempfile

import jax

FAST_COMPILE = {"--xla_backend_optimization_level": "1",
                "--xla_llvm_disable_expensive_passes": "true",
                "--xla_cpu_use_fusion_emitters": "false"}
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join(
    [_flags] + [f"{k}={v}" for k, v in FAST_COMPILE.items() if k not in _flags]).strip()

_cache = tempfile.mkdtemp(prefix="mfsjax-test-jax-cache-")
atexit.register(shutil.rmtree, _cache, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
