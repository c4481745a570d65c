"""The machine a number was computed on: CPU model, architecture, vector extensions and numerical libraries.

Training and simulation are deterministic on one machine but not across CPU models (vectorized kernels round
differently, and MuJoCo rollouts amplify the last bits); :func:`machine_id` names what they depend on, for the
cells' ``host`` (:func:`deconf.il.paper.storage.host_id` adds the expert's weights) and the BC store's file names
(:func:`deconf.il.paper.cell.shared_bc`).
"""

from __future__ import annotations

import functools
from pathlib import Path


@functools.cache
def machine_id() -> str:
    """``"AMD EPYC; x86_64; flags 3f9a0c1d; numpy 2.2.6; torch 2.13.0+cpu; mujoco 3.3.7"`` (flags: a digest of the
    CPU's feature flags, which name the vector extensions; parts that cannot be read are left out)."""
    import hashlib
    import importlib.metadata as md
    import platform

    cpu, flags = platform.processor() or "unknown CPU", ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip().lower() == "model name" and cpu == (platform.processor() or "unknown CPU"):
                cpu = value.strip()
            elif name.strip().lower() == "flags" and not flags:  # the vector extensions the kernels may use
                flags = hashlib.sha256(" ".join(sorted(value.split())).encode()).hexdigest()[:8]
    except OSError:
        pass
    libs = [f"flags {flags}"] if flags else []
    for pkg in ("numpy", "torch", "mujoco"):
        try:
            libs.append(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            pass
    return "; ".join([cpu, platform.machine(), *libs])
