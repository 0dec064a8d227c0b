"""The Hydra experiment runner (`python -m experiments.run experiment=NAME`) and its experiments."""
