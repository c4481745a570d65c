"""Hardening, second try-out (issue 25, items 3-6): messages that mislead, files, ``compare``, episodes in the CLI.

One block per item; each case fails on the code before the fix. CLI errors are one line on stderr, exit code 2
and no output folder left behind.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

import deconf
from deconf.checks import compare, select
from deconf.cli import CLIError, load_matrix, main
from deconf.models import MODELS, PPCA, PoissonFactorization
from deconf.testing import lgssm_data, ppca_data


@pytest.fixture(scope="module")
def x():
    return ppca_data(150, 6, 2, seed=0).x


def cli(args, capsys):
    """Run the CLI; returns (exit code, stdout, stderr)."""
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err.strip()


def assert_one_line_error(rc, err, *needles, absent=()):
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    for n in absent:
        assert n not in err, err


def leftovers(folder):
    """Hidden staging folders the CLI left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".partial"))


# ---------------------------------------------------------------------------------------------- 3: messages
def test_nan_error_offers_what_works_where_mask_is_not_taken(x, tmp_path, capsys):
    y = x.copy()
    y[4, 2] = np.nan
    sub = deconf.substitute(x, latent_dim=1, check=False)
    for call in (lambda: deconf.substitute(y, latent_dim=1, check=False), lambda: sub.transform(y),
                 lambda: compare(y, latent_dims=[1], num_samples=5)):
        with pytest.raises(ValueError, match=r"NaN.*row 4.*drop or impute") as e:
            call()
        assert "mask" not in str(e.value)
    np.save(tmp_path / "nan.npy", y)
    rc, _, err = cli(["fit", tmp_path / "nan.npy", "-o", tmp_path / "o"], capsys)
    assert_one_line_error(rc, err, "NaN", "drop or impute", absent=("mask",))
    with pytest.raises(ValueError, match="mask="):  # a model's own fit takes mask=, so there it is offered
        PPCA(1).fit(y)


@pytest.mark.parametrize("alpha,exc", [(2, ValueError), (-1, ValueError), (0, ValueError), (1.0, ValueError),
                                       (float("nan"), ValueError), ("x", TypeError), (True, TypeError),
                                       (None, TypeError)])
def test_compare_checks_alpha_before_any_fit(x, alpha, exc, monkeypatch):
    def no_fit(*a, **k):
        raise AssertionError("fitted before alpha was checked")

    monkeypatch.setattr(sys.modules["deconf.checks.compare"], "predictive_check", no_fit)  # the module, not compare()
    with pytest.raises(exc, match="alpha"):
        compare(x, latent_dims=[1, 2], alpha=alpha)
    table = xr.Dataset({v: (("model", "latent_dim"), np.zeros((1, 1))) for v in
                        ("heldout_loglik", "heldout_loglik_se", "calibration_pvalue")},
                       coords={"model": ["ppca"], "latent_dim": [1]})
    with pytest.raises(exc, match="alpha"):
        select(table, alpha=alpha)


