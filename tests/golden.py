"""Golden runs: the exact scores and sample counts of a small fixed-seed run of methods sac and
mfs (test_train's and test_mfs's reference runs), pinned by the sha256 of their JSON; the
tests that check them sit beside those runs, which the session computes anyway.

A refactor leaves them to the bit. A change that alters them updates the pin in its own
commit, and the commit message says why. The pins hold for the test session's XLA flags
(conftest) and the JAX version they were taken with (0.10.2, CPU). XLA's CPU code rounds
differently on the two kinds of 2-core machine this project's sessions and CI have run on
(the same commit gives one digest on each, checked on both), so each method has one pin per
kind; another version or other flags may round differently again, and the failure prints the
new digest and the values.
"""

import hashlib
import json

PINNED = {  # per method, the digest on each kind of machine
    "sac": ("8c22503d065f6dfdf98e30183840bcfcbebb25661ee147ace89c3f96695841b9",
            "d64b2cd18bea49a05473999266ed41d0c81b0df509226a7712f7b72fccbacfb7"),
    "mfs": ("e54b2fa341eed8fb3d5e0acd3f320f11d6019f03af47cdea38c0cd912e10a75a",
            "9c900edb375d1b4374d1e917e4ae2833cd49f88892d58973970cec4bd6bf0781"),
}
KEYS = ("scores", "hf_samples", "lf_samples", "puzzles_found")  # per epoch, seeds' means


def check(method: str, results: dict) -> None:
    """Assert that a run's pinned values hash to one of PINNED[method]."""
    values = {key: results[key] for key in KEYS}
    digest = hashlib.sha256(json.dumps(values).encode()).hexdigest()
    assert digest in PINNED[method], (
        f"the {method} golden run changed: new digest {digest} (pinned {PINNED[method]}); "
        f"its values: {json.dumps(values)}. If the change is meant, set PINNED[{method!r}] to "
        f"the new digests in tests/golden.py, in a commit of its own whose message says why.")
