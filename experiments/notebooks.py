"""Execute the notebooks in place, so that they are committed with their outputs (figures, tables,
the GIF) and a reader sees them without running anything:

    python -m experiments.notebooks                 # every notebook in notebooks/
    python -m experiments.notebooks notebooks/02_local_puzzle.ipynb

Each notebook runs top to bottom in a fresh python3 kernel with matplotlib's inline backend
(MPLBACKEND is cleared: under Agg a plt.show() stores nothing). Cell timings and execution
counts of a previous run are not kept, so that a rerun changes only what the cells print."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).parent.parent / "notebooks"
CELL_TIMEOUT_S = 600
MAX_BYTES = 2_000_000  # a stored notebook stays small enough to read on GitHub


def execute(notebook: nbformat.NotebookNode, directory: Path) -> nbformat.NotebookNode:
    """Run every cell of `notebook` in a fresh kernel whose working directory is `directory`."""
    client = NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            record_timing=False, resources={"metadata": {"path": str(directory)}})
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on an error
    return notebook


def build(path: Path) -> int:
    """Execute the notebook at `path` and write it back with its outputs; return its size."""
    notebook = execute(nbformat.read(path, as_version=4), path.parent)
    notebook.metadata.pop("widgets", None)
    nbformat.write(notebook, path)
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise SystemExit(f"{path.name}: {size} bytes with outputs, more than {MAX_BYTES}; "
                         f"draw fewer or smaller figures")
    return size


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", type=Path,
                        help="notebooks to execute (default: every one in notebooks/)")
    args = parser.parse_args(argv)
    os.environ.pop("MPLBACKEND", None)  # the kernel inherits the environment
    for path in args.paths or sorted(NOTEBOOKS.glob("*.ipynb")):
        print(f"{path.name}: {build(path) / 1e3:.0f} kB with outputs")


if __name__ == "__main__":
    main()
