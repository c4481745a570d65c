"""Execute every notebook here in place on the full data (``make notebooks``), so the committed copies show their
tables and figures. The test suite executes them separately, in their smoke setting (``DECONF_SMOKE=1``).

Usage: ``python notebooks/execute.py [NAME.ipynb ...]`` (default: all notebooks in this folder).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent


def execute(path: Path, timeout: int = 3600) -> float:
    """Run ``path`` top to bottom with its folder as working directory and write it back with its outputs."""
    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    nbformat.write(nb, path)
    return time.perf_counter() - t0


def main(argv: list[str]) -> None:
    os.environ.pop("DECONF_SMOKE", None)  # the full data
    os.environ.pop("MPLBACKEND", None)  # the kernel's inline backend, so figures are stored in the notebook
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    paths = [HERE / a for a in argv] if argv else sorted(HERE.glob("*.ipynb"))
    for p in paths:
        print(f"{p.name}: executing ...", flush=True)
        print(f"{p.name}: done in {execute(p):.0f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
