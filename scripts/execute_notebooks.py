"""Execute the notebooks in place so that they are committed with their outputs and plots.

    python scripts/execute_notebooks.py                    # every notebook, about 1.5 minutes
    python scripts/execute_notebooks.py algorithm1.ipynb

Runs each notebook top to bottom in a fresh `python3` kernel with cwd = notebooks/ and one BLAS
thread, as tests/test_notebooks.py does, and writes it back only if every cell succeeded.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"


def main(names: list[str]) -> int:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    for name in names or sorted(p.name for p in NB_DIR.glob("*.ipynb")):
        path = NB_DIR / name
        if not path.is_file():
            print(f"error: {path} does not exist", file=sys.stderr)
            return 2
        nb = nbformat.read(path, as_version=4)
        t0 = time.perf_counter()
        try:
            NotebookClient(nb, timeout=900, kernel_name="python3", record_timing=False,
                           resources={"metadata": {"path": str(NB_DIR)}}).execute()
        except CellExecutionError as e:
            print(f"error: {name} failed, left unchanged: {str(e).splitlines()[0]}",
                  file=sys.stderr)
            return 1
        nbformat.write(nb, path)
        print(f"{name}: executed in {time.perf_counter() - t0:.0f} s, "
              f"{path.stat().st_size / 1e3:.0f} kB")
    return 0


def parse_args(argv: list[str] | None = None) -> list[str]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", metavar="NOTEBOOK",
                   help="file names inside notebooks/ (default: every notebook there)")
    return p.parse_args(argv).names


if __name__ == "__main__":
    sys.exit(main(parse_args()))
