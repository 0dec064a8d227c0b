"""What the MFS rollout carries between chunks and cycles (`MFSState`, its episode buffers) and
what crosses between the device and the host (the host's `Decisions`, a chunk's `Report`).

Each environment writes its transitions into an episode buffer at its own episode step t, so a
rewind to t_start re-simulates and overwrites slots t_start.. : Algorithm 1's drop of the
transitions after t_start comes for free (`keep_crash_transitions` stores the dropped ones in
the replay buffer at the rewind instead). A cycle is one episode of every environment
(steps_per_cycle = max_steps) and stores exactly steps_per_cycle transitions per environment
when all have finished it. An environment done early runs ahead into its next episodes (up
to `run_ahead` of them; the buffer holds run_ahead + 1 episodes), so at large E a cycle lasts
about as long as the average environment needs rather than the slowest. The first scenes of
the run_ahead + 1 episodes an environment may start before the next cycle ends are drawn when
a cycle ends, so no step samples scenes. The rollout's state
(`MFSState`: episode buffers, history, plans) is the TrainCarry's `explore` field, so
checkpoints hold it and a resumed run continues exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from mfsjax import sim
from mfsjax.puzzle import History, PlanBuffer, PuzzleFlags

Array = Any


@struct.dataclass
class Episodes:
    """K = run_ahead + 1 episodes of each environment: episode k writes row k % K, its step t
    at slot t."""

    obs: Array  # (K, T + 1, E, n, obs_dim) the observation on arriving at step t
    action: Array  # (K, T, E, n, 2)
    reward: Array  # (K, T, E, n)
    shaping: Array  # (K, T, E, n) the progress part of the reward
    crashed: Array  # (K, T, E, n) bool
    arrived: Array  # (K, T, E, n) bool
    from_plan: Array  # (K, T, E, n) bool: the action was the expert's (plan or policy)
    sim: sim.SimState  # (K, T, E, n, ...) the state step t started from


@struct.dataclass
class MFSState:
    """What the MFS rollout of one seed carries between chunks and cycles (the TrainCarry's
    `explore`)."""

    episodes: Episodes
    history: History  # (E, T_H + 1, ...) the last T_H + 1 states of each environment
    plans: PlanBuffer  # (E, H, n, 2) each environment's plans
    episode: Array  # (E,) int32 episodes finished since the run began: the one it works on
    history_valid_from: Array  # (E,) int32 the last rewind's t_start: earlier history slots
    #   hold the abandoned branch
    window_end: Array  # (E,) int32 crashes at steps <= this start no search (-1: none)
    marked: Array  # (E, n) bool: a failed search's vehicles, whose next crash stands (retry)
    paused: Array  # (E,) bool waiting for the host on a puzzle
    puzzle: PuzzleFlags  # (E, ...) the crash each paused environment waits on
    plans_before: tuple  # ((E, n) step, (E, n) active) of the plans before the paused step
    hf_steps: Array  # () int32 HF steps simulated since the last finish, rewound ones included
    gated_out: Array  # () int32 crash components the gate let stand since the last finish
    scenes: tuple  # ((K, E, ...) EnvState, (K, E, n, o) obs) the first scene of each
    #   environment's episodes e with e % K = k, drawn ahead once a cycle
    reached: Array  # () float32 moving average of the share of vehicles that reached their
    #   target in a stored episode (search_fade="reaches")
    finite: Array  # () bool every action so far was finite


def explore_sharding(state: MFSState, mesh) -> MFSState:
    """The MFSState's (S, ...) shardings on a (seed, env) mesh: each environment's rows with its
    environment (the env axis of the episode buffers is their fourth, of the scenes their
    third), the counters by seed."""
    on = lambda *axes: NamedSharding(mesh, PartitionSpec("seed", *axes))
    by_env = {field.name: jax.tree.map(lambda _: on("env"), getattr(state, field.name))
              for field in dataclasses.fields(state)}
    return state.replace(**{
        **by_env, "episodes": jax.tree.map(lambda _: on(None, None, "env"), state.episodes),
        "scenes": jax.tree.map(lambda _: on(None, "env"), state.scenes),
        "hf_steps": on(), "gated_out": on(), "reached": on(), "finite": on()})


class Decisions(NamedTuple):
    """The host's answer for the paused environments of one seed, one row per decided
    environment (D rows, a power of two; padding rows have index E and are dropped)."""

    index: Array  # (D,) int32: the decided environments
    rewind: Array  # (D,) bool: go back to the puzzle's t_start and follow the new plans
    plan_action: Array  # (D, H, n, 2) the plans' actions (mfs; unused by expert)
    plan_length: Array  # (D, n) int32 steps of each vehicle's plan, 0 for no plan


def rows_bucket(count: int, num_envs: int) -> int:
    """The rows a transfer of `count` environments' data pads to: the next power of two (at
    most E), so the transfers compile for at most log2(E) + 1 sizes."""
    return min(num_envs, 1 << max(0, count - 1).bit_length())


class Report(NamedTuple):
    paused: Array  # (E,) bool
    complete: Array  # () bool: every environment finished the cycle's episode
    steps: Array  # () int32 steps the chunk took (in lockstep over the environments)
