"""Method sac (paper V.D): every cycle rolls out SAC's acting policy; an epoch whose cycles all
train at one level runs on the device as one compiled lax.scan."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from mfsjax.methods.base import EpochOutputs, Explorer, Method
from mfsjax.rollout import TrainCarry


def sac_explorer(rollout_cycle: Callable, hf_per_cycle: int,
                 epoch: Callable | None = None, cycles: int = 1) -> Explorer:
    """rollout_cycle(carry, uniform) -> (carry, Trajectory) is the whole cycle, hf_per_cycle
    HF samples (steps per cycle x environments) each; epoch(carry) -> (carry, EpochOutputs),
    when given, runs an epoch of `cycles` cycles on the device."""
    def run_cycle(carry, cycle, uniform, tally):
        carry, trajectory = rollout_cycle(carry, uniform)
        return carry, trajectory, tally.add(hf_samples=hf_per_cycle)

    def run_epoch(carry, tally):
        carry, outputs = epoch(carry)
        return carry, tally.add(hf_samples=hf_per_cycle * cycles), outputs
    return Explorer(init=lambda: None, run_cycle=run_cycle, close=lambda: None,
                    run_epoch=None if epoch is None else run_epoch)


@functools.lru_cache(maxsize=16)
def device_epoch(rollout_cycle: Callable, store_cycle: Callable, update_k: Callable,
                 cycle_metrics: Callable, cycles: int, steps: int, warmup_steps: int,
                 updates: bool) -> Callable:
    """epoch(carry) -> carry, EpochOutputs: `cycles` cycles (rollout, store, updates once the
    warm-up is done) as one compiled lax.scan, the warm-up's random actions and the update
    gate derived from the carry's step count, a cycle with a non-finite action not stored
    (`mfsjax.rollout.store_seed`) and a non-finite update not applied (`SAC.update`); the host
    reads the flags once per epoch (`mfsjax.train.raise_if_nonfinite_epoch`). Cached on the
    trainer's pieces, so that the runs of one trainer share the compiled epoch."""
    def cycle(carry: TrainCarry, _):
        env_steps = carry.env_steps[0]  # the same for every seed: cycle * steps
        carry, trajectory = rollout_cycle(carry, env_steps < warmup_steps)
        metrics = cycle_metrics(trajectory)
        carry = store_cycle(carry, trajectory)
        warm = env_steps + steps >= warmup_steps
        update_metrics = None
        if updates:
            skipped = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                                   jax.eval_shape(update_k, carry)[1])
            skipped = skipped._replace(finite=jnp.ones_like(skipped.finite))
            carry, update_metrics = jax.lax.cond(warm, update_k, lambda c: (c, skipped), carry)
        return carry, EpochOutputs(finite=trajectory.finite, cycle_metrics=metrics, warm=warm,
                                   update_metrics=update_metrics)

    def epoch(carry: TrainCarry):
        return jax.lax.scan(cycle, carry, None, length=cycles)
    return jax.jit(epoch, donate_argnums=0)


class SAC(Method):
    """Explores with SAC's own acting policy (uniform actions during the warm-up)."""

    name = "sac"

    def explorer(self, trainer, spec) -> Explorer:
        train_cfg = spec.train
        epoch = device_epoch(trainer.rollout_cycle, trainer.store_cycle, trainer.update_k,
                             trainer.cycle_metrics, train_cfg.eval_every,
                             train_cfg.steps_per_cycle, spec.sac.warmup_steps,
                             train_cfg.updates_per_cycle > 0)
        return sac_explorer(trainer.rollout_cycle,
                            train_cfg.steps_per_cycle * train_cfg.num_envs, epoch,
                            train_cfg.eval_every)