def test_npy_that_is_not_npy_data_never_suggests_an_unsafe_load(tmp_path, capsys):
    (tmp_path / "text.npy").write_text("1,2,3\n4,5,6\n")
    with open(tmp_path / "pickled.npy", "wb") as f:
        pickle.dump([[1.0, 2.0], [3.0, 4.0]], f)
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}, 2.0], dtype=object), allow_pickle=True)
    np.savez(tmp_path / "archive", a=np.zeros((3, 2)))
    (tmp_path / "archive.npz").rename(tmp_path / "archive.npy")
    expected = {"text.npy": ("text", ".csv"), "pickled.npy": ("pickle", "never loads"),
                "objects.npy": ("objects", "never loads"), "archive.npy": ("zip",)}
    for name, needles in expected.items():
        rc, _, err = cli(["check", tmp_path / name, "--no-figures", "-o", tmp_path / "o"], capsys)
        assert_one_line_error(rc, err, name, *needles, absent=("allow_pickle", "unsafe"))
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text,how,pandas_args", [
    ("1,5;2,25;3,0\n4,0;5,5;6,25\n7,5;8,0;9,75\n", "';' and ',' as the decimal mark", "sep=';', decimal=','"),
    ("a;b;c\n1,5;2,25;3,0\n4,0;5,5;6,25\n", "';' and ',' as the decimal mark", "sep=';', decimal=','"),
    ("1.5;2;3\n4;5;6.5\n", "separated by ';'", "sep=';'"),
    ("1.5\t2\t3\n4\t5\t6.5\n", "separated by tabs", "sep='\\t'"),
])
def test_csv_with_other_separators_or_decimal_commas_is_named_so(tmp_path, capsys, text, how, pandas_args):
    (tmp_path / "eu.csv").write_text(text)
    rc, _, err = cli(["fit", tmp_path / "eu.csv", "-o", tmp_path / "o"], capsys)
    assert_one_line_error(rc, err, "eu.csv", how, pandas_args, "'.' as the decimal mark", absent=("header",))
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text,message", [("", "is empty"), ("\n\n", "is empty"), ("a,b,c\n", "no data rows")])
def test_empty_csv_is_one_error_without_a_numpy_warning(tmp_path, capsys, text, message):
    (tmp_path / "empty.csv").write_text(text)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(CLIError, match=message):
            load_matrix(tmp_path / "empty.csv")
        rc, _, err = cli(["check", tmp_path / "empty.csv", "--no-figures", "-o", tmp_path / "o"], capsys)
    assert [str(w.message) for w in caught] == []
    assert_one_line_error(rc, err, message)


def test_standardize_hint_only_where_standardizing_changes_the_fit(x):
    from deconf.cli import _verdict

    mixed = x * np.array([1000.0, 1, 0.01, 300, 1, 1])
    rejected = SimpleNamespace(calibration_pvalue=0.001)
    assert "try --standardize" in _verdict(rejected, mixed, False, PPCA(1))
    for model in (PoissonFactorization(1, encode="quantile"), PoissonFactorization(1)):  # bins ignore scale;
        text = _verdict(rejected, mixed, False, model)  # scaled counts are no counts
        assert "is rejected" in text and "standardize" not in text
    assert "standardize" not in _verdict(rejected, mixed, True, PPCA(1))


# ---------------------------------------------------------------------------------------------- 4: files
def test_utf8_csv_with_a_byte_order_mark_is_read(tmp_path):
    (tmp_path / "bom.csv").write_text("1,2,3\n4,5,6.5\n7,8,1\n", encoding="utf-8-sig")
    np.testing.assert_array_equal(load_matrix(tmp_path / "bom.csv"), [[1, 2, 3], [4, 5, 6.5], [7, 8, 1]])
    (tmp_path / "bomh.csv").write_text("a,b,c\n1,2,3\n4,5,6\n", encoding="utf-8-sig")
    assert load_matrix(tmp_path / "bomh.csv").shape == (2, 3)
    (tmp_path / "crlf.csv").write_bytes("1,2\r\n3,4.5\r\n".encode("utf-8-sig"))  # what Excel writes on Windows
    np.testing.assert_array_equal(load_matrix(tmp_path / "crlf.csv"), [[1, 2], [3, 4.5]])


def test_sigkill_during_fit_leaves_no_output_folder(x, tmp_path):
    np.save(tmp_path / "x.npy", x)
    out = tmp_path / "out"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "deconf.cli", "fit", str(tmp_path / "x.npy"), "-m", "vae",
                             "-a", "max_steps=1000000", "-a", "tol=0", "--no-check", "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        while not (out.exists() or leftovers(tmp_path)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the fit ended before it could be killed"
        time.sleep(0.5)  # into the fit
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")] == leftovers(tmp_path)  # hidden only


