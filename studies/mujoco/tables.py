"""What the MuJoCo study tables share: the markdown table of the committed eval.csv logs beside a
table script, one row per run, and its command line (no flags; --help prints the script's
docstring)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def print_table(directory: Path, runs: dict, summarise, header: list[str], row) -> int:
    """Print a markdown table: `header`, then row(stem, RUNS entry, summarise(log)) for each run
    whose log directory/<stem>.csv exists (a missing one is reported on stderr); exit status 0."""
    lines = list(header)
    for stem, entry in runs.items():
        path = directory / f"{stem}.csv"
        if not path.is_file():
            print(f"missing {path.relative_to(ROOT)}", file=sys.stderr)
            continue
        lines.append(row(stem, entry, summarise(path)))
    print("\n".join(lines))
    return 0


def cli(doc: str, main) -> int:
    """A table script's entry point: --help prints `doc`, otherwise main() prints the table."""
    argparse.ArgumentParser(description=doc,
                            formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    return main()
