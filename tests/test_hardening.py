"""Hardening (issue 10): every bad input one clear error, corrupt files caught, the CLI usable on real data.

One test per item of the issue; CLI errors are one line on stderr, exit code 2 and no file left behind.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import torch
import xarray as xr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import deconf
from deconf.checks import CheckSummary, compare, predictive_check
from deconf.cli import main
from deconf.models import PPCA, VAE
from deconf.testing import ppca_data


@pytest.fixture(scope="module")
def x():
    return ppca_data(150, 6, 2, seed=0).x


def cli(args, capsys):
    """Run the CLI; returns (exit code, stdout, stderr)."""
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err.strip()


def assert_one_line_error(rc, err, *needles):
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


# ---------------------------------------------------------------------------------------------- extreme values
@pytest.mark.parametrize("model,kwargs", [("ppca", {}), ("vae", {"max_steps": 5})])
def test_extreme_entry_is_a_clear_error(x, model, kwargs):
    y = x.copy()
    y[0, 0] = 1e308
    with pytest.raises(ValueError, match="magnitude.*[Rr]escale"):
        deconf.substitute(y, model, latent_dim=1, check=False, **kwargs)


@pytest.mark.parametrize("model,kwargs", [("ppca", {}), ("vae", {"max_steps": 5})])
def test_data_scaled_by_1e160_is_a_clear_error_and_fits_standardized(x, model, kwargs):
    with pytest.raises(ValueError, match="magnitude"):
        deconf.substitute(x * 1e160, model, latent_dim=1, check=False, **kwargs)
    sub = deconf.substitute(x * 1e160, model, latent_dim=1, check=False, standardize=True, **kwargs)
    assert np.isfinite(sub.z_values).all()


@pytest.mark.parametrize("value", [0.0, 3.5])
def test_constant_data_is_a_clear_error_for_fit_check_and_compare(value):
    c = np.full((200, 4), value)
    with pytest.raises(ValueError, match="no variation"):
        deconf.substitute(c, latent_dim=1, check=False)
    with pytest.raises(ValueError, match="no variation"):
        predictive_check("ppca", c, num_samples=5)
    with pytest.raises(ValueError, match="no variation"):
        compare(c, latent_dims=[1], num_samples=5)
    with pytest.raises(ValueError, match="no variation"):  # the VAE used to return a constant z silently
        deconf.substitute(c, "vae", latent_dim=1, check=False, max_steps=5)


def test_cli_extreme_values_exit_2_and_write_nothing(x, tmp_path, capsys):
    y = x.copy()
    y[0, 0] = 1e308
    np.save(tmp_path / "big.npy", y)
    np.save(tmp_path / "const.npy", np.ones((50, 3)))
    for name in ("big.npy", "const.npy"):
        for extra in ([], ["--no-check"]):
            out = tmp_path / f"out-{name}-{len(extra)}"
            rc, _, err = cli(["fit", tmp_path / name, "-o", out, *extra], capsys)
            assert_one_line_error(rc, err, name)
            assert not out.exists()
        rc, _, err = cli(["check", tmp_path / name, "--no-figures", "-o", tmp_path / "c"], capsys)
        assert_one_line_error(rc, err)
        rc, _, err = cli(["compare", tmp_path / name, "-k", "1", "--no-figures", "-o", tmp_path / "c"], capsys)
        assert_one_line_error(rc, err)
        assert not (tmp_path / "c").exists()


def test_rank_deficient_and_mixed_scale_data_fit_with_finite_z(x):
    rank1 = np.outer(np.arange(50.0), np.ones(4))  # exact rank 1: noise variance floored, not 0
    sub = deconf.substitute(rank1, latent_dim=2, check_kwargs={"num_samples": 5})
    assert np.isfinite(sub.z_values).all() and sub.model.noise_variance_ > 0
    mixed = x * np.array([1e100, 1e-100, 1, 1, 1e50, 1])
    sub = deconf.substitute(mixed, latent_dim=1, check_kwargs={"num_samples": 5})
    assert np.isfinite(sub.z_values).all() and np.isfinite(sub.check.pvalue)


# ---------------------------------------------------------------------------------------------- silent wrong answers
def test_csv_with_a_typo_in_the_first_row_is_not_a_header(tmp_path, capsys):
    (tmp_path / "typo.csv").write_text("1,2,x\n3,4,5\n6,7,8\n1,0,2\n")
    rc, _, err = cli(["fit", tmp_path / "typo.csv", "-o", tmp_path / "o"], capsys)
    assert_one_line_error(rc, err, "line 1", "'x'")
    assert not (tmp_path / "o").exists()
    from deconf.cli import load_matrix

    (tmp_path / "head.csv").write_text("a,b,c\n3,4,5\n6,7,8\n")
    assert load_matrix(tmp_path / "head.csv").shape == (2, 3)  # a real header is still skipped
    (tmp_path / "plain.csv").write_text("1,2,3\n3,4,5\n6,7,8\n")
    assert load_matrix(tmp_path / "plain.csv").shape == (3, 3)  # and a numeric first line is data


def test_compare_validates_latent_dims_and_models(x):
    with pytest.raises(TypeError, match="latent_dims"):
        compare(x, latent_dims=[1.7], num_samples=5)
    with pytest.raises(TypeError, match="latent_dims.*string"):
        compare(x, latent_dims="12", num_samples=5)
    ds = compare(x, models="ppca", latent_dims=2, num_samples=5)  # one name is one model, one int one k
    assert list(ds["model"].values) == ["ppca"] and list(ds["latent_dim"].values) == [2]


def test_instance_latent_dim_conflict_is_an_error(x):
    with pytest.raises(ValueError, match="latent_dim=1 conflicts.*latent_dim=3"):
        deconf.substitute(x, PPCA(3), latent_dim=1, check=False)
    assert deconf.substitute(x, PPCA(3), check=False).z.shape == (150, 3)  # the instance's k by default
    assert deconf.substitute(x, PPCA(3), latent_dim=3, check=False).z.shape == (150, 3)


@pytest.mark.parametrize("seed,exc", [(-1, ValueError), (None, TypeError), (1.5, TypeError), ("a", TypeError),
                                      (True, TypeError), (2**64, ValueError)])
def test_bad_seeds_name_seed(x, seed, exc):
    for check in (False, True):
        with pytest.raises(exc, match="seed"):
            deconf.substitute(x, latent_dim=1, seed=seed, check=check)
    with pytest.raises(exc, match="seed"):
        predictive_check("ppca", x, seed=seed)
    with pytest.raises(exc, match="seed"):
        compare(x, seed=seed)
    with pytest.raises(exc, match="seed"):
        PPCA(1).fit(x, seed=seed)


@pytest.mark.parametrize("argv", [["experiment", "--workers", "0"], ["experiment", "--seeds", "0"],
                                  ["fit", "x.npy", "--seed", "-1"], ["train-expert", "--steps", "0"]])
def test_cli_rejects_nonpositive_counts_and_negative_seeds(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "expected a" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- corrupt files
def test_flipped_tensor_bytes_raise(x, tmp_path):
    sub = deconf.substitute(x, latent_dim=2, check=False)
    raw = bytearray(sub.save(tmp_path / "s.safetensors").read_bytes())
    header = 8 + int.from_bytes(raw[:8], "little")
    for offset in (header + 3, header + (len(raw) - header) // 2, len(raw) - 2):  # inside the tensor data
        bad = bytearray(raw)
        bad[offset] ^= 0xFF
        (tmp_path / "bad.safetensors").write_bytes(bytes(bad))
        with pytest.raises(ValueError, match="corrupt.*checksum"):
            deconf.load(tmp_path / "bad.safetensors")


def test_format_version_1_files_still_load(x, tmp_path):
    from safetensors.torch import save_file

    from deconf import io

    sub = deconf.substitute(x, latent_dim=2, check=False)
    tensors, meta = io.read(sub.save(tmp_path / "s.safetensors"))
    assert meta["format_version"] == io.FORMAT_VERSION == "2" and meta["checksum"].startswith("sha256:")
    old = {k: v for k, v in meta.items() if k != "checksum"} | {"format_version": "1"}
    save_file(tensors, str(tmp_path / "v1.safetensors"), metadata=old)
    np.testing.assert_array_equal(deconf.load(tmp_path / "v1.safetensors").transform(x), sub.transform(x))
    no_sum = dict(old, format_version="2")
    save_file(tensors, str(tmp_path / "v2.safetensors"), metadata=no_sum)
    with pytest.raises(ValueError, match="checksum"):
        deconf.load(tmp_path / "v2.safetensors")


def _flip_last_tensor_byte(path, out):
    raw = bytearray(path.read_bytes())
    raw[-2] ^= 0xFF
    out.write_bytes(bytes(raw))
    return out


def test_bc_policy_files_use_the_checked_deconf_format(x, tmp_path):
    from safetensors.torch import save_file

    from deconf import io
    from deconf.il.bc import BCPolicy, load_policy

    pol = BCPolicy(3, 2, (8,), graph_conditioned=True, output="tanh", members=2, columns=[0, 2])
    path = pol.save(tmp_path / "bc.safetensors")
    tensors, meta = io.read(path, type="bc_policy")
    assert meta["format"] == "deconf" and meta["format_version"] == io.FORMAT_VERSION and meta["checksum"]
    back = load_policy(path)
    for (k, v), v2 in zip(pol.state_dict().items(), back.state_dict().values(), strict=True):
        assert torch.equal(v, v2), k
    # a file written before BC policies used deconf.io (format "deconf.bc", version 2, no checksum) still loads
    legacy = {k: v for k, v in meta.items() if k not in ("format", "format_version", "checksum", "type")}
    save_file(tensors, str(tmp_path / "old.safetensors"), metadata={**legacy, "format": "deconf.bc"})
    old = load_policy(tmp_path / "old.safetensors")
    np.testing.assert_array_equal(old.predict(x[:5, :3]), pol.eval().predict(x[:5, :3]))


def test_corrupt_foreign_or_future_bc_policy_files_are_value_errors(x, tmp_path):
    import json

    from safetensors.torch import save_file

    from deconf import io
    from deconf.il.bc import BCPolicy, load_policy

    path = BCPolicy(3, 2, (8,)).save(tmp_path / "bc.safetensors")
    tensors, meta = io.read(path)
    good = path.read_bytes()
    cases = {"truncated": ("not a readable", good[: len(good) // 2]), "pickle": ("not a readable", b"\x80\x04K\x01.")}
    for name, (_, data) in cases.items():
        (tmp_path / name).write_bytes(data)
    cases["flipped"] = ("corrupt.*checksum", _flip_last_tensor_byte(path, tmp_path / "flipped"))
    save_file({"w": torch.zeros(3)}, str(tmp_path / "foreign"), metadata={"format": "pt"})
    cases["foreign"] = ("not a deconf file", None)
    deconf.substitute(x, latent_dim=1, check=False).save(tmp_path / "substitution")
    cases["substitution"] = ("'substitution', not a bc_policy", None)
    io.write(tmp_path / "future", tensors, {**meta, "version": "9"})
    cases["future"] = ("unsupported deconf BC policy version '9'", None)
    legacy = {k: v for k, v in meta.items() if k not in ("format", "format_version", "checksum", "type")}
    save_file(tensors, str(tmp_path / "legacy-future"), metadata={**legacy, "format": "deconf.bc", "version": "3"})
    cases["legacy-future"] = ("unsupported deconf.bc format version '3'", None)
    io.write(tmp_path / "bad-meta", tensors, {**meta, "hidden": "[8"})
    cases["bad-meta"] = ("corrupt BC policy file: invalid metadata", None)
    io.write(tmp_path / "no-meta", tensors, {k: v for k, v in meta.items() if k != "input_dim"})
    cases["no-meta"] = ("corrupt BC policy file: invalid metadata", None)
    io.write(tmp_path / "misfit", tensors, {**meta, "hidden": json.dumps([4])})
    cases["misfit"] = ("corrupt BC policy file: its tensors do not fit", None)
    for name, (message, _) in cases.items():
        with pytest.raises(ValueError, match=message):
            load_policy(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="'bc_policy', not a model or substitution"):
        deconf.load(path)


def test_expert_files_use_the_checked_deconf_format(tmp_path):
    from safetensors.torch import load_file, save_file

    from deconf import io
    from deconf.il.bc import BCPolicy
    from deconf.il.expert import EXPERT_PATH, ExpertActor, load_expert

    shipped = load_file(str(EXPERT_PATH))  # the legacy "deconf.expert" asset loads tensor for tensor
    state = load_expert().state_dict()
    assert set(state) == set(shipped) and all(torch.equal(state[k], v) for k, v in shipped.items())
    actor = ExpertActor(4, 2, (8,))
    path = actor.save(tmp_path / "actor.safetensors")
    tensors, meta = io.read(path, type="expert_actor")
    assert meta["format"] == "deconf" and meta["checksum"]
    assert all(torch.equal(v, load_expert(path).state_dict()[k]) for k, v in actor.state_dict().items())
    with pytest.raises(ValueError, match="corrupt.*checksum"):
        load_expert(_flip_last_tensor_byte(path, tmp_path / "flipped"))
    (tmp_path / "junk").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="not a readable"):
        load_expert(tmp_path / "junk")
    with pytest.raises(ValueError, match="'bc_policy', not an expert_actor"):
        load_expert(BCPolicy(3, 2, (8,)).save(tmp_path / "bc"))
    io.write(tmp_path / "future", tensors, {**meta, "version": "2"})
    with pytest.raises(ValueError, match="unsupported deconf expert actor version '2'"):
        load_expert(tmp_path / "future")
    io.write(tmp_path / "misfit", tensors, {**meta, "hidden": "[16]"})
    with pytest.raises(ValueError, match="corrupt expert actor file"):
        load_expert(tmp_path / "misfit")
    save_file(shipped, str(tmp_path / "legacy-future"), metadata={"format": "deconf.expert", "version": "2"})
    with pytest.raises(ValueError, match="unsupported deconf.expert format version '2'"):
        load_expert(tmp_path / "legacy-future")
    with pytest.raises(FileNotFoundError, match="train-expert"):
        load_expert(tmp_path / "missing.safetensors")


def test_save_onto_a_folder_is_an_error_and_leaves_no_tmp(x, tmp_path):
    sub = deconf.substitute(x, latent_dim=1, check=False)
    (tmp_path / "d").mkdir()
    with pytest.raises(ValueError, match="is a folder"):
        sub.save(tmp_path / "d")
    assert list(tmp_path.rglob("*.tmp")) == []


# ---------------------------------------------------------------------------------------------- CLI
def test_report_on_a_file_that_is_not_results(x, tmp_path, capsys):
    xr.Dataset({"row_pvalue": ("r", np.zeros(3))}).to_netcdf(tmp_path / "check.nc")
    rc, _, err = cli(["report", tmp_path / "check.nc"], capsys)
    assert_one_line_error(rc, err, "check.nc", "not a results file")
    np.save(tmp_path / "x.npy", x)
    rc, _, err = cli(["report", tmp_path / "x.npy"], capsys)
    assert_one_line_error(rc, err, "x.npy", "not a readable netCDF")
    rc, _, err = cli(["report", tmp_path / "check.nc", "-o", tmp_path / "rep"], capsys)
    assert_one_line_error(rc, err)
    assert not (tmp_path / "rep").exists()


def test_experiment_only_nonexistent_fails_before_any_file(tmp_path, capsys):
    rc, _, err = cli(["experiment", "--only", "nonexistent", "--profile", "smoke", "--out", tmp_path / "out"], capsys)
    assert_one_line_error(rc, err, "--only", "leave no configuration", "drop2-ppca1")
    assert not (tmp_path / "out").exists()
    rc, _, err = cli(["experiment", "--only", "drop2-none", "--skip", "drop2", "--profile", "smoke",
                      "--out", tmp_path / "out"], capsys)
    assert_one_line_error(rc, err, "--skip", "leave no configuration")
    assert not (tmp_path / "out").exists()


def test_unwritable_out_dir_fails_before_fitting(x, tmp_path, capsys, monkeypatch):
    np.save(tmp_path / "x.npy", x)

    def no_fit(*a, **k):
        raise AssertionError("fitted before the output folder was checked")

    monkeypatch.setattr(deconf, "substitute", no_fit)
    monkeypatch.setattr("deconf.checks.predictive_check", no_fit)
    monkeypatch.setattr("deconf.checks.compare", no_fit)
    (tmp_path / "file").write_text("")
    for command in (["fit"], ["check"], ["compare"]):
        rc, _, err = cli([*command, tmp_path / "x.npy", "-o", tmp_path / "file" / "sub"], capsys)
        assert_one_line_error(rc, err, "cannot be written")
        rc, _, err = cli([*command, tmp_path / "x.npy", "-o", tmp_path / "file"], capsys)  # used to be [Errno 17]
        assert_one_line_error(rc, err, "existing file, not a folder")


def test_data_argument_that_is_a_folder(tmp_path, capsys):
    rc, _, err = cli(["fit", tmp_path, "-o", tmp_path / "o"], capsys)
    assert_one_line_error(rc, err, "is a folder, not a data file")
    assert not (tmp_path / "o").exists()


def test_sigint_during_startup_prints_no_traceback(tmp_path, x):
    np.save(tmp_path / "x.npy", x)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    # the handler is installed when main starts: an interrupt inside the interpreter's own start-up, before any
    # deconf code runs, is Python's. So the child says when it is about to call main (as the `deconf` script does,
    # with sys.argv), and the interrupts land from just after that, in the lazy imports of numpy/torch and the fit.
    # (Timing the start-up beforehand instead failed on a loaded CI host: its first interrupt came before main.)
    child = ("import os, sys; import deconf.cli as c; "
             f"sys.argv = ['deconf', 'fit', {str(tmp_path / 'x.npy')!r}, '-o', {str(tmp_path / 'o')!r}]; "
             "os.write(1, b'r'); sys.exit(c.main())")
    for delay in (0.02, 0.25, 0.65, 1.35):
        proc = subprocess.Popen([sys.executable, "-c", child], stderr=subprocess.PIPE, stdout=subprocess.PIPE,
                                env=env, cwd=tmp_path)
        assert proc.stdout.read(1) == b"r"
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        err = err.decode()
        assert "Traceback" not in err, (delay, err)
        if proc.returncode != 0:  # it may have finished first
            assert proc.returncode == 130 and err.strip() == "deconf: interrupted", (delay, err)
        shutil.rmtree(tmp_path / "o", ignore_errors=True)


def test_model_args_make_pf_and_def_usable_on_real_data(tmp_path, capsys):
    real = ppca_data(80, 4, 1, seed=1).x
    np.save(tmp_path / "real.npy", real)
    rc, _, err = cli(["fit", tmp_path / "real.npy", "-m", "pf", "-o", tmp_path / "a", "--no-check"], capsys)
    assert_one_line_error(rc, err, "quantile")
    assert not (tmp_path / "a").exists()
    fast = ["-a", "max_steps=20", "-a", "hidden=[8]"]
    rc, out, err = cli(["fit", tmp_path / "real.npy", "-m", "pf", "-a", "encode=quantile", *fast, "--no-check",
                        "-o", tmp_path / "a"], capsys)
    assert rc == 0, err
    assert deconf.load(tmp_path / "a" / "substitution.safetensors").model.encode == "quantile"
    rc, _, err = cli(["check", tmp_path / "real.npy", "-m", "def", "-a", "likelihood=normal", *fast,
                      "--num-samples", "5", "--no-figures", "-o", tmp_path / "b"], capsys)
    assert rc == 0, err
    rc, _, err = cli(["compare", tmp_path / "real.npy", "--models", "ppca,pf", "-a", "pf.encode=quantile",
                      "-a", "pf.max_steps=20", "-k", "1", "--num-samples", "5", "--no-figures", "-o", tmp_path / "c"],
                     capsys)
    assert rc == 0, err
    rc, _, err = cli(["fit", tmp_path / "real.npy", "-a", "bogus=1", "-o", tmp_path / "d"], capsys)
    assert_one_line_error(rc, err, "bogus", "ppca has no such option")
    assert not (tmp_path / "d").exists()


def test_standardize_is_stored_and_applied_by_transform(x, tmp_path):
    scaled = x * np.array([1000.0, 1, 1, 0.01, 1, 500])
    sub = deconf.substitute(scaled, latent_dim=2, standardize=True, check=False)
    z = PPCA(2).fit((scaled - scaled.mean(0)) / scaled.std(0)).posterior_mean((scaled - scaled.mean(0)) / scaled.std(0))
    np.testing.assert_allclose(sub.z_values, z, atol=1e-8)
    np.testing.assert_allclose(sub.transform(scaled[:7]), z[:7], atol=1e-8)
    np.testing.assert_array_equal(sub.augmented[:, :6], scaled)  # obs stays in the original units
    back = deconf.load(sub.save(tmp_path / "s.safetensors"))
    np.testing.assert_array_equal(back.transform(scaled), sub.transform(scaled))
    assert back.standardization is not None
    with pytest.raises(ValueError, match="fitted on 6"):
        sub.transform(scaled[:, :5])


def test_cli_standardize_and_the_scale_hint(tmp_path, capsys):
    d = ppca_data(300, 5, 2, seed=0).x * np.array([1000.0, 1, 0.01, 300, 1])
    np.save(tmp_path / "wine.npy", d)
    rc, out, err = cli(["check", tmp_path / "wine.npy", "-k", "1", "--num-samples", "20", "--no-figures",
                        "-o", tmp_path / "a"], capsys)
    assert rc == 0, err
    assert "is rejected" in out and "try --standardize" in out
    rc, out, err = cli(["fit", tmp_path / "wine.npy", "-k", "2", "--standardize", "--num-samples", "20",
                        "-o", tmp_path / "b"], capsys)
    assert rc == 0, err
    assert "standardized" in out and "try --standardize" not in out
    sub = deconf.load(tmp_path / "b" / "substitution.safetensors")
    np.testing.assert_allclose(sub.standardization.scale, d.std(0))


# ---------------------------------------------------------------------------------------------- warnings
def test_two_row_fit_warns(x):
    with pytest.warns(UserWarning, match="2 rows for 6 features"):
        sub = deconf.substitute(x[:2], latent_dim=1, check=False)
    assert np.isfinite(sub.z_values).all()


def test_read_only_arrays_do_not_warn(x):
    ro = x.copy()
    ro.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sub = deconf.substitute(ro, latent_dim=1, check=False)
        sub.transform(ro)
        deconf.substitute(ro, "vae", latent_dim=1, check=False, max_steps=3)


def test_fit_prints_the_verdict_and_labels_the_check_refit(x, tmp_path, capsys):
    np.save(tmp_path / "x.npy", x)
    rc, out, err = cli(["fit", tmp_path / "x.npy", "-k", "2", "--num-samples", "20", "-o", tmp_path / "o"], capsys)
    assert rc == 0, err
    assert "calibration of the per-row p-values is" in out and "check's refit" in out
    assert "fit time" not in out and " in " in out.splitlines()[0]


# ---------------------------------------------------------------------------------------------- one summary type
def test_check_is_one_frozen_summary_before_and_after_save(x, tmp_path):
    sub = deconf.substitute(x, latent_dim=2, check_kwargs={"num_samples": 10})
    assert isinstance(sub.check, CheckSummary) and sub.check_result is not None
    assert sub.check.pvalue == sub.check_result.pvalue
    back = deconf.load(sub.save(tmp_path / "s.safetensors"))
    assert isinstance(back.check, CheckSummary) and back.check == sub.check and back.check_result is None
    assert back.check.calibration == sub.check["calibration"]
    with pytest.raises(AttributeError):
        sub.check.pvalue = 0.0


def test_cli_help_texts_and_defaults():
    from deconf.cli import build_parser

    parser = build_parser()
    from deconf.il.tasks import get_task

    args = parser.parse_args(["train-expert"])
    assert args.task == "hopper" and args.steps is None  # None: the task's recipe
    assert get_task(args.task).expert_recipe == {"algo": "sac", "steps": 160_000, "seed": 0}
    assert parser.parse_args(["train-expert", "--task", "Walker2d-v5"]).task == "walker2d"
    with pytest.raises(SystemExit):
        parser.parse_args(["train-expert", "--task", "ant"])
    demo_help = build_parser()._subparsers._group_actions[0].choices["demo"].format_help()
    assert "10 min" not in demo_help and "about 3 min" not in demo_help and "of CPU time" in demo_help
    assert parser.parse_args(["report", "r.nc"]).out_dir is None  # writes nothing unless -o is given


def test_report_without_out_dir_writes_nothing(tmp_path, capsys):
    from deconf.il.paper.sweep import sweep_cells  # noqa: F401 - the report needs the il package

    res = _tiny_results()
    res.to_netcdf(tmp_path / "results.nc", engine="h5netcdf")
    rc, out, err = cli(["report", tmp_path / "results.nc"], capsys)
    assert rc == 0, err
    assert "pass -o" in out and sorted(p.name for p in tmp_path.iterdir()) == ["results.nc"]
    rc, out, err = cli(["report", tmp_path / "results.nc", "-o", tmp_path / "rep"], capsys)
    assert rc == 0, err
    assert (tmp_path / "rep" / "RESULTS.md").is_file()


def _tiny_results() -> xr.Dataset:
    configs = ["expert", "drop2-ppca1-mask"]
    return xr.Dataset(
        {
            "returns": (("config", "seed", "episode"), np.arange(8.0).reshape(2, 2, 2)),
            "curve": (("config", "seed", "iteration"), np.ones((2, 2, 3))),
            **{v: (("config", "seed"), np.full((2, 2), 0.5)) for v in ("pvalue", "calibration", "r2_z", "r2_x")},
            "mask": (("config", "seed"), np.array([["", ""], ["101", "101"]], dtype=object)),
            "inputs": (("config", "seed"), np.array([["", ""], ["a,b,c", "a,b,c"]], dtype=object)),
            "label": ("config", np.array(["expert", "mask + PPCA"], dtype=object)),
            "tables": ("config", np.array(["1", "1"], dtype=object)),
            "mask_learning": ("config", np.array([0, 1])),
        },
        coords={"config": configs},
        attrs={"tables": "1"},
    )


# ---------------------------------------------------------------------------------------------- property
def _matrices():
    shapes = st.tuples(st.integers(2, 12), st.integers(2, 6))
    elements = st.one_of(
        st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
        st.floats(allow_nan=False, allow_infinity=False, width=64),  # the whole range, 1e-308 to 1e308
        st.sampled_from([0.0, 1.0, -1.0]),  # ties and constant columns
    )
    return shapes.flatmap(lambda s: hnp.arrays(np.float64, s, elements=elements))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_matrices(), st.integers(1, 5), st.booleans())
def test_random_finite_matrices_fit_or_raise_value_error_ppca(m, k, standardize):
    k = min(k, m.shape[1] - 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # degenerate shapes warn; that is allowed
        try:
            sub = deconf.substitute(m, "ppca", latent_dim=k, standardize=standardize,
                                    check=m.shape[0] >= 4, check_kwargs={"num_samples": 5, "num_eval": 3})
        except ValueError:
            return
    assert np.isfinite(sub.z_values).all()
    assert np.isfinite(sub.transform(m)).all()
    if sub.check is not None:
        assert np.isfinite(sub.check.pvalue) and np.isfinite(sub.check.calibration)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_matrices(), st.booleans())
def test_random_finite_matrices_fit_or_raise_value_error_vae(m, standardize):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        try:
            sub = deconf.substitute(m, VAE(1, hidden=(4,), max_steps=3), standardize=standardize, check=False)
        except ValueError:
            return
    assert np.isfinite(sub.z_values).all()
