"""`python -m experiments.run experiment=NAME [overrides]`: run one experiment in Hydra's run dir.

Outputs (the resolved config, results.json, plots, ...) land in the run directory. A bad
value fails before any compilation with one line on stderr, `error: <field>=<value> is invalid:
allowed ...`, and exit status 2: the library's `ConfigError`s, and Hydra's own errors for the
overrides (an unknown field, a value of the wrong type, an unknown option of a group, bad
syntax), which `override_error` finds by composing the configuration before Hydra's main does.
Any other exception keeps its traceback.

The console shows progress bars, what the experiment prints, warnings and errors; run.log in
the run directory keeps all of it plus the INFO logging (orbax's checkpoint lines, JAX's
backend probing), which would otherwise bury the tables.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sys
from pathlib import Path

import hydra
from hydra import compose, initialize
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException, MissingConfigException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

from experiments.conf import experiment_module, import_all, register
from mfsjax.loggers import LoggerUnavailable, check_kind
from mfsjax.rundir import RunDirError, hold, write_atomic
from mfsjax.stopping import Stopped
from mfsjax.validation import ConfigError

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
    quiet_console()
    module = experiment_module(cfg.experiment.name)
    with contextlib.redirect_stdout(_LogLines(sys.stdout)):
        try:
            check_kind(cfg.logger)
            import_all(cfg.imports)
            with hold(run_dir, cfg.resume, cfg.overwrite):  # Ctrl-C before training: one line
                write_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
                results = module.run(cfg, run_dir)
                write_atomic(run_dir / "results.json", json.dumps(results, indent=2))
        except (ConfigError, RunDirError, LoggerUnavailable) as error:
            _exit(f"error: {error}", 2)
        except Stopped as stopped:
            _exit(str(stopped), stopped.exit_code)
        print(f"results in {run_dir}")


def _exit(line: str, status: int) -> None:
    """The run's last line on stderr (and in run.log), then exit with status."""
    log.info("%s", line)
    print(line, file=sys.stderr)
    sys.exit(status)


TYPES = {"Integer": "an int", "Float": "a number", "Boolean": "true or false",
         "String": "a string"}  # OmegaConf's names of a field's type


def compose_run(overrides: list[str]) -> DictConfig:
    """The runner's configuration with these overrides, as Hydra's main composes it."""
    with initialize(version_base=None, config_path=None):
        return compose(config_name="run", overrides=overrides)


def override_error(overrides: list[str], multirun: bool = False) -> str | None:
    """One line naming the first override Hydra cannot compose the configuration with, its
    value and what is allowed; None when they compose. multirun: each value of a sweep is
    tried (with the other sweeps at their first value)."""
    try:
        for variant in _variants(overrides, multirun):
            compose_run(variant)
    except HydraException as error:
        return describe_hydra_error(error, overrides)
    return None


def _variants(overrides: list[str], multirun: bool) -> list[list[str]]:
    """The overrides as one run composes them: without multirun as given; with it, one list
    per value of each sweep."""
    if not multirun:
        return [overrides]
    parsed = OverridesParser.create().parse_overrides(overrides)
    one = lambda o, value: f"{o.get_key_element()}={value}"
    first = [one(o, next(iter(o.sweep_string_iterator()))) if o.is_sweep_override()
             else o.input_line for o in parsed]
    variants = [first]
    for i, o in enumerate(parsed):
        if o.is_sweep_override():
            variants += [first[:i] + [one(o, value)] + first[i + 1:]
                         for value in o.sweep_string_iterator()]
    return variants


def describe_hydra_error(error: HydraException, overrides: list[str]) -> str:
    """Hydra's error for these overrides as `<override> is invalid: allowed ...`."""
    cause = error.__cause__
    if isinstance(error, MissingConfigException) and error.options and error.missing_cfg_file:
        group = error.missing_cfg_file.rsplit("/", 1)[0]
        override = _override_for(group, overrides, separator="=")
        return f"{override} is invalid: allowed one of {', '.join(error.options)}"
    key = getattr(cause, "full_key", None)
    if isinstance(cause, ValidationError) and key:
        found = re.search(r"converted to (\w+)", str(cause))
        allowed = TYPES.get(found.group(1), found.group(1)) if found else _first_line(cause)
        return f"{_override_for(key, overrides)} is invalid: allowed {allowed}"
    if isinstance(cause, (ConfigAttributeError, ConfigKeyError)) and key:
        override = _override_for(key, overrides)
        parent = key.rpartition(".")[0]
        return (f"{override} is invalid: allowed a field of {parent or 'the top level'} "
                f"({_fields(parent, [o for o in overrides if o != override])})")
    return " ".join(line.strip() for line in str(error).splitlines() if line.strip())


def _override_for(key: str, overrides: list[str], separator: str = "") -> str:
    """The override of key (with a +, ++ or ~ prefix too), else key itself."""
    for override in overrides:
        if override.lstrip("+~").split("=", 1)[0] == key:
            return override
    return key + separator


def _fields(node: str, overrides: list[str]) -> str:
    """The field names of a config node (the top level for ""), or "?" if it cannot say."""
    try:
        cfg = compose_run(overrides)
    except HydraException:
        return "?"
    value = OmegaConf.select(cfg, node) if node else cfg
    return ", ".join(str(k) for k in value.keys()) if isinstance(value, DictConfig) else "?"


def _first_line(error: Exception) -> str:
    return str(error).splitlines()[0] if str(error) else type(error).__name__


def run(argv: list[str]) -> None:
    """Check the overrides in argv, then hand over to Hydra's main. Other command-line flags
    (--help, --cfg, --config-name, ...) skip the check: Hydra handles them as usual."""
    flags = [arg for arg in argv if arg.startswith("-")]
    if set(flags) <= {"-m", "--multirun"}:
        message = override_error([arg for arg in argv if not arg.startswith("-")],
                                 multirun=bool(flags))
        if message is not None:
            print(f"error: {message}", file=sys.stderr)
            sys.exit(2)
    main()


if __name__ == "__main__":
    run(sys.argv[1:])
