"""The ``deconf`` command line: each command on each file format, and one-line errors for bad files."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

import deconf
from deconf.checks.heldout import import_arviz
from deconf.cli import COMMANDS, build_parser, main
from deconf.testing import ppca_data


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    x = ppca_data(120, 6, 2, seed=0).x
    np.save(d / "x.npy", x)
    np.savetxt(d / "x.csv", x, delimiter=",", header=",".join(f"f{j}" for j in range(6)), comments="")
    np.savetxt(d / "plain.csv", x, delimiter=",")
    xr.Dataset({"obs": (("row", "feature"), x)}).to_netcdf(d / "x.nc")
    xr.Dataset({"a": (("r", "f"), x), "b": (("r", "f"), x)}).to_netcdf(d / "two.nc")
    y = x.copy()
    y[2, 3] = np.nan
    np.save(d / "nan.npy", y)
    (d / "words.csv").write_text("a,b\nfoo,bar\n")
    np.save(d / "flat.npy", x[:, 0])
    np.save(d / "objects.npy", np.array(["a", "b"]))
    return d, x


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in ("fit", "check", "compare"):
        assert name in out
    for name in COMMANDS:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        help_text = capsys.readouterr().out
        assert e.value.code == 0
        if name != "report":  # every stochastic command takes a seed; report only renders a file
            assert "--seed" in help_text


@pytest.mark.parametrize("name", ["x.npy", "x.csv", "plain.csv", "x.nc"])
def test_check_on_each_format(files, name, tmp_path, capsys):
    d, _ = files
    figures = [] if name != "x.npy" else ["check_row_pvalues.png", "check_heldout_ppc.png"]
    extra = [] if figures else ["--no-figures"]
    full = name in ("x.npy", "x.nc")
    extra += ["--full"] if full else []
    rc = main(["check", str(d / name), "-k", "2", "--num-samples", "20", "--seed", "1", "-o", str(tmp_path), *extra])
    assert rc == 0
    out = capsys.readouterr().out
    assert "overall p-value" in out and "KS" in out and "calibration of the per-row p-values is" in out
    if full:  # every draw, as ArviZ InferenceData
        idata = import_arviz().from_netcdf(str(tmp_path / "check.nc"))
        assert {"posterior", "posterior_predictive", "observed_data", "log_likelihood"} <= set(idata.groups())
        assert idata.observed_data.attrs["seed"] == 1
    else:  # compact by default: the summary and the per-row values
        ds = xr.load_dataset(tmp_path / "check.nc")
        assert ds.attrs["seed"] == 1 and ds["row_pvalue"].dims == ("checked_row",)
        assert (tmp_path / "check.nc").stat().st_size < 50_000
    for f in figures:
        assert (tmp_path / f).stat().st_size > 1000


def test_compare_writes_table_netcdf_and_figure(files, tmp_path, capsys):
    d, _ = files
    rc = main(["compare", str(d / "x.npy"), "-k", "1-3", "--num-samples", "20", "-o", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "chosen:" in out and "held-out ll/entry" in out
    ds = xr.load_dataset(tmp_path / "compare.nc")
    assert list(ds["latent_dim"].values) == [1, 2, 3] and "chosen_model" in ds.attrs
    assert (tmp_path / "compare.png").stat().st_size > 1000


def test_fit_saves_a_loadable_substitution(files, tmp_path, capsys):
    d, x = files
    rc = main(["fit", str(d / "x.nc"), "-k", "2", "--num-samples", "20", "-o", str(tmp_path)])
    assert rc == 0
    sub = deconf.load(tmp_path / "substitution.safetensors")
    np.testing.assert_allclose(sub.obs, x)
    np.testing.assert_allclose(np.load(tmp_path / "z.npy"), sub.z_values)
    assert sub.check.latent_dim == 2 and sub.check["latent_dim"] == 2
    rc = main(["fit", str(d / "x.npy"), "--no-check", "-o", str(tmp_path / "b")])
    assert rc == 0 and deconf.load(tmp_path / "b" / "substitution.safetensors").check is None


def test_same_seed_same_output(files, tmp_path):
    d, _ = files
    for sub in ("a", "b"):
        main(["check", str(d / "x.npy"), "--num-samples", "15", "--no-figures", "-o", str(tmp_path / sub)])
    a, b = (xr.load_dataset(tmp_path / s / "check.nc") for s in ("a", "b"))
    xr.testing.assert_equal(a["observed_stat"], b["observed_stat"])
    xr.testing.assert_equal(a["row_pvalue"], b["row_pvalue"])


@pytest.mark.parametrize(
    "name,message",
    [
        ("missing.npy", "no such file"),
        ("nan.npy", "NaN"),
        ("words.csv", "not a numeric CSV"),
        ("flat.npy", "2-D"),
        ("objects.npy", "real numbers"),
        ("two.nc", "--var"),
        ("x.unknown", "no such file"),
    ],
)
def test_bad_files_give_one_line_and_exit_2(files, name, message, tmp_path, capsys):
    d, _ = files
    rc = main(["check", str(d / name), "--no-figures", "-o", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_unknown_format_and_bad_options(files, tmp_path, capsys):
    d, _ = files
    (tmp_path / "x.xlsx").write_bytes(b"\x00")
    assert main(["check", str(tmp_path / "x.xlsx")]) == 2
    assert "unknown format" in capsys.readouterr().err
    assert main(["check", str(d / "x.npy"), "-k", "9", "-o", str(tmp_path)]) == 2
    assert "latent_dim" in capsys.readouterr().err
    assert main(["check", str(d / "x.npy"), "-m", "nope", "-o", str(tmp_path)]) == 2
    with pytest.raises(SystemExit) as e:
        main(["check", str(d / "x.npy"), "--heldout-frac", "1.5"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        build_parser().parse_args(["compare", "x.npy", "-k", "one"])


def test_console_script_has_no_traceback(files, tmp_path):
    d, _ = files
    r = subprocess.run([sys.executable, "-m", "deconf.cli", "check", str(d / "nan.npy")], capture_output=True, text=True,
                       cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_deconf_debug_prints_the_traceback_with_the_one_line_error(files, capsys, monkeypatch):
    from deconf.cli import main

    d, _ = files
    monkeypatch.setenv("DECONF_DEBUG", "1")
    assert main(["check", str(d / "nan.npy")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().splitlines()[-1].startswith("deconf check: error:")
    monkeypatch.setenv("DECONF_DEBUG", "0")
    assert main(["check", str(d / "nan.npy")]) == 2
    assert "Traceback" not in capsys.readouterr().err
