"""The ``deconf`` command line: ``deconf fit | check | compare`` (``deconf <command> --help`` for each).

Adding a command is one function decorated with :func:`command`, which names it and lists its arguments
(reuse the shared ones below, e.g. ``DATA``, ``SEED``, ``OUT_DIR``). The function gets the parsed
``argparse.Namespace`` and returns the exit code. Errors a user can fix (a missing or non-numeric file, NaN,
a bad option) raise :class:`CLIError`, ``ValueError`` or ``TypeError`` and end as one line on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["main", "build_parser", "command", "load_matrix", "CLIError"]


class CLIError(Exception):
    """An error shown to the user as a single line."""


# ---------------------------------------------------------------------------------------------- registry
Arg = tuple[tuple[str, ...], dict[str, Any]]


def arg(*flags: str, **kwargs: Any) -> Arg:
    """An argument for :func:`command`: the same signature as ``ArgumentParser.add_argument``."""
    return flags, kwargs


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    arguments: tuple[Arg, ...]
    run: Callable[[argparse.Namespace], int]


#: name -> command, in registration order (the order of ``deconf --help``)
COMMANDS: dict[str, Command] = {}


def command(name: str, help: str, *arguments: Arg) -> Callable[[Callable[[argparse.Namespace], int]], Callable]:
    """Register ``run(args) -> exit code`` as the subcommand ``name`` with the given arguments."""

    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[name] = Command(name, help, tuple(arguments), run)
        return run

    return register


def _int_list(text: str) -> list[int]:
    """"1,2,3" or "1-4" (inclusive) -> list of ints."""
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                lo, hi = part.split("-", 1)
                out.extend(range(int(lo), int(hi) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 1,2,3 or 1-4; got {text!r}") from None
    return out


def _name_list(text: str) -> list[str]:
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected model names like ppca,vae")
    return names


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1); got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1); got {text!r}")
    return v


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}")
    return v


# shared arguments
DATA = arg("data", type=Path, help="data matrix (rows = samples): .npy, .csv or netCDF (.nc)")
VAR = arg("--var", default=None, help="netCDF variable holding the matrix (needed if the file has several)")
MODEL = arg("--model", "-m", default="ppca", type=str.lower, help="factor model: ppca, vae, pf, def (default: ppca)")
LATENT_DIM = arg("--latent-dim", "-k", type=_positive, default=1, help="latent dimension k (default: 1)")
SEED = arg("--seed", type=int, default=0, help="random seed (default: 0)")
OUT_DIR = arg("--out-dir", "-o", type=Path, default=Path("deconf-out"), help="output folder (default: deconf-out)")
NO_FIGURES = arg("--no-figures", action="store_true", help="do not write PNG figures")
HELDOUT_FRAC = arg("--heldout-frac", type=_fraction, default=0.2, help="fraction of entries held out (default: 0.2)")
NUM_SAMPLES = arg("--num-samples", type=_positive, default=200, help="posterior predictive replicates (default: 200)")


# ---------------------------------------------------------------------------------------------- data files
def load_matrix(path: str | Path, var: str | None = None) -> np.ndarray:
    """Read a numeric matrix (n, p) from .npy, .csv (an optional header line) or netCDF; float64.

    Raises
    ------
    CLIError
        Missing or unreadable file, unknown format, non-numeric values, wrong shape, NaN or inf.
    """
    from deconf.models.validation import as_data

    path = Path(path)
    if not path.is_file():
        raise CLIError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            x = np.load(path, allow_pickle=False)
        elif suffix in (".csv", ".txt"):
            x = _read_csv(path)
        elif suffix in (".nc", ".nc4", ".netcdf", ".h5", ".cdf"):
            x = _read_netcdf(path, var)
        else:
            raise CLIError(f"{path}: unknown format {suffix or '(no extension)'}; use .npy, .csv or .nc")
    except CLIError:
        raise
    except Exception as e:  # noqa: BLE001 - any reader failure is the file's fault, reported in one line
        raise CLIError(f"{path}: cannot read it as {suffix[1:]}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    try:
        return as_data(x, path.name).double().numpy()
    except (TypeError, ValueError) as e:
        raise CLIError(str(e)) from None


def _read_csv(path: Path) -> np.ndarray:
    for skip in (0, 1):  # a header line is skipped when the first line is not numeric
        try:
            return np.loadtxt(path, delimiter=",", skiprows=skip, ndmin=2, dtype=np.float64)
        except ValueError as e:
            error = e
    raise CLIError(f"{path}: not a numeric CSV ({str(error).splitlines()[0]})")


def _read_netcdf(path: Path, var: str | None) -> np.ndarray:
    import xarray as xr

    with xr.open_dataset(path) as ds:
        names = list(ds.data_vars)
        if var is None:
            two_d = [v for v in names if ds[v].ndim == 2]
            if len(two_d) != 1:
                raise CLIError(f"{path}: pass --var, one of {names}" if names else f"{path}: holds no variables")
            var = two_d[0]
        if var not in ds:
            raise CLIError(f"{path}: no variable {var!r}; it has {names}")
        return ds[var].values


# ---------------------------------------------------------------------------------------------- output
def _table(rows: list[dict[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """A plain aligned text table: columns are (key, header); the first column left-aligned, the rest right."""
    cells = [[h for _, h in columns]] + [[_fmt(r[k]) for k, _ in columns] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return f"{v:.4g}" if abs(v) < 1e-3 and v != 0 else f"{v:.4f}"
    return str(v)


def _savefig(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _figures_backend() -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only; never open windows


# ---------------------------------------------------------------------------------------------- commands
@command(
    "fit",
    "fit a factor model and save the substitute confounder z = E[Z | x]",
    DATA, VAR, MODEL, LATENT_DIM, SEED, OUT_DIR,
    arg("--no-check", action="store_true", help="skip the held-out predictive check"),
    HELDOUT_FRAC, NUM_SAMPLES,
)
def _fit(args: argparse.Namespace) -> int:
    import deconf

    x = load_matrix(args.data, args.var)
    sub = deconf.substitute(
        x, model=args.model, latent_dim=args.latent_dim, seed=args.seed, check=not args.no_check,
        check_kwargs={"heldout_frac": args.heldout_frac, "num_samples": args.num_samples, "progress": True},
    )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    path = sub.save(args.out_dir / "substitution.safetensors")
    np.save(args.out_dir / "z.npy", sub.z_values)
    print(f"fitted {args.model} with k={args.latent_dim} on {x.shape[0]} rows x {x.shape[1]} features")
    if sub.check is not None:
        print(_check_table(sub.check.summary()))
    print(f"wrote {path} and {args.out_dir / 'z.npy'} (z: {sub.z_values.shape[0]} x {sub.z_values.shape[1]})")
    return 0


def _check_table(s: dict[str, Any]) -> str:
    rows = [
        {"what": "overall p-value (Wang & Blei)", "value": s["pvalue"]},
        {"what": "calibration: KS distance of row p-values", "value": s["calibration"]},
        {"what": "calibration: KS p-value", "value": s["calibration_pvalue"]},
        {"what": "held-out log-lik per entry", "value": f"{s['heldout_loglik']:.4f} ± {s['heldout_loglik_se']:.4f}"},
        {"what": "rows checked / held-out entries", "value": f"{s['num_rows']} / {s['num_heldout']}"},
        {"what": "fit time (s)", "value": s["fit_seconds"]},
    ]
    return _table(rows, [("what", f"{s['model']} k={s['latent_dim']}"), ("value", "")])


@command(
    "check",
    "held-out posterior predictive check of one model (p-values, calibration, held-out log-likelihood)",
    DATA, VAR, MODEL, LATENT_DIM, HELDOUT_FRAC, NUM_SAMPLES, SEED, OUT_DIR, NO_FIGURES,
)
def _check(args: argparse.Namespace) -> int:
    from deconf.checks import plot_heldout_ppc, plot_row_pvalues, predictive_check

    x = load_matrix(args.data, args.var)
    res = predictive_check(
        args.model, x, heldout_frac=args.heldout_frac, num_samples=args.num_samples, seed=args.seed,
        latent_dim=args.latent_dim, progress=True,
    )
    print(_check_table(res.summary()))
    verdict = "rejected" if res.calibration_pvalue < 0.05 else "not rejected"
    print(f"calibration of the per-row p-values is {verdict} at 0.05")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    idata = res.to_inference_data()
    written = [args.out_dir / "check.nc"]
    idata.to_netcdf(str(written[0]))
    if not args.no_figures:
        _figures_backend()
        written.append(_savefig(plot_row_pvalues(res, idata=idata).figure, args.out_dir / "check_row_pvalues.png"))
        axes = plot_heldout_ppc(res, idata=idata, seed=args.seed)
        written.append(_savefig(axes.ravel()[0].figure, args.out_dir / "check_heldout_ppc.png"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


@command(
    "compare",
    "compare models and latent dimensions with the held-out check and choose one",
    DATA, VAR,
    arg("--models", type=_name_list, default=["ppca"], help="comma-separated models (default: ppca)"),
    arg("--latent-dims", "-k", type=_int_list, default=[1, 2, 3], help="latent dimensions, e.g. 1,2,3 or 1-5 (default: 1-3)"),
    HELDOUT_FRAC, NUM_SAMPLES,
    arg("--alpha", type=_fraction, default=0.05, help="level at which calibration is rejected (default: 0.05)"),
    SEED, OUT_DIR, NO_FIGURES,
)
def _compare(args: argparse.Namespace) -> int:
    from deconf.checks import compare, plot_compare

    x = load_matrix(args.data, args.var)
    ds = compare(
        x, models=args.models, latent_dims=args.latent_dims, seed=args.seed, heldout_frac=args.heldout_frac,
        num_samples=args.num_samples, alpha=args.alpha, progress=True,
    )
    rows = []
    for name in ds["model"].values:
        for k in ds["latent_dim"].values:
            c = ds.sel(model=name, latent_dim=k)
            rows.append({
                "model": str(name), "k": int(k), "pvalue": float(c["pvalue"]), "ks": float(c["calibration"]),
                "ks_p": float(c["calibration_pvalue"]),
                "ll": f"{float(c['heldout_loglik']):.4f} ± {float(c['heldout_loglik_se']):.4f}",
                "time": float(c["fit_seconds"]), "chosen": "*" if int(c["chosen"]) else "",
            })
    print(_table(rows, [("model", "model"), ("k", "k"), ("pvalue", "p-value"), ("ks", "KS"), ("ks_p", "KS p"),
                        ("ll", "held-out ll/entry"), ("time", "fit s"), ("chosen", "chosen")]))
    print(f"chosen: {ds.attrs['chosen_model']} with k={ds.attrs['chosen_latent_dim']} ({ds.attrs['selection_note']})")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    written = [args.out_dir / "compare.nc"]
    ds.to_netcdf(written[0])
    if not args.no_figures:
        _figures_backend()
        written.append(_savefig(plot_compare(ds)[0].figure, args.out_dir / "compare.png"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


# ---------------------------------------------------------------------------------------------- imitation learning
def _tables(text: str) -> list[str]:
    tables = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in tables if t not in ("1", "2", "3")]
    if bad or not tables:
        raise argparse.ArgumentTypeError(f"tables are 1, 2 and 3 (e.g. 1,2,3); got {text!r}")
    return tables


@command(
    "demo",
    "the main job: Hopper-v5 expert demonstrations, PPCA deconfounder and its check, BC, mask intervention",
    arg("--profile", choices=["demo", "smoke"], default="demo", help="demo (~10 min on 2 cores) or smoke (seconds)"),
    SEED,
    arg("--out-dir", "-o", type=Path, default=Path("demo-output"), help="where the table and PNG go (default: demo-output)"),
)
def _demo(args: argparse.Namespace) -> int:
    import torch

    from deconf.il.demo import run_demo

    torch.set_num_threads(1)  # the networks are small: one thread is as fast, and immune to a busy second core
    run_demo(args.profile, seed=args.seed, out_dir=args.out_dir)
    return 0


@command(
    "experiment",
    "reproduce the paper's Tables 1-3 and Figure 3 (resumable; cells run in parallel processes or on Ray)",
    arg("--tables", type=_tables, default=["1", "2", "3"], help="comma-separated tables (default: 1,2,3)"),
    arg("--seeds", type=int, default=5, help="training seeds per cell (default: 5)"),
    arg("--profile", choices=["smoke", "demo", "paper"], default="paper", help="budget (default: paper)"),
    arg("--out", type=Path, default=Path("results"), help="output folder (default: results)"),
    arg("--workers", type=int, default=None, help="local worker processes (default: CPU cores)"),
    arg("--executor", choices=["local", "ray"], default="local", help="local processes or a Ray cluster"),
    arg("--address", default=None, help="Ray cluster address (with --executor ray; default: a local instance)"),
    arg("--only", default=None, help="run only configurations whose key contains this text (e.g. drop2-ppca)"),
    arg("--no-report", action="store_true", help="skip writing RESULTS.md and figures"),
)
def _experiment(args: argparse.Namespace) -> int:
    from deconf.il.report import write_report
    from deconf.il.sweep import run_sweep

    if args.seeds < 1:
        raise CLIError("--seeds must be at least 1")
    path = run_sweep(args.tables, seeds=args.seeds, profile=args.profile, out=args.out, workers=args.workers,
                     executor=args.executor, address=args.address, only=args.only)
    if not args.no_report:
        rep = write_report(path)
        print(rep["markdown"])
        print("wrote " + ", ".join(rep["files"]))
    return 0


@command(
    "report",
    "render RESULTS.md and figures from a results.nc file written by `deconf experiment`",
    arg("results", type=Path, help="the results.nc file"),
    arg("--out-dir", "-o", type=Path, default=None, help="output folder (default: next to the results file)"),
)
def _report(args: argparse.Namespace) -> int:
    from deconf.il.report import write_report

    if not args.results.is_file():
        raise CLIError(f"{args.results}: no such file")
    rep = write_report(args.results, args.out_dir)
    print(rep["markdown"])
    print("wrote " + ", ".join(rep["files"]))
    return 0


@command(
    "train-expert",
    "train the SAC expert on Hopper-v5 with stable-baselines3 and export its actor (resumes from checkpoints)",
    arg("--steps", type=int, default=150_000, help="environment steps (default: 150000)"),
    SEED,
    arg("--out", type=Path, default=None, help="actor weights file (default: the bundled expert's path)"),
    arg("--checkpoint-dir", type=Path, default=Path("sac-checkpoints"), help="checkpoints, for resuming (default: sac-checkpoints)"),
)
def _train_expert(args: argparse.Namespace) -> int:
    from deconf.il.evaluate import evaluate
    from deconf.il.envs import make_env
    from deconf.il.expert import EXPERT_PATH, train_expert

    out = args.out or EXPERT_PATH
    actor = train_expert(out, total_timesteps=args.steps, seed=args.seed, checkpoint_dir=args.checkpoint_dir)
    res = evaluate(actor, make_env, 20, seed=1_000)
    print(f"wrote {out}; deterministic return over 20 episodes: {res}")
    return 0


# ---------------------------------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered command."""
    from deconf import __version__

    parser = argparse.ArgumentParser(
        prog="deconf", description="Substitute confounders with probabilistic factor models (Wang & Blei 2019)."
    )
    parser.add_argument("--version", action="version", version=f"deconf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="command", required=True)
    for c in COMMANDS.values():
        p = sub.add_parser(c.name, help=c.help, description=c.help[0].upper() + c.help[1:] + ".")
        for flags, kwargs in c.arguments:
            p.add_argument(*flags, **kwargs)
        p.set_defaults(run=c.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``deconf`` with ``argv`` (``sys.argv[1:]`` by default); returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except (CLIError, ValueError, TypeError, OSError) as e:
        message = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"deconf {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("deconf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
