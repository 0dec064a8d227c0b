"""Plain-text tables the experiments and benchmarks print: markdown tables of string cells and
the number format their cells share. A helper, not an experiment: it lives in the library,
which the experiments and the benchmarks both import (a benchmark imports no experiment)."""


def markdown_table(header: list[str], lines: list[list[str]]) -> str:
    """A right-aligned markdown table of string cells."""
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    row = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"
    return "\n".join([row(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|",
                      *map(row, lines)])


def fmt(value, spec: str = ".3g") -> str:
    return "-" if value is None else format(value, spec)
