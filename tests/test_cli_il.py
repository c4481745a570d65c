"""CLI commands of the IL layer: demo, experiment, report (smoke profiles)."""

from __future__ import annotations

import pytest

from deconf.cli import main
from deconf.il.expert import EXPERT_PATH

pytestmark = pytest.mark.skipif(not EXPERT_PATH.exists(), reason="bundled expert weights missing")


def test_demo_smoke_prints_table_and_writes_png(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    assert main(["demo", "--profile", "smoke", "-o", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    from deconf.il.paper.demo import DEMO_LABELS, REFIT_LABEL

    for row in (*(f"| {label} |" for label in (*DEMO_LABELS, REFIT_LABEL)), "**What this shows:**",
                "predictive check: p-value"):
        assert row in out
    assert (tmp_path / "demo" / "demo_results.png").stat().st_size > 1000
    table = (tmp_path / "demo" / "demo_results.md").read_text()
    assert table.count("|") > 20
    # the CLI ran the substitute's fit and check in a second process; in one process the table is the same
    from deconf.il.paper.demo import run_demo

    one = run_demo("smoke", out_dir=tmp_path / "one", progress=False, echo=lambda s: None, workers=1)
    assert one["table"] + "\n" == table
    # the strongest combination: the graph search runs over kept state | previous action | z
    search = next(r for r in one["rows"] if r["key"] == "search")
    assert {"x0", "a_prev0", "z0"} <= set(search["inputs"].split(",")), search["inputs"]
    with pytest.raises(ValueError, match="workers must be 1 or 2"):
        run_demo("smoke", out_dir=tmp_path / "bad", workers=3)


def test_experiment_and_report_smoke(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    out = tmp_path / "res"
    args = ["experiment", "--tables", "1", "--seeds", "1", "--profile", "smoke", "--only", "drop2-none",
            "--out", str(out), "--workers", "1"]
    assert main(args) == 0
    assert "no deconfounder, mask learning" in capsys.readouterr().out
    assert (out / "RESULTS.md").exists() and (out / "figure3_mask_learning.png").exists()
    assert main(["report", str(out / "results.nc"), "-o", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "RESULTS.md").read_text().startswith("# Results")
    assert main(["report", str(tmp_path / "missing.nc")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_experiment_rejects_bad_tables():
    with pytest.raises(SystemExit) as e:
        main(["experiment", "--tables", "9"])
    assert e.value.code == 2


def test_the_demo_runs_the_committed_experiments_best_sequence_substitute():
    """The demo's substitute is the sequence model and k that compare chose for its setting in results/v2, and its
    graph search runs on that z (the strongest combination measured there)."""
    from pathlib import Path

    from deconf.il.paper.demo import DEMO_CELLS, DEMO_K, DEMO_MODEL
    from deconf.il.paper.sweep import load_choices

    drop = DEMO_CELLS[2].drop_dims
    choice = load_choices(Path(__file__).resolve().parents[1] / "results" / "v2", [drop])[drop]
    assert (DEMO_MODEL, DEMO_K) == (choice.best_sequence, choice.latent_dim[choice.best_sequence])
    search = next(c for c in DEMO_CELLS if c.mask_learning)
    assert (search.deconfounder, search.latent_dim, search.mask_mode, search.drop_dims) == (DEMO_MODEL, DEMO_K, "expert", drop)


@pytest.fixture
def walker_standin(tmp_path, monkeypatch):
    """Walker2d-v5 with a stand-in expert (an untrained actor): the commands' task plumbing, not the expert."""
    from dataclasses import replace

    import torch

    from deconf.il import tasks
    from deconf.il.expert import ExpertActor

    torch.manual_seed(0)
    path = ExpertActor(17, 6).save(tmp_path / "walker_standin.safetensors")
    monkeypatch.setitem(tasks.TASKS, "walker2d", replace(tasks.TASKS["walker2d"], expert_path=path))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    return path


def test_demo_and_experiment_on_another_task(tmp_path, walker_standin, capsys):
    assert main(["demo", "--task", "walker2d", "--profile", "smoke", "-o", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert "expert episodes on Walker2d-v5" in out and "state dim 3 of 17, thigh angle" in out
    assert "Walker2d-v5 with the thigh angle (state dim 3 of 17) hidden" in out
    res = tmp_path / "res"
    args = ["experiment", "--task", "walker2d", "--tables", "2", "--seeds", "1", "--profile", "smoke", "--only",
            "expert,drop1-none", "--skip", "mask,dagger", "--out", str(res), "--workers", "1"]
    assert main(args) == 0
    text = (res / "RESULTS.md").read_text()
    assert "Table 2: Walker2d-v5, torso angle hidden" in text
    import xarray as xr

    with xr.open_dataset(res / "results.nc", engine="h5netcdf") as f:
        assert f.attrs["task"] == "walker2d" and "Walker2d-v5" in f.attrs["title"]
        assert set(f.config.values.tolist()) == {"expert", "drop1-none", "drop1-none-noprev"}
    # a Hopper sweep into the Walker2d folder is refused (its cells are another task's)
    bad = ["experiment", "--task", "hopper", "--tables", "5", "--seeds", "1", "--profile", "smoke", "--only",
           "expert", "--out", str(res), "--workers", "1"]
    capsys.readouterr()
    assert main(bad) == 2
    assert "holds the 'walker2d' task's cells, not 'hopper'" in capsys.readouterr().err
    assert main(["experiment", "--task", "walker2d", "--tables", "4"]) == 2
    assert "task walker2d has tables 1,2; got 4" in capsys.readouterr().err