def test_output_folder_appears_whole_and_keeps_other_files(x, tmp_path, capsys):
    np.save(tmp_path / "x.npy", x)
    rc, out, err = cli(["fit", tmp_path / "x.npy", "--no-check", "-o", tmp_path / "new" / "deep"], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "new" / "deep").iterdir()) == ["substitution.safetensors", "z.npy"]
    assert str(tmp_path / "new" / "deep" / "z.npy") in out and ".partial" not in out
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "keep.txt").write_text("mine")
    rc, _, err = cli(["fit", tmp_path / "x.npy", "--no-check", "-o", tmp_path / "old"], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "old").iterdir()) == ["keep.txt", "substitution.safetensors", "z.npy"]
    np.save(tmp_path / "const.npy", np.ones((20, 3)))
    rc, _, err = cli(["fit", tmp_path / "const.npy", "-o", tmp_path / "failed"], capsys)
    assert_one_line_error(rc, err, "no variation")
    assert not (tmp_path / "failed").exists() and leftovers(tmp_path) == [] and leftovers(tmp_path / "new") == []


def test_written_files_and_folder_get_the_umask_permissions(x, tmp_path, capsys):
    np.save(tmp_path / "x.npy", x)
    old = os.umask(0o027)
    try:
        rc, _, err = cli(["fit", tmp_path / "x.npy", "--no-check", "-o", tmp_path / "o"], capsys)
        saved = deconf.substitute(x, latent_dim=1, check=False).save(tmp_path / "direct.safetensors")
    finally:
        os.umask(old)
    assert rc == 0, err
    mode = {p.name: p.stat().st_mode & 0o777 for p in [tmp_path / "o", *(tmp_path / "o").iterdir(), saved]}
    assert mode == {"o": 0o750, "substitution.safetensors": 0o640, "z.npy": 0o640, "direct.safetensors": 0o640}


# ---------------------------------------------------------------------------------------------- 5: compare
def _table(ll, models, data, dims=(1, 2)):
    shape = (len(models), len(dims))
    return xr.Dataset(
        {"heldout_loglik": (("model", "latent_dim"), np.asarray(ll, float).reshape(shape)),
         "heldout_loglik_se": (("model", "latent_dim"), np.full(shape, 0.01)),
         "calibration_pvalue": (("model", "latent_dim"), np.ones(shape))},
        coords={"model": list(models), "latent_dim": list(dims), "data": ("model", list(data))},
    )


def test_select_ranks_only_models_of_the_same_data():
    counts = "quantile counts (10 bins)"
    ds = select(_table([[-1.5, -1.4], [-0.2, -0.1]], ["ppca", "pf"], ["x", counts]))
    assert (ds.attrs["chosen_model"], ds.attrs["chosen_latent_dim"]) == ("ppca", 2)  # pf's higher ll is of bins
    assert ds.attrs["ranked_data"] == "x" and ds.attrs["unranked_models"] == "pf"
    assert "not ranked: pf" in ds.attrs["selection_note"] and counts in ds.attrs["selection_note"]
    ds = select(_table([[-0.2, -0.1]], ["pf"], [counts]))  # models of one data (here the bins) are ranked
    assert ds.attrs["chosen_model"] == "pf" and ds.attrs["unranked_models"] == ""


def test_compare_labels_each_models_data_and_the_cli_says_which_is_ranked(tmp_path, capsys):
    real = ppca_data(80, 4, 1, seed=1).x
    np.save(tmp_path / "real.npy", real)
    rc, out, err = cli(["compare", tmp_path / "real.npy", "--models", "ppca,pf", "-a", "pf.encode=quantile",
                        "-a", "pf.max_steps=20", "-a", "pf.hidden=[8]", "-k", "1", "--num-samples", "5",
                        "--no-figures", "-o", tmp_path / "c"], capsys)
    assert rc == 0, err
    assert "not ranked: pf" in out and "quantile counts (10 bins)" in out and " of " in out.splitlines()[0] + " "
    ds = xr.load_dataset(tmp_path / "c" / "compare.nc")
    assert list(ds["data"].values) == ["x", "quantile counts (10 bins)"]
    assert ds.attrs["chosen_model"] == "ppca" and ds.attrs["unranked_models"] == "pf"


