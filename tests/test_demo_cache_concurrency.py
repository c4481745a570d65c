"""The demonstration cache under concurrent writers: processes that generate the same dataset at once (two sweep
workers, two test workers) all get it whole, and no staging folder is left behind."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

SCRIPT = """
import sys, numpy as np
from deconf.il.demonstrations import generate_demonstrations
d = generate_demonstrations(lambda o: np.full(3, 0.1), 3, seed=0, root=sys.argv[1], progress=False,
                            max_episode_steps=20)
print(len(d), repr(float(d.observations.sum())))
"""


def test_concurrent_generations_of_one_dataset_agree(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp_path)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(3)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    got = {o.strip() for o, _ in outs}
    assert len(got) == 1 and next(iter(got)).startswith("60 "), got
    assert not list(tmp_path.glob(".staging-*"))
    from deconf.il.demonstrations import generate_demonstrations

    again = generate_demonstrations(lambda o: np.full(3, 0.1), 3, seed=0, root=tmp_path, progress=False,
                                    max_episode_steps=20)  # the cached copy loads as generated
    assert f"{len(again)} {float(again.observations.sum())!r}" in got
