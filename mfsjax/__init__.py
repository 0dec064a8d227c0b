"""mfsjax: multi-fidelity simulators for multi-agent RL (MFS-MARL) in JAX."""
