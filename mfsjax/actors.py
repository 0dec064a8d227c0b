"""Trained actors on disk: a run saves each seed's final actor (flax msgpack) and the best
one as actor.msgpack; method=expert loads that file as its expert, checked against this
run's network.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mfsjax.rundir import write_atomic
from mfsjax.validation import ConfigError


def save_actors(run_dir: Path, first_seed: int, actor_params, score) -> dict:
    """Each seed's actor parameters (leading (S,) axis) as actor_seed<seed>.msgpack, seeds
    first_seed, first_seed + 1, ..., and the best seed's by score (S,) also as actor.msgpack,
    the file method=expert loads. -> its path, seed and score."""
    score = np.asarray(score)
    params = jax.device_get(actor_params)
    one = lambda i: serialization.to_bytes(jax.tree.map(lambda x: x[i], params))
    for i in range(len(score)):
        write_atomic(Path(run_dir, f"actor_seed{first_seed + i}.msgpack"), one(i))
    best = int(np.argmax(score))
    write_atomic(Path(run_dir, "actor.msgpack"), one(best))
    return {"path": str(Path(run_dir, "actor.msgpack")), "seed": first_seed + best,
            "final_score": float(score[best])}


def load_expert(path: str, template, owner: str = "MFSConfig", field: str = "expert_path"):
    """Actor parameters a previous run saved (`save_actors` writes actor.msgpack),
    checked against `template` (this run's actor: the same network sizes); a bad file is a
    ConfigError naming owner.field."""
    file = Path(path)
    if not file.is_file():
        raise ConfigError(owner, field, path, "the path of an actor saved by a "
                          "previous run (its run directory's actor.msgpack)")
    try:
        params = serialization.from_bytes(template, file.read_bytes())
    except Exception as error:  # msgpack or structure errors alike
        raise ConfigError(owner, field, path,
                          f"an actor of this run's network; it is not one ({error})") from None
    shapes = lambda tree: {jax.tree_util.keystr(k): np.shape(x)
                           for k, x in jax.tree_util.tree_leaves_with_path(tree)}
    want, got = shapes(template), shapes(params)
    if want != got:
        differ = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))[:3]
        raise ConfigError(owner, field, path,
                          "an actor of this run's network; its actor is another network "
                          "(agent.hidden?): " + ", ".join(
                              f"{k} {got.get(k)} (this run: {want.get(k)})" for k in differ))
    return jax.tree.map(jnp.asarray, params)
