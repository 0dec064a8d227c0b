"""`python -m experiments.run experiment=NAME [overrides]`: run one experiment in Hydra's run dir.

Outputs (the resolved config, results.json, plots, ...) land in the run directory; a bad
value fails before any compilation with the field, the value and what is allowed.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from experiments.conf import register

register()


@hydra.main(version_base=None, config_name="run")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    module = importlib.import_module(f"experiments.{cfg.experiment.name}")
    try:
        results = module.run(cfg, run_dir)
    except (ValueError, NotImplementedError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    (run_dir / "results.json").write_text(json.dumps(results, indent=2))
    print(f"results in {run_dir}")


if __name__ == "__main__":
    main()
