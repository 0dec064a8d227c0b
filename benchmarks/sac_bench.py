"""SAC update throughput (ours beside sbx's, same machine, same run) and the whole cycle's rate.

    python -m benchmarks.sac_bench            # a few minutes on 2 cores
    python -m benchmarks.sac_bench --quick    # one round of one second each

Updates: batch 256, observation 130, action 2, twin critics, learned temperature, on a full
replay buffer of 10^5 rows; ours runs the cycle's 20 updates fused in one compiled call
(sampling on the device), sbx (`pip install -e .[bench]`) its `train(gradient_steps=20)`
(one compiled loop, batches sampled on the host from its replay buffer). Rows: the preset's
MLP 128-128 with LayerNorm, and sbx's default 256-256 with and without LayerNorm; both sides
get the same network. The two contenders alternate in rounds and each keeps its best round, so
other load on the machine (the output records the load average) hurts both alike.
Cycle: the paper's cycle (100 HF steps of 6 vehicles with 128 rays per environment, store,
20 updates) at E environments, in cycles and HF transitions per second.
Prints tables and writes JSON (default benchmarks/results/sac_bench.json).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.report import write_report
from mfsjax.sac import SACConfig, Transition, buffer_add, buffer_init, make_sac
from mfsjax.sim import SimConfig
from mfsjax.train import RunSpec, TrainConfig, make_trainer, seed_keys

OBS_DIM, ACTION_DIM, BATCH, K = 130, 2, 256, 20
NETWORKS = (((128, 128), True), ((256, 256), True), ((256, 256), False))
ENV_COUNTS = (1, 16)
TARGET_RATIO = 1.5
DEFAULT_OUT = Path(__file__).parent / "results" / "sac_bench.json"


def full_buffer(capacity: int = 100_000):
    key = jax.random.PRNGKey(0)
    k_obs, k_action, k_reward, k_next = jax.random.split(key, 4)
    rows = Transition(
        obs=jax.random.uniform(k_obs, (capacity, OBS_DIM), minval=-1, maxval=1),
        action=jax.random.uniform(k_action, (capacity, ACTION_DIM), minval=-1, maxval=1),
        reward=jax.random.normal(k_reward, (capacity,)),
        next_obs=jax.random.uniform(k_next, (capacity, OBS_DIM), minval=-1, maxval=1),
        terminated=jnp.zeros((capacity,), bool))
    return jax.jit(buffer_add)(buffer_init(capacity, OBS_DIM, ACTION_DIM), rows)


def ours(hidden, layer_norm):
    """A function running K fused updates per call, warm."""
    sac = make_sac(SACConfig(hidden=hidden, layer_norm=layer_norm, batch_size=BATCH), OBS_DIM)
    update_k = jax.jit(sac.update_k, static_argnames="k", donate_argnums=0)
    state = {"agent": sac.init(jax.random.PRNGKey(1)), "key": jax.random.PRNGKey(2),
             "buffer": full_buffer()}

    def run():
        state["key"], key = jax.random.split(state["key"])
        state["agent"], _ = update_k(state["agent"], state["buffer"], key, k=K)
        jax.block_until_ready(state["agent"])
    run()
    return run


def sbx_contender(hidden, layer_norm):
    """sbx's SAC on a dummy environment of the same sizes with a full buffer, or None."""
    try:
        import gymnasium as gym
        from sbx import SAC
    except ImportError:
        return None

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (OBS_DIM,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (ACTION_DIM,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}

    model = SAC("MlpPolicy", Dummy(), batch_size=BATCH, buffer_size=100_000, learning_starts=0,
                learning_rate=3e-3, policy_kwargs=dict(net_arch=list(hidden),
                                                       layer_norm=layer_norm), seed=0)
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    buffer.observations[:] = rng.uniform(-1, 1, buffer.observations.shape)
    buffer.next_observations[:] = rng.uniform(-1, 1, buffer.next_observations.shape)
    buffer.actions[:] = rng.uniform(-1, 1, buffer.actions.shape)
    buffer.rewards[:] = rng.normal(size=buffer.rewards.shape)
    buffer.full = True
    model._setup_learn(total_timesteps=1)

    def run():
        model.train(gradient_steps=K, batch_size=BATCH)
        jax.block_until_ready(model.policy.actor_state.params)
    run()
    return run


def best_rate(run, seconds: float, work: int) -> float:
    """work units per second over the calls made within `seconds`."""
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or calls < 2:
        run()
        calls += 1
    return calls * work / (time.perf_counter() - start)


def bench_updates(rounds: int, seconds: float) -> list[dict]:
    rows = []
    for hidden, layer_norm in NETWORKS:
        contenders = {"mfsjax": ours(hidden, layer_norm)}
        other = sbx_contender(hidden, layer_norm)
        if other is not None:
            contenders["sbx"] = other
        rates = {name: 0.0 for name in contenders}
        for _ in range(rounds):
            for name, run in contenders.items():
                rates[name] = max(rates[name], best_rate(run, seconds, K))
        row = {"hidden": list(hidden), "layer_norm": layer_norm,
               "mfsjax_updates_per_s": rates["mfsjax"],
               "sbx_updates_per_s": rates.get("sbx")}
        row["ratio"] = rates["mfsjax"] / rates["sbx"] if "sbx" in rates else None
        rows.append(row)
    return rows


def bench_cycles(rounds: int, seconds: float) -> list[dict]:
    sim_cfg = SimConfig()
    rows = []
    for num_envs in ENV_COUNTS:
        train_cfg = TrainConfig(num_envs=num_envs)
        trainer = make_trainer(RunSpec(train_cfg, sim_cfg, SACConfig()))
        state = {"carry": trainer.init(seed_keys(train_cfg))}
        policy = jnp.asarray(False)

        def cycle():
            carry, chunk = trainer.rollout_cycle(state["carry"], policy)
            carry = trainer.store_cycle(carry, chunk)
            state["carry"], _ = trainer.update_k(carry)
            jax.block_until_ready(state["carry"])
        cycle()
        rate = max(best_rate(cycle, seconds, 1) for _ in range(rounds))
        rows.append({"num_envs": num_envs, "cycles_per_s": rate,
                     "hf_transitions_per_s": rate * train_cfg.steps_per_cycle * num_envs,
                     "seconds_per_1000_cycles": 1000 / rate})
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=3.0, help="per contender and round")
    parser.add_argument("--quick", action="store_true", help="one round of one second")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    rounds, seconds = (1, 1.0) if args.quick else (args.rounds, args.seconds)
    load_before = os.getloadavg()[0]
    updates = bench_updates(rounds, seconds)
    cycles = bench_cycles(rounds, seconds)
    report = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "jax": jax.__version__, "device": str(jax.devices()[0]),
                          "load_average": [load_before, os.getloadavg()[0]]},
              "batch": BATCH, "obs_dim": OBS_DIM, "updates_per_call": K,
              "updates": updates, "cycles": cycles, "target_ratio": TARGET_RATIO}
    print(f"SAC updates/s (batch {BATCH}, obs {OBS_DIM}, {K} per call; load average "
          f"{load_before:.1f})")
    print(f"{'MLP':>9} {'LayerNorm':>9} {'mfsjax':>9} {'sbx':>9} {'ratio':>7}")
    for row in updates:
        sbx = "-" if row["sbx_updates_per_s"] is None else f"{row['sbx_updates_per_s']:.0f}"
        ratio = "-" if row["ratio"] is None else f"{row['ratio']:.2f}x"
        print(f"{'-'.join(map(str, row['hidden'])):>9} {str(row['layer_norm']):>9} "
              f"{row['mfsjax_updates_per_s']:>9.0f} {sbx:>9} {ratio:>7}")
    print(f"target: {TARGET_RATIO}x sbx" + ("" if updates[0]["ratio"] is not None
                                          else " (sbx not installed: pip install -e .[bench])"))
    print("\nWhole cycle (paper preset: 100 HF steps x E envs, 6 vehicles, 128 rays, 20 updates)")
    print(f"{'E':>5} {'cycles/s':>9} {'HF steps/s':>11} {'s / 1000 cycles':>16}")
    for row in cycles:
        print(f"{row['num_envs']:>5} {row['cycles_per_s']:>9.2f} "
              f"{row['hf_transitions_per_s']:>11.0f} {row['seconds_per_1000_cycles']:>16.0f}")
    write_report(args.out, report)
    return report


if __name__ == "__main__":
    main()
