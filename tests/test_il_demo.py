"""The demo's headline (issue 25, item 7): rows named as a reader would, R² only where z is read, one computed
sentence of what the table shows and how sure it is, and a figure of the returns and the differences to plain BC.

Synthetic rows (no demo run); ``tests/test_cli_il.py`` runs the demo itself on the smoke profile.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from deconf.il.paper.demo import DEMO_KEYS, DEMO_LABELS, REFIT_KEY, REFIT_LABEL, _row
from deconf.il.paper.report import demo_sentence, demo_table, demo_verdict, plot_demo, save_figure

N = 20
SEEDS = np.arange(10_000, 10_000 + N)
NAMES = "x0,x1,x3,a_prev0,z0,z1"
PROF = SimpleNamespace(eval_episodes=N)


def rows(bc_z_gain: float, *, search_mask: str = "110100", refit_mask: str = "111111", noise: float = 50.0) -> list:
    """Rows as run_demo builds them; BC + z is plain BC plus ``bc_z_gain`` per episode (and episode noise)."""
    rng = np.random.default_rng(0)
    base = 2000 + 400 * rng.standard_normal(N)  # episode-to-episode spread shared by every row (same reset seeds)
    returns = {"expert": 3300 + 20 * rng.standard_normal(N), "oracle": base + 1200, "bc": base,
               "bc_z": base + bc_z_gain + noise * rng.standard_normal(N), "search": base - 300}
    out = []
    for key, label in zip(DEMO_KEYS, DEMO_LABELS):
        z = key in ("bc_z", "search")
        out.append(_row(key, label, returns[key], SEEDS, mask=search_mask if key == "search" else "",
                        inputs="" if key == "expert" else NAMES if z else "x0,x1,x3,a_prev0", r2=0.7 if z else np.nan,
                        r2_x=0.4, queries=2000 if key == "search" else 0))
    out.append(_row(REFIT_KEY, REFIT_LABEL, base + bc_z_gain / 2, SEEDS, mask=refit_mask, inputs=NAMES, r2=0.7,
                    r2_x=0.4, queries=2000))
    return out


def table_row(table: str, label: str) -> list[str]:
    line = next(line for line in table.splitlines() if line.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_rows_are_named_for_a_reader_and_r2_only_where_z_is_read():
    table = demo_table(rows(300.0), PROF, 0)
    for jargon in ("oracle", "guarded", "graph-conditioned", "configuration"):
        assert jargon not in table, jargon
    assert table_row(table, "BC + z (z: a state-space model's estimate of the hidden state)")[3] == "0.70"
    search = table_row(table, "BC on inputs chosen by expert queries")  # its graph dropped z: no R²
    assert search[3] == "" and search[4] == "state, previous action"
    assert table_row(table, "plain BC")[3:5] == ["", "state, previous action"]
    assert table_row(table, "BC retrained on the chosen inputs")[3:5] == ["0.70", "state, previous action, z"]
    assert table_row(table, "BC on the full state (nothing hidden)")[4] == "full state"
    assert "from the kept state alone: 0.40" in table


def test_the_sentence_says_what_the_numbers_show():
    clear = demo_sentence(rows(300.0))  # +300 with small episode noise: the paired interval excludes 0
    v = demo_verdict(rows(300.0))
    assert v["best"]["key"] == "bc_z" and v["paired"] and v["n"] == N and v["lo"] > 0
    assert v["diff"] == pytest.approx(np.mean(rows(300.0)[3]["returns"] - rows(300.0)[2]["returns"]))
    assert "BC + z (z: a state-space model's estimate of the hidden state), scores +" in clear and "paired over the same 20 episodes" in clear
    assert "on this training seed it beats plain BC" in clear
    assert "own intervals overlap" in clear  # the rows' intervals (episode spread 400) overlap; the pairing separates
    assert "plain BC returns" in clear and "for BC on the full state" in clear
    unsure = demo_sentence(rows(10.0, noise=400.0))
    assert "includes 0" in unsure and "cannot tell it from plain BC" in unsure
    worse = demo_sentence(rows(-200.0, noise=10.0))
    assert "no remedy beats plain BC" in worse
    table = demo_table(rows(300.0), PROF, 0)
    assert table.splitlines()[-1] == clear  # the table ends with it


def test_one_episode_has_no_interval_and_says_so():
    one = [{**r, "returns": r["returns"][:1], "episode_seeds": r["episode_seeds"][:1],
            "ci_low": r["returns"][0], "ci_high": r["returns"][0]} for r in rows(300.0)]
    assert "no interval" in demo_sentence(one)


def test_the_figure_shows_returns_and_differences(tmp_path):
    axes = plot_demo(rows(300.0))
    left, right = axes
    assert len(left.get_yticklabels()) == 6 and len(right.get_yticklabels()) == 4  # all rows; all but expert, plain
    assert "+" in right.get_title()
    assert save_figure(axes, tmp_path / "demo.png").stat().st_size > 1000