def test_compare_notes_when_the_chosen_k_is_the_largest_tried(tmp_path, capsys):
    x3 = ppca_data(200, 6, 3, seed=0).x
    ds = compare(x3, latent_dims=[1, 2], num_samples=10)
    assert ds.attrs["chosen_latent_dim"] == 2
    assert "largest latent dimension tried" in ds.attrs["grid_note"] and "extend the grid" in ds.attrs["grid_note"]
    assert compare(ppca_data(200, 6, 1, seed=0).x, latent_dims=[1, 2], num_samples=10).attrs["grid_note"] == ""
    top = compare(ppca_data(200, 3, 2, seed=1).x, latent_dims=[1, 2], num_samples=10)  # k = p - 1: nothing larger
    assert top.attrs["chosen_latent_dim"] == 2 and top.attrs["grid_note"] == ""
    np.save(tmp_path / "x3.npy", x3)
    rc, out, err = cli(["compare", tmp_path / "x3.npy", "-k", "1,2", "--num-samples", "10", "--no-figures",
                        "-o", tmp_path / "c"], capsys)
    assert rc == 0, err
    assert "note: k=2 is the largest of --latent-dims" in out and "-k 1-4" in out
    assert "largest latent dimension" in xr.load_dataset(tmp_path / "c" / "compare.nc").attrs["grid_note"]


