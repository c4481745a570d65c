"""Run every ``benchmarks/bench_*.py`` (each exposes ``run() -> dict``) and write ``benchmarks/results.json``.

Each entry: ``{"name": {"ratio": float, "target": float, "better": "lower" | "higher", "detail": {...}}}``.
Ratios compare against a baseline timed in the same process, so they travel across machines better than seconds.
Usage: ``python benchmarks/run.py [name-substring ...]``.
"""

from __future__ import annotations

import importlib.util
import json
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "results.json"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    results = json.loads(OUT.read_text()) if OUT.exists() else {}
    failed = []
    for path in sorted(HERE.glob("bench_*.py")):
        if argv and not any(a in path.stem for a in argv):
            continue
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        t0 = time.perf_counter()
        try:
            spec.loader.exec_module(mod)
            entries = mod.run()
        except Exception:
            traceback.print_exc()
            failed.append(path.stem)
            continue
        print(f"[{path.stem}: {time.perf_counter() - t0:.0f} s]", flush=True)
        for entry in entries.values():
            entry.setdefault("detail", {})["machine"] = f"{platform.machine()} {platform.python_version()}"
        results.update(entries)
    OUT.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(f"\n{'benchmark':34s} {'ratio':>8s} {'target':>8s}  better  met")
    for name, e in sorted(results.items()):
        ok = e["ratio"] <= e["target"] if e["better"] == "lower" else e["ratio"] >= e["target"]
        print(f"{name:34s} {e['ratio']:8.3f} {e['target']:8.2f}  {e['better']:6s}  {'yes' if ok else 'NO'}")
    print(f"\nwritten to {OUT}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
