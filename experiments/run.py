"""`python -m experiments.run experiment=NAME [overrides]`: run one experiment in Hydra's run dir.

Outputs (the resolved config, results.json, plots, ...) land in the run directory; a bad
value fails before any compilation with the field, the value and what is allowed.

The console shows progress bars, what the experiment prints, warnings and errors; run.log in
the run directory keeps all of it plus the INFO logging (orbax's checkpoint lines, JAX's
backend probing), which would otherwise bury the tables.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from experiments.conf import register

register()
log = logging.getLogger("experiments.run")


class _LogLines:
    """A stdout that also hands each complete line to `log` at INFO, so run.log gets it."""

    def __init__(self, stream):
        self.stream, self.pending = stream, ""

    def write(self, text: str) -> int:
        self.stream.write(text)
        *lines, self.pending = (self.pending + text).split("\n")
        for line in lines:
            log.info(line)
        return len(text)

    def __getattr__(self, name):  # flush, encoding, isatty, ...: the real stream's
        return getattr(self.stream, name)


def quiet_console() -> None:
    """Lift the console handlers Hydra set up to WARNING; the file handler (run.log) keeps
    INFO. Python warnings go through logging too, so run.log holds them as well."""
    for handler in logging.getLogger().handlers:
        if not isinstance(handler, logging.FileHandler):
            handler.setLevel(max(handler.level, logging.WARNING))
    logging.captureWarnings(True)


@hydra.main(version_base=None, config_name="run")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    quiet_console()
    module = importlib.import_module(f"experiments.{cfg.experiment.name}")
    with contextlib.redirect_stdout(_LogLines(sys.stdout)):
        try:
            results = module.run(cfg, run_dir)
        except (ValueError, NotImplementedError) as error:
            log.info("error: %s", error)
            print(f"error: {error}", file=sys.stderr)
            sys.exit(2)
        (run_dir / "results.json").write_text(json.dumps(results, indent=2))
        print(f"results in {run_dir}")


if __name__ == "__main__":
    main()