# ---------------------------------------------------------------------------------------------- 6: CLI, sequences
def _help(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


def test_model_help_lists_the_registry(capsys, monkeypatch):
    for command in ("fit", "check"):
        text = _help(command, capsys)
        assert f"factor model: {', '.join(MODELS)}" in text and "lgssm" in text and "dmm" in text
    assert f"of {', '.join(MODELS)}" in _help("compare", capsys)
    monkeypatch.setitem(MODELS, "newmodel", PPCA)  # derived from the registry, not typed out
    assert "newmodel" in _help("fit", capsys)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    d = tmp_path_factory.mktemp("episodes")
    data = lgssm_data(3, 20, 3, 1, seed=0)
    np.save(d / "x.npy", data.x)
    np.save(d / "starts.npy", data.episode_starts.astype(np.int64))
    np.savetxt(d / "starts.csv", data.episode_starts.astype(int), fmt="%d")
    ids = np.repeat(["run-a", "run-b", "run-c"], 20)
    lines = ["episode,f0,f1,f2"] + [f"{e},{a:.17g},{b:.17g},{c:.17g}" for e, (a, b, c) in zip(ids, data.x)]
    (d / "x.csv").write_text("\n".join(lines) + "\n", encoding="utf-8-sig")  # a BOM before the column's name
    return d, data


def test_fit_check_and_compare_take_episode_starts(episodes, tmp_path, capsys):
    d, data = episodes
    fast = ["-m", "lgssm", "-a", "max_iter=3"]
    rc, out, err = cli(["fit", d / "x.npy", *fast, "--no-check", "--episode-starts", d / "starts.npy",
                        "-o", tmp_path / "a"], capsys)
    assert rc == 0, err
    assert "(3 episodes)" in out
    sub = deconf.load(tmp_path / "a" / "substitution.safetensors")
    np.testing.assert_array_equal(sub.episode_starts, data.episode_starts)
    rc, out, err = cli(["fit", d / "x.csv", *fast, "--no-check", "--episode-column", "episode",
                        "-o", tmp_path / "b"], capsys)
    assert rc == 0, err
    sub_b = deconf.load(tmp_path / "b" / "substitution.safetensors")
    np.testing.assert_array_equal(sub_b.episode_starts, data.episode_starts)
    np.testing.assert_array_equal(sub_b.obs, data.x)  # the id column is not data
    np.testing.assert_allclose(sub_b.z_values, sub.z_values)
    rc, out, err = cli(["check", d / "x.npy", *fast, "--episode-starts", d / "starts.csv", "--num-samples", "5",
                        "--no-figures", "-o", tmp_path / "c"], capsys)
    assert rc == 0, err
    assert "lgssm on 60 rows (3 episodes)" in out
    rc, out, err = cli(["compare", d / "x.csv", "--models", "ppca,lgssm", "-a", "lgssm.max_iter=3", "-k", "1",
                        "--episode-column", "episode", "--num-samples", "5", "--no-figures", "-o", tmp_path / "e"],
                       capsys)
    assert rc == 0, err
    assert "(3 episodes)" in out
    rc, out, err = cli(["fit", d / "x.npy", *fast, "--no-check", "-o", tmp_path / "f"], capsys)
    assert rc == 0 and "one episode; --episode-starts or --episode-column give several" in out


def test_bad_episode_options_are_one_error_each_before_fitting(episodes, tmp_path, capsys, monkeypatch):
    d, data = episodes

    def no_fit(*a, **k):
        raise AssertionError("fitted before the episode option was checked")

    monkeypatch.setattr(deconf, "substitute", no_fit)
    starts = data.episode_starts.astype(int)
    bad = {"short.npy": starts[:-1], "two.npy": np.where(np.arange(60) == 20, 2, starts),
           "late.npy": np.r_[0, starts[1:]], "single.npy": np.where(np.arange(60) == 21, 1, starts),
           "wide.npy": np.stack([starts, starts], 1)}
    for name, values in bad.items():
        np.save(tmp_path / name, values)
    (tmp_path / "mixed.csv").write_text("episode,a,b\n" + "".join(f"{e},{i},{i % 3}\n" for i, e in
                                                                  enumerate([1, 1, 2, 2, 1, 1])))
    lgssm = ["-m", "lgssm"]
    cases = [
        (["fit", d / "x.npy", *lgssm, "--episode-starts", tmp_path / "short.npy"], ("has 59 rows", "x.npy has 60")),
        (["fit", d / "x.npy", *lgssm, "--episode-starts", tmp_path / "two.npy"], ("row 20 holds 2", "only 0 and 1")),
        (["fit", d / "x.npy", *lgssm, "--episode-starts", tmp_path / "late.npy"], ("row 0 is 0", "make it 1")),
        (["fit", d / "x.npy", *lgssm, "--episode-starts", tmp_path / "single.npy"], ("length 1", "row 20")),
        (["fit", d / "x.npy", *lgssm, "--episode-starts", tmp_path / "wide.npy"], ("one column", "(60, 2)")),
        (["fit", d / "x.npy", *lgssm, "--episode-starts", tmp_path / "missing.npy"], ("--episode-starts", "no such")),
        (["fit", d / "x.npy", "--episode-starts", d / "starts.npy"], ("sequence models", "ppca treat the rows")),
        (["check", d / "x.npy", "--episode-starts", d / "starts.npy"], ("sequence models",)),
        (["compare", d / "x.npy", "--models", "ppca,vae", "--episode-starts", d / "starts.npy"], ("ppca, vae",)),
        (["fit", d / "x.csv", *lgssm, "--episode-starts", d / "starts.npy", "--episode-column", "episode"],
         ("not both",)),
        (["fit", d / "x.csv", *lgssm, "--episode-column", "run"],
         ("--episode-column run", "no column 'run'", "episode, f0, f1, f2")),
        (["fit", d / "x.npy", *lgssm, "--episode-column", "episode"], ("--episode-column episode", "header line")),
        (["fit", tmp_path / "mixed.csv", *lgssm, "--episode-column", "episode"],
         ("episode '1' starts again at row 4", "together")),
    ]
    for argv, needles in cases:
        rc, _, err = cli([*argv, "-o", tmp_path / "o"], capsys)
        assert_one_line_error(rc, err, *needles)
        assert not (tmp_path / "o").exists() and leftovers(tmp_path) == []
