"""The benchmarks' report I/O: where a benchmark's JSON report goes by default (named for the
case it measures), the pieces of that name, the commit timed, and writing the report. One
module that every benchmark imports, rather than each importing another benchmark.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path


def git_commit() -> str | None:
    """The short commit of the code a benchmark times (read at its start: others may commit
    while it runs); None outside a git checkout."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


RESULTS = Path(__file__).parent / "results"


def case_path(benchmark: str, parts: list[str]) -> Path:
    """benchmarks/results/<benchmark>_<part>_....json: a benchmark's default report, named for
    the case it measures (E and each setting that changes what is timed; not the commit, which
    the report records), so that a later run of the same case replaces the file."""
    return RESULTS / ("_".join([benchmark, *(part for part in parts if part)]) + ".json")


def envs_part(envs) -> str:
    """e1_e1024 for E = 1 and 1024."""
    return "_".join(f"e{e}" for e in envs)


def number_part(x: float) -> str:
    """200 for 200.0, 11.513, 1e9 for 1e9."""
    return re.sub(r"e\+?0*(\d)", r"e\1", f"{x:g}")


def write_report(path: Path, report: dict) -> None:
    """A benchmark's JSON report at path (its folder made), and a line saying where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=str))
    print(f"\nwrote {path}")
