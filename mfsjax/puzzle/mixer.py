"""The policy mixer (paper IV.C, equation 3, Figure 7): a dep vehicle takes its plan's action
while its plan runs and it has not arrived, every other vehicle the trained policy's.

`PlanBuffer` holds each environment's plans on the device with a fixed horizon; `mixed_action`
and `step_plans` take any leading batch axes and are jit/vmap-able; `install_plans` writes new
plans from the host. The mixed policy is for exploration only; evaluation uses the policy.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class PlanBuffer:
    """Each environment's current plans, one per vehicle slot."""

    action: jax.Array  # (..., H, n, 2) the plan's action for each vehicle at each plan step
    length: jax.Array  # (..., n) int32 steps in the vehicle's plan (at most H)
    step: jax.Array  # (..., n) int32 plan steps the vehicle has taken
    active: jax.Array  # (..., n) bool: the vehicle follows its plan (dep, not yet arrived)

    @property
    def horizon(self) -> int:
        return self.action.shape[-3]


def init_plans(n_vehicles: int, horizon: int = 100,
               batch_shape: tuple[int, ...] = ()) -> PlanBuffer:
    """No plans: every vehicle follows the policy. horizon: the longest plan kept (steps)."""
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon={horizon!r} is invalid: allowed an int >= 1")
    shape = tuple(batch_shape) + (n_vehicles,)
    return PlanBuffer(action=jnp.zeros(tuple(batch_shape) + (horizon, n_vehicles, 2)),
                      length=jnp.zeros(shape, jnp.int32), step=jnp.zeros(shape, jnp.int32),
                      active=jnp.zeros(shape, bool))


def following(plans: PlanBuffer) -> jax.Array:
    """(..., n) bool: vehicles whose plan runs this step."""
    return plans.active & (plans.step < plans.length)


def mixed_action(plans: PlanBuffer, policy_action) -> tuple[jax.Array, jax.Array]:
    """-> (action (..., n, 2), from_plan (..., n) bool): equation 3 for one step."""
    batch = plans.step.ndim - 1
    index = jnp.minimum(plans.step, plans.horizon - 1)[..., None, :, None]
    planned = jnp.take_along_axis(plans.action, index, axis=batch).squeeze(batch)
    use = following(plans)
    return jnp.where(use[..., None], planned, policy_action), use


def step_plans(plans: PlanBuffer, arrived, crashed=None) -> PlanBuffer:
    """After a step: plans move on one step; a vehicle that arrived (or crashed, when given)
    hands back to the policy, as does one whose plan has ended."""
    step = plans.step + plans.active
    done = jnp.asarray(arrived, bool) if crashed is None else (
        jnp.asarray(arrived, bool) | jnp.asarray(crashed, bool))
    return plans.replace(step=step.astype(jnp.int32),
                         active=plans.active & ~done & (step < plans.length))


@jax.jit
def _write(plans: PlanBuffer, env, mask, action, length) -> PlanBuffer:
    """Rows env (K,) take the masked vehicles' new plans; rows with env >= E are dropped."""
    old = jax.tree.map(lambda x: x[jnp.minimum(env, x.shape[0] - 1)], plans)
    new = PlanBuffer(action=jnp.where(mask[:, None, :, None], action, old.action),
                     length=jnp.where(mask, length, old.length),
                     step=jnp.where(mask, 0, old.step), active=mask | old.active)
    return jax.tree.map(lambda field, rows: field.at[env].set(rows, mode="drop"), plans, new)


def install_plans(plans: PlanBuffer, installs: Iterable[tuple[int, Sequence[int], np.ndarray]]
                  ) -> PlanBuffer:
    """Host side: start new plans. plans has one batch axis of E environments; each install is
    (env, dep vehicle indices, actions (steps, len(dep), 2)) such as a successful Plan's.

    Each dep vehicle's plan restarts at step 0; a plan longer than the horizon is cut there.
    Installs for one environment are merged (several puzzles of one crash step).
    """
    n_envs, horizon, n = plans.action.shape[0], plans.horizon, plans.action.shape[-2]
    rows: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for env, dep, actions in installs:
        if not 0 <= env < n_envs:
            raise ValueError(f"env={env} is invalid: allowed 0 <= env < {n_envs}")
        dep = list(dep)
        actions = np.asarray(actions, dtype=np.float32)[:horizon]
        if actions.shape[1:] != (len(dep), 2):
            raise ValueError(f"actions of shape {actions.shape} for dep={tuple(dep)}: allowed "
                             f"(steps, {len(dep)}, 2)")
        empty = (np.zeros(n, bool), np.zeros((horizon, n, 2), np.float32),
                 np.zeros(n, np.int32))
        mask, action, length = rows.setdefault(env, empty)
        mask[dep] = True
        action[:len(actions), dep] = actions
        length[dep] = len(actions)
    if not rows:
        return plans
    size = 1 << (len(rows) - 1).bit_length()  # pad to a power of two: few distinct shapes
    env = np.full(size, n_envs, np.int32)
    env[:len(rows)] = list(rows)
    pad = lambda items: np.stack(items + [np.zeros_like(items[0])] * (size - len(items)))
    masks, actions, lengths = (pad([row[i] for row in rows.values()]) for i in range(3))
    return _write(plans, jnp.asarray(env), jnp.asarray(masks), jnp.asarray(actions),
                  jnp.asarray(lengths))
