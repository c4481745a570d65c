"""The ``deconf`` command line: ``deconf fit | check | compare`` (``deconf <command> --help`` for each).

Adding a command is one function decorated with :func:`command`, which names it and lists its arguments
(reuse the shared ones below, e.g. ``DATA``, ``SEED``, ``OUT_DIR``). The function gets the parsed
``argparse.Namespace`` and returns the exit code. Errors a user can fix (a missing or non-numeric file, NaN,
a bad option) raise :class:`CLIError`, ``ValueError`` or ``TypeError`` and end as one line on stderr and exit
code 2, never a traceback (``DECONF_DEBUG=1`` prints it too, for a bug report); output folders are checked before any fitting, and a folder a failed command created
is removed again (``fit``, ``check`` and ``compare`` write into a hidden folder beside ``-o`` and rename it into
place, so even a killed command leaves no half-written ``-o``). Heavy modules (numpy, torch) load inside the
commands, so Ctrl-C at any time prints one line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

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


def _seed_list(text: str) -> list[int]:
    """``"0,3-9"`` -> [0, 3, 4, ..., 9] (order kept)."""
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected seeds like 0,3-9; got {text!r}") from None
        if lo < 0 or hi < lo:
            raise argparse.ArgumentTypeError(f"expected seeds like 0,3-9 (ranges low-high, no negatives); got {text!r}")
        out += range(lo, hi + 1)
    return out


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer; got {text!r}") from None
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer; got {text!r}")
    return v


def _model_arg(text: str) -> tuple[str | None, str, Any]:
    """"key=value" or "model.key=value" -> (model or None, key, value); the value is JSON if it parses, else text."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected key=value (e.g. encode=quantile or pf.encode=quantile); got {text!r}")
    model, _, name = key.rpartition(".")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return (model.lower() or None), name, value


def _model_kwargs(name: str, items: Sequence[tuple[str | None, str, Any]], *, all_models: bool = True) -> dict[str, Any]:
    """The ``--model-arg`` settings for model ``name`` (unprefixed ones apply to every model); checked against
    the model's hyperparameters, so a typo is one clear error before any fitting."""
    import inspect

    from deconf.models import MODELS

    if name not in MODELS:
        raise CLIError(f"--model must be one of {sorted(MODELS)}; got {name!r}")
    accepted = [q for q in inspect.signature(MODELS[name].__init__).parameters if q not in ("self", "latent_dim")]
    out: dict[str, Any] = {}
    for model, key, value in items:
        if model is not None and model != name:
            continue
        if key not in accepted:
            if model is None and not all_models:
                continue
            raise CLIError(f"--model-arg {key}: {name} has no such option; its options are {', '.join(accepted)}")
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


class _RegistryHelp(str):
    """A help text naming the registered models (:data:`deconf.models.MODELS`), filled in only when help is
    shown, since the registry imports torch: ``{models}`` becomes every name, ``{sequence}`` the sequence models,
    ``{static}`` the others. argparse expands a help text with ``text % params``, which this overrides."""

    def __mod__(self, params: Any) -> str:
        from deconf.models import MODELS

        names = ", ".join(MODELS)
        sequence = ", ".join(n for n, c in MODELS.items() if c.sequential)
        static = ", ".join(n for n, c in MODELS.items() if not c.sequential)
        return str.__mod__(str.format(self, models=names, sequence=sequence, static=static), params)


# shared arguments
DATA = arg("data", type=Path, help="data matrix (rows = samples): .npy, .csv or netCDF (.nc)")
VAR = arg("--var", default=None, help="netCDF variable holding the matrix (needed if the file has several)")
MODEL = arg("--model", "-m", default="ppca", type=str.lower,
            help=_RegistryHelp("factor model: {models} (default: ppca; sequence models: {sequence})"))
LATENT_DIM = arg("--latent-dim", "-k", type=_positive, default=1, help="latent dimension k (default: 1)")
SEED = arg("--seed", type=_seed, default=0, help="random seed, a non-negative integer (default: 0)")
OUT_DIR = arg("--out-dir", "-o", type=Path, default=Path("deconf-out"), help="output folder (default: deconf-out)")
NO_FIGURES = arg("--no-figures", action="store_true", help="do not write PNG figures")
HELDOUT_FRAC = arg("--heldout-frac", type=_fraction, default=0.2, help="fraction of entries held out (default: 0.2)")
NUM_SAMPLES = arg("--num-samples", type=_positive, default=200, help="posterior predictive replicates (default: 200)")
MODEL_ARG = arg("--model-arg", "-a", type=_model_arg, action="append", default=[], metavar="KEY=VALUE",
                help="a model hyperparameter, repeatable: e.g. -a encode=quantile (pf), -a likelihood=normal (def), "
                     "-a hidden=[64,64]; prefix the model in compare: -a pf.encode=quantile")
EPISODE_STARTS = arg(
    "--episode-starts", type=Path, default=None, metavar="FILE",
    help=_RegistryHelp("episode boundaries for the sequence models ({sequence}): a .npy, .csv or .txt file with "
                       "one 0 or 1 per data row, 1 on each episode's first row (so the first row is 1; every "
                       "episode has at least 2 rows). Default: the whole file is one episode"))
EPISODE_COLUMN = arg(
    "--episode-column", default=None, metavar="NAME",
    help="episode boundaries for the sequence models from the CSV data's column NAME, an episode id (a number or "
         "a name): a new episode starts where it changes, so each episode's rows must be together, in time "
         "order. The column is left out of the data")
STANDARDIZE = arg("--standardize", action="store_true",
                  help="scale every column to mean 0 and sd 1 before fitting (for columns on unequal scales)")


# ---------------------------------------------------------------------------------------------- data files
def load_matrix(path: str | Path, var: str | None = None, *, without: str | None = None) -> np.ndarray:
    """Read a numeric matrix (n, p) from .npy, .csv (an optional header line) or netCDF; float64.

    The file is read by :func:`deconf.io.read_matrix` (``without``: a CSV column to leave out) and validated as
    fit data (2-d, numeric, finite: rows with NaN must be dropped or imputed first).

    Raises
    ------
    CLIError
        Missing or unreadable file, unknown format, non-numeric values, wrong shape, NaN or inf.
    """
    from deconf import io
    from deconf.models.validation import as_data

    try:
        x = io.read_matrix(path, var, without=without)
    except io.MatrixFileError as e:
        raise CLIError(str(e)) from None
    try:
        return as_data(x, Path(path).name, mask_hint=False).double().numpy()
    except (TypeError, ValueError) as e:
        raise CLIError(str(e)) from None


# ---------------------------------------------------------------------------------------------- output
def _table(rows: list[dict[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """A plain aligned text table: columns are (key, header); the first column left-aligned, the rest right."""
    cells = [[h for _, h in columns]] + [[_fmt(r[k]) for k, _ in columns] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    import numpy as np

    if isinstance(v, (float, np.floating)):
        return f"{v:.4g}" if abs(v) < 1e-3 and v != 0 else f"{v:.4f}"
    return str(v)


def _figure() -> Any:
    """A figure outside pyplot, for a file: no backend is selected and no window can open."""
    from matplotlib.figure import Figure

    return Figure()


def _savefig(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    return path


def _out_dir(args: argparse.Namespace, attr: str = "out_dir", flag: str = "--out-dir") -> Path:
    """Check that the output folder can be written, before any work: create it (remembering what was created,
    so :func:`main` removes it again if the command fails) and write a probe file."""
    import tempfile

    path = Path(getattr(args, attr))
    if path.exists() and not path.is_dir():
        raise CLIError(f"{flag} {path} is an existing file, not a folder; give a folder")
    missing = [q for q in [path, *path.parents] if not q.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        _remove_created(missing)
        raise CLIError(f"{flag} {path} cannot be written: {e.strerror or e}") from None
    args._created_dirs = getattr(args, "_created_dirs", []) + missing
    return path


def _remove_created(dirs: Sequence[Path]) -> None:
    """Remove folders this command created, deepest first, if they are still empty."""
    for d in dirs:
        try:
            d.rmdir()
        except OSError:
            pass


def _load_x(args: argparse.Namespace, *, standardize: bool = True) -> Any:
    """The data matrix of ``args.data`` (standardized with ``--standardize``), checked for fitting: constant,
    overflowing or underflowing data is one error naming the file."""
    import warnings

    import torch

    from deconf.models.validation import check_fit_data

    column = getattr(args, "episode_column", None)
    if column is not None:  # a non-CSV file or a missing column: an error naming the option, not just the file
        from deconf import io

        try:
            io.read_column(args.data, column)
        except io.MatrixFileError as e:
            raise CLIError(f"--episode-column {column}: {e}") from None
    x = load_matrix(args.data, args.var, without=column)
    fit_x = x
    if getattr(args, "standardize", False):
        from deconf._substitute import Standardization

        fit_x = Standardization.fit(x).apply(x, args.data.name)
    with warnings.catch_warnings():  # the fit itself warns about degenerate shapes
        warnings.simplefilter("ignore")
        check_fit_data(torch.from_numpy(fit_x), args.data.name)
    return fit_x if standardize else x


def _episode_starts(args: argparse.Namespace, n: int, models: Sequence[str]) -> np.ndarray | None:
    """The episode starts (n,) bool of ``--episode-starts`` or ``--episode-column``, validated; None without
    either. Either is an error unless one of ``models`` is a sequence model (static ones ignore episodes)."""
    import numpy as np

    from deconf import io
    from deconf.models import MODELS
    from deconf.models.sequence import as_starts

    path, column = getattr(args, "episode_starts", None), getattr(args, "episode_column", None)
    if path is None and column is None:
        return None
    if path is not None and column is not None:
        raise CLIError("give --episode-starts or --episode-column, not both")
    flag = f"--episode-starts {path}" if path is not None else f"--episode-column {column}"
    sequence = [m for m, c in MODELS.items() if c.sequential]
    if not any(m in sequence for m in models):
        raise CLIError(f"{flag}: episodes are for the sequence models ({', '.join(sequence)}); "
                       f"{', '.join(models)} treat the rows as independent")
    if path is not None:
        try:
            flags = np.asarray(io.read_matrix(path))
        except io.MatrixFileError as e:
            raise CLIError(f"--episode-starts: {e}") from None
        if flags.ndim == 2 and 1 in flags.shape:  # a column (n, 1), or a row
            flags = flags.reshape(-1)
        if flags.ndim != 1 or flags.dtype.kind not in "biuf":
            raise CLIError(f"{flag}: needs one column of 0 and 1, one per data row; got shape {flags.shape}")
        if flags.shape[0] != n:
            raise CLIError(f"{flag} has {flags.shape[0]} rows, but {args.data.name} has {n}: give one 0 or 1 per "
                           "data row")
        bad = np.flatnonzero(~np.isin(flags, (0, 1)))
        if bad.size:
            raise CLIError(f"{flag}: row {bad[0]} holds {flags[bad[0]]:g}; it may hold only 0 and 1 (1 on each "
                           "episode's first row)")
        starts = flags.astype(bool)
        if not starts[0]:
            raise CLIError(f"{flag}: row 0 is 0, but the first row always starts an episode: make it 1")
    else:
        ids = [str(v) for v in io.read_column(args.data, column)]  # readable: _load_x read it first
        starts = np.r_[True, [a != b for a, b in zip(ids[1:], ids[:-1])]]
        firsts = np.flatnonzero(starts)
        seen: dict[str, int] = {}
        for row in firsts:
            if ids[row] in seen:
                raise CLIError(f"{flag}: episode {ids[row]!r} starts again at row {row}, after other episodes "
                               f"(it began at row {seen[ids[row]]}); put each episode's rows together, in time order")
            seen[ids[row]] = int(row)
    try:
        return as_starts(starts, n, name=flag)
    except (TypeError, ValueError) as e:
        raise CLIError(str(e)) from None


def _episodes_text(sequential: bool, starts: Any) -> str:
    """How many episodes the sequence models were given (empty when no model is one)."""
    if not sequential:
        return ""
    if starts is None:
        return " (one episode; --episode-starts or --episode-column give several)"
    count = int(starts.sum())
    return f" ({count} episode{'s' if count != 1 else ''})"


@contextlib.contextmanager
def _staged_out_dir(args: argparse.Namespace) -> Iterator[Path]:
    """``with _staged_out_dir(args) as tmp``: the command writes into ``tmp``, a new hidden folder beside
    ``--out-dir`` (``.NAME.*.partial``), which becomes ``--out-dir`` only when the block ends without an error:
    renamed into place (atomic) if ``--out-dir`` does not exist, else its files moved in one by one (each atomic).
    On an error or Ctrl-C the folder is removed; a SIGKILL can leave only the hidden one, never a partial
    ``--out-dir``. Checked on entering, before any work: the folder is created at once (in the deepest existing
    parent, so missing parents are made only at the end), and an existing ``--out-dir`` is probed for writing."""
    import shutil
    import tempfile

    from deconf import io

    final = Path(args.out_dir)
    if final.exists() and not final.is_dir():
        raise CLIError(f"--out-dir {final} is an existing file, not a folder; give a folder")
    base = next(q for q in [final.absolute().parent, *final.absolute().parents] if q.exists())
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=base))
    except OSError as e:
        raise CLIError(f"--out-dir {final} cannot be written: {e.strerror or e}") from None
    try:
        if final.is_dir():
            with tempfile.TemporaryFile(dir=final):
                pass
    except OSError as e:
        tmp.rmdir()
        raise CLIError(f"--out-dir {final} cannot be written: {e.strerror or e}") from None
    try:
        yield tmp
        os.chmod(tmp, io.creation_mode(folder=True))  # mkdtemp makes it 0700; a folder gets what mkdir gives
        if final.is_dir():
            for f in tmp.iterdir():
                os.replace(f, final / f.name)
            tmp.rmdir()
        else:
            final.parent.mkdir(parents=True, exist_ok=True)
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _standardize_helps(model: Any) -> bool:
    """Whether ``--standardize`` can change ``model``'s fit: not for one that bins each column at its quantiles
    (``encode="quantile"``: binning ignores scale) nor for one of counts (scaled counts are no counts)."""
    if getattr(model, "encode", None) == "quantile":
        return False
    return not model.__sklearn_tags__().input_tags.positive_only


def _scale_note(x: Any) -> str:
    """A hint when the columns' scales differ by more than 10x (a likely cause of a rejected check)."""
    import numpy as np

    sd = np.asarray(x).std(0)
    sd = sd[sd > 0]
    if sd.size < 2 or sd.max() <= 10 * sd.min():
        return ""
    return (f"; the columns' standard deviations range from {sd.min():.3g} to {sd.max():.3g}, a likely cause: "
            "try --standardize")


def _verdict(summary: Any, x: Any, standardized: bool, model: Any) -> str:
    """The check's verdict; ``try --standardize`` is added where it can help (:func:`_standardize_helps`)."""
    rejected = summary.calibration_pvalue < 0.05
    text = f"calibration of the per-row p-values is {'rejected' if rejected else 'not rejected'} at 0.05"
    return text + (_scale_note(x) if rejected and not standardized and _standardize_helps(model) else "")


# ---------------------------------------------------------------------------------------------- commands
@command(
    "fit",
    "fit a factor model and save the substitute confounder z = E[Z | x]",
    DATA, VAR, MODEL, LATENT_DIM, MODEL_ARG, STANDARDIZE, EPISODE_STARTS, EPISODE_COLUMN, SEED, OUT_DIR,
    arg("--no-check", action="store_true", help="skip the held-out predictive check"),
    HELDOUT_FRAC, NUM_SAMPLES,
)
def _fit(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    import deconf

    with _staged_out_dir(args) as out:
        kwargs = _model_kwargs(args.model, args.model_arg)
        x = _load_x(args, standardize=False)
        starts = _episode_starts(args, x.shape[0], [args.model])
        start = time.perf_counter()
        sub = deconf.substitute(
            x, model=args.model, latent_dim=args.latent_dim, seed=args.seed, check=False, standardize=args.standardize,
            episode_starts=starts, **kwargs,
        )
        fit_seconds = time.perf_counter() - start
        if not args.no_check:
            from deconf.checks import predictive_check

            sub.check_result = predictive_check(
                sub.model, x if sub.standardization is None else sub.standardization.apply(x), seed=args.seed,
                heldout_frac=args.heldout_frac, num_samples=args.num_samples, progress=True,
                episode_starts=sub.episode_starts,
            )
            sub.check = sub.check_result.summary()
        scaled = " (standardized columns)" if args.standardize else ""
        print(f"fitted {args.model} with k={args.latent_dim} on {x.shape[0]} rows x {x.shape[1]} features{scaled}"
              f"{_episodes_text(sub.sequential, starts)} in {fit_seconds:.2f} s")
        if sub.check is not None:
            print(_check_table(sub.check))
            print(_verdict(sub.check, x, args.standardize, sub.model))
        sub.save(out / "substitution.safetensors")
        np.save(out / "z.npy", sub.z_values)
    print(f"wrote {args.out_dir / 'substitution.safetensors'} and {args.out_dir / 'z.npy'} "
          f"(z: {sub.z_values.shape[0]} x {sub.z_values.shape[1]})")
    return 0


def _check_table(s: Any) -> str:
    rows = [
        {"what": "overall p-value (Wang & Blei)", "value": s.pvalue},
        {"what": "calibration: KS distance of row p-values", "value": s.calibration},
        {"what": "calibration: KS p-value", "value": s.calibration_pvalue},
        {"what": "held-out log-lik per entry", "value": f"{s.heldout_loglik:.4f} ± {s.heldout_loglik_se:.4f}"},
        {"what": "rows checked / held-out entries", "value": f"{s.num_rows} / {s.num_heldout}"},
        {"what": "check's refit on observed entries (s)", "value": s.fit_seconds},
    ]
    return _table(rows, [("what", f"{s.model} k={s.latent_dim}"), ("value", "")])


def _compact_check(res: Any) -> Any:
    """The check's summary (attributes) and per-row values, without the posterior draws: kilobytes, not 100 MB."""
    import xarray as xr

    return xr.Dataset(
        {
            "row_pvalue": ("checked_row", res.row_pvalues, {"description": "per-row p-value P(T(x_rep) < T(x))"}),
            "row_loglik": ("checked_row", res.row_loglik, {"description": "log predictive density of the row's held-out entries"}),
            "observed_stat": ("checked_row", res.observed_stat, {"description": "T_i(x) on the held-out entries"}),
            "heldout_count": ("checked_row", res.mask[res.rows].sum(1), {"description": "held-out entries of the row"}),
        },
        coords={"checked_row": res.rows},
        attrs=res.summary().to_dict(),
    )


@command(
    "check",
    "held-out posterior predictive check of one model (p-values, calibration, held-out log-likelihood)",
    DATA, VAR, MODEL, LATENT_DIM, MODEL_ARG, STANDARDIZE, EPISODE_STARTS, EPISODE_COLUMN, HELDOUT_FRAC, NUM_SAMPLES,
    SEED, OUT_DIR, NO_FIGURES,
    arg("--full", action="store_true",
        help="write the full ArviZ InferenceData (every posterior and replicate draw; ~130 MB for 3000 x 60) "
             "instead of the compact check.nc (summary and per-row p-values)"),
)
def _check(args: argparse.Namespace) -> int:
    from deconf.checks import plot_heldout_ppc, plot_row_pvalues, predictive_check
    from deconf.models import make

    with _staged_out_dir(args) as out:
        k = 1 if args.latent_dim is None else args.latent_dim
        model = make(args.model, latent_dim=k, **_model_kwargs(args.model, args.model_arg))
        x = _load_x(args)
        starts = _episode_starts(args, x.shape[0], [args.model])
        res = predictive_check(
            model, x, heldout_frac=args.heldout_frac, num_samples=args.num_samples, seed=args.seed, progress=True,
            episode_starts=starts,
        )
        if model.sequential:
            print(f"{args.model} on {x.shape[0]} rows{_episodes_text(True, starts)}")
        print(_check_table(res.summary()))
        print(_verdict(res.summary(), x, args.standardize, model))
        written = [out / "check.nc"]
        idata = res.to_inference_data() if args.full or not args.no_figures else None
        if args.full:
            idata.to_netcdf(str(written[0]))
        else:
            _compact_check(res).to_netcdf(written[0])
        if not args.no_figures:
            written.append(_savefig(plot_row_pvalues(res, ax=_figure(), idata=idata).figure,
                                    out / "check_row_pvalues.png"))
            axes = plot_heldout_ppc(res, idata=idata, seed=args.seed, axes=_figure())
            written.append(_savefig(axes.ravel()[0].figure, out / "check_heldout_ppc.png"))
    print("wrote " + ", ".join(str(args.out_dir / p.name) for p in written))
    return 0


@command(
    "compare",
    "compare models and latent dimensions with the held-out check and choose one",
    DATA, VAR,
    arg("--models", type=_name_list, default=["ppca"],
        help=_RegistryHelp("comma-separated models, of {models} (default: ppca)")),
    arg("--latent-dims", "-k", type=_int_list, default=[1, 2, 3], help="latent dimensions, e.g. 1,2,3 or 1-5 (default: 1-3)"),
    MODEL_ARG, STANDARDIZE, HELDOUT_FRAC, NUM_SAMPLES,
    arg("--alpha", type=_fraction, default=0.05, help="level at which calibration is rejected (default: 0.05)"),
    EPISODE_STARTS, EPISODE_COLUMN, SEED, OUT_DIR, NO_FIGURES,
)
def _compare(args: argparse.Namespace) -> int:
    from deconf.checks import compare, plot_compare
    from deconf.models import MODELS, make

    with _staged_out_dir(args) as out:
        kwargs = {m: _model_kwargs(m, args.model_arg, all_models=len(args.models) == 1) for m in args.models}
        unused = [f"{m}.{k}" for m, k, _ in args.model_arg if m is not None and m not in args.models]
        unused += [k for m, k, _ in args.model_arg if m is None and not any(k in kw for kw in kwargs.values())]
        if unused:
            raise CLIError(f"--model-arg {unused[0]}: no model in --models {','.join(args.models)} takes it")
        x = _load_x(args)
        starts = _episode_starts(args, x.shape[0], args.models)
        ds = compare(
            x, models=args.models, latent_dims=args.latent_dims, seed=args.seed, heldout_frac=args.heldout_frac,
            num_samples=args.num_samples, alpha=args.alpha, progress=True, episode_starts=starts,
            model_kwargs={m: kw for m, kw in kwargs.items() if kw} or None,
        )
        several = len(set(ds["data"].values)) > 1  # then say which data each log-likelihood is of
        rows = []
        for name in ds["model"].values:
            for k in ds["latent_dim"].values:
                c = ds.sel(model=name, latent_dim=k)
                rows.append({
                    "model": str(name), "k": int(k), "pvalue": float(c["pvalue"]), "ks": float(c["calibration"]),
                    "ks_p": float(c["calibration_pvalue"]),
                    "ll": f"{float(c['heldout_loglik']):.4f} ± {float(c['heldout_loglik_se']):.4f}",
                    "data": str(c["data"].values), "time": float(c["fit_seconds"]),
                    "chosen": "*" if int(c["chosen"]) else "",
                })
        print(_table(rows, [("model", "model"), ("k", "k"), ("pvalue", "p-value"), ("ks", "KS"), ("ks_p", "KS p"),
                            ("ll", "held-out ll/entry"), *([("data", "of")] if several else []), ("time", "fit s"),
                            ("chosen", "chosen")]))
        note = ds.attrs["selection_note"]
        if "every fit" in note and not args.standardize and any(
                _standardize_helps(make(m, **kwargs[m])) for m in args.models):
            note += _scale_note(x)
        if any(MODELS[m].sequential for m in args.models):
            print(f"sequence models on {x.shape[0]} rows{_episodes_text(True, starts)}")
        print(f"chosen: {ds.attrs['chosen_model']} with k={ds.attrs['chosen_latent_dim']} ({note})")
        if ds.attrs["grid_note"]:
            k = int(ds.attrs["chosen_latent_dim"])
            print(f"note: k={k} is the largest of --latent-dims for {ds.attrs['chosen_model']}, so a larger k may "
                  f"fit better: extend the grid (e.g. -k {min(args.latent_dims)}-{2 * k}) and compare again")
        written = [out / "compare.nc"]
        ds.to_netcdf(written[0])
        if not args.no_figures:
            written.append(_savefig(plot_compare(ds, axes=_figure())[0].figure, out / "compare.png"))
    print("wrote " + ", ".join(str(args.out_dir / p.name) for p in written))
    return 0


# ---------------------------------------------------------------------------------------------- causal effects
def _draws(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 0 or an integer >= 2; got {text!r}") from None
    if v < 0 or v == 1:
        raise argparse.ArgumentTypeError(f"expected 0 or an integer >= 2; got {text!r}")
    return v


def _effects_data(args: argparse.Namespace) -> tuple[Any, Any, list[str]]:
    """(causes (n, m), outcome (n,), cause names) of ``DATA``: ``--outcome`` is a CSV header name or a 0-based
    column index, the other columns are the causes."""
    import numpy as np

    from deconf import io

    path, column = args.data, args.outcome
    names = None
    if path.suffix.lower() in io.MATRIX_SUFFIXES["csv"] and path.is_file():
        try:
            names = io._csv_layout(path)[0]
        except io.MatrixFileError as e:
            raise CLIError(str(e)) from None
    if names is not None and column in names:
        x = load_matrix(path, args.var, without=column)  # validated: numeric, finite
        try:
            y = np.asarray(io.read_column(path, column), dtype=np.float64)
        except ValueError:
            raise CLIError(f"--outcome {column}: the column is not numeric") from None
        return x, y, [c for c in names if c != column]
    full = load_matrix(path, args.var)
    try:
        j = int(column)
    except ValueError:
        known = f"; its columns are {', '.join(names)}" if names else " (a 0-based index: this file has no header)"
        raise CLIError(f"--outcome {column}: {path.name} has no such column{known}") from None
    p = full.shape[1]
    if not -p <= j < p:
        raise CLIError(f"--outcome {column}: {path.name} has {p} columns (indices 0 to {p - 1})")
    j %= p
    keep = [i for i in range(p) if i != j]
    cause_names = [names[i] for i in keep] if names else [f"column_{i}" for i in keep]
    return full[:, keep], full[:, j], cause_names


@command(
    "effects",
    "causal effects of the causes in DATA on its --outcome column: naive and deconfounded, with intervals",
    DATA, VAR,
    arg("--outcome", "-y", required=True, metavar="COLUMN",
        help="the outcome: a CSV header name or a 0-based column index; every other column is a cause"),
    arg("--model", "-m", default="ppca", type=str.lower,
        help=_RegistryHelp("static factor model of the causes: {static} (default: ppca; exact PPCA's Ẑ is affine "
                           "in the causes, so that design is refused as collinear, with the reason: for "
                           "deconfounded effects use a nonlinear model, e.g. -m vae)")),
    arg("--latent-dim", "-k", type=_positive, default=None,
        help="latent dimension k (default: chosen among 1-3 by compare's rule)"),
    arg("--outcome-model", choices=["linear", "logistic"], default="linear",
        help="linear (real outcome) or logistic (0/1 outcome) (default: linear)"),
    arg("--draws", type=_draws, default=50,
        help="posterior draws of Z for the intervals' Z part, 0 or >= 2 (default: 50)"),
    arg("--level", type=_fraction, default=0.95, help="coverage of the intervals (default: 0.95)"),
    MODEL_ARG, STANDARDIZE, SEED,
    arg("--out-dir", "-o", type=Path, default=None,
        help="write effects.nc and effects.png into this folder (default: print the table only)"),
    NO_FIGURES,
)
def _effects(args: argparse.Namespace) -> int:
    import warnings

    from deconf.effects import NearCollinearWarning, _SeparatedOutcomeError, estimate_effects

    staged = _staged_out_dir(args) if args.out_dir is not None else contextlib.nullcontext(None)
    with staged as out:
        kwargs = _model_kwargs(args.model, args.model_arg)
        causes, y, names = _effects_data(args)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", NearCollinearWarning)
                res = estimate_effects(causes, y, model=args.model, latent_dim=args.latent_dim,
                                       outcome_model=args.outcome_model, n_draws=args.draws, level=args.level,
                                       standardize=args.standardize, cause_names=names, model_kwargs=kwargs,
                                       seed=args.seed)
            for w in caught:  # one line each, not Python's two-line warning
                if issubclass(w.category, NearCollinearWarning):
                    print(f"deconf effects: warning: {w.message}", file=sys.stderr)
                else:
                    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        except _SeparatedOutcomeError as e:  # the advice in the command line's terms (it takes no estimator)
            raise CLIError(f"{e.reason}; use fewer causes, or --outcome-model linear (a linear probability "
                           "model of the 0/1 outcome)") from None
        except ValueError as e:
            if "Use outcome_model='linear'" not in str(e):
                raise
            raise CLIError(str(e).replace("outcome_model='logistic'", "--outcome-model logistic")
                           .replace("Use outcome_model='linear'", "Use --outcome-model linear")) from None
        chosen = " (chosen by compare's rule)" if args.latent_dim is None else ""
        print(f"{args.model} k={res.latent_dim}{chosen} on {causes.shape[0]} rows x {causes.shape[1]} causes; "
              f"outcome {args.outcome} ({args.outcome_model})")
        if res.check is not None:
            print(_check_table(res.check))
            print(_verdict(res.check, causes, args.standardize, res.substitution.model))
        print(f"R² of each latent of Ẑ on the causes: {', '.join(f'{v:.4f}' for v in res.latent_r2)} "
              "(1 = collinear, refused)")
        pct = f"{res.level:.0%}"
        rows = [{"cause": c, "naive": float(res.naive[j]), "deconf": float(res.deconfounded[j]),
                 "interval": f"[{res.interval[j, 0]:.4f}, {res.interval[j, 1]:.4f}]", "se": float(res.std_error[j]),
                 "moved": "*" if not res.interval[j, 0] <= res.naive[j] <= res.interval[j, 1] else ""}
                for j, c in enumerate(res.cause_names)]
        print(_table(rows, [("cause", "cause"), ("naive", "naive"), ("deconf", "deconfounded"),
                            ("interval", f"{pct} interval"), ("se", "se"), ("moved", "naive outside")]))
        if out is not None:
            written = [out / "effects.nc"]
            res.to_dataset().to_netcdf(written[0])
            if not args.no_figures:
                written.append(_savefig(res.plot(_figure()).figure, out / "effects.png"))
    if args.out_dir is not None:
        print("wrote " + ", ".join(str(args.out_dir / p.name) for p in written))
    return 0


# ---------------------------------------------------------------------------------------------- imitation learning
def _task_name(text: str) -> str:
    from deconf.il.tasks import get_task

    try:
        return get_task(text).name
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _tables(text: str) -> list[str]:
    tables = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in tables if t not in ("1", "2", "3", "4", "5", "6", "7", "8")]
    if bad or not tables:
        raise argparse.ArgumentTypeError(f"tables are 1 to 8 (e.g. 1,2,3,4,5); got {text!r}")
    return tables


@command(
    "demo",
    "the main job: a robot's expert demonstrations (Hopper-v5 by default), LGSSM deconfounder and its check, robust BC,"
    " graph search by expert query",
    arg("--task", type=_task_name, default="hopper",
        help="hopper (default), walker2d or halfcheetah: the robot and its bundled expert"),
    arg("--profile", choices=["demo", "smoke"], default="demo",
        help="demo (minutes: 5 to 6 of CPU time, see the README) or smoke (seconds)"),
    SEED,
    arg("--out-dir", "-o", type=Path, default=Path("demo-output"), help="where the table and PNG go (default: demo-output)"),
)
def _demo(args: argparse.Namespace) -> int:
    import torch

    from deconf.il.paper.demo import run_demo

    out = _out_dir(args)
    torch.set_num_threads(1)  # the networks are small: one thread is as fast, and immune to a busy second core
    run_demo(args.profile, seed=args.seed, out_dir=out, task=args.task)
    return 0


@command(
    "experiment",
    "the study: Tables 1-5 and the figures (resumable; cells run in parallel processes or on Ray)",
    arg("--task", type=_task_name, default="hopper",
        help="hopper (Tables 1-5), walker2d or halfcheetah (the key table, Tables 1-2; default: hopper)"),
    arg("--tables", type=_tables, default=None,
        help="comma-separated tables (default: the task's study, 1,2,3,4,5 for hopper, 1,2 otherwise; hopper's "
             "tables 6-8, the integrator LGSSM with the 2nd, 3rd, and 3rd+4th dims hidden, run only when named)"),
    arg("--seeds", type=_positive, default=10, help="training seeds per cell (default: 10)"),
    arg("--run-seeds", type=_seed_list, default=None,
        help="run only these seeds, in this order, e.g. 0,3-9 (default: all of 0 .. seeds-1)"),
    arg("--max-seeds", type=_positive, default=None,
        help="power stage: rows whose 95%% interval after --seeds seeds is wider than +-10%% of the expert's return "
             "get the seeds the 1/sqrt(seeds) rule asks for, at most this many (default: none)"),
    arg("--profile", choices=["smoke", "demo", "paper", "paper-v1"], default="paper",
        help="budget (default: paper; paper-v1: the first round's protocol)"),
    arg("--out", type=Path, default=None, help="output folder (default: results for hopper, results/TASK otherwise)"),
    arg("--workers", type=_positive, default=None, help="local worker processes (default: CPU cores)"),
    arg("--executor", choices=["local", "ray"], default="local", help="local processes or a Ray cluster"),
    arg("--address", default=None, help="Ray cluster address (with --executor ray; default: a local instance)"),
    arg("--only", default=None, help="run only configurations whose key contains this text (e.g. drop2-ppca)"),
    arg("--skip", default=None, help="leave out configurations whose key contains this text (e.g. dagger,noprev)"),
    arg("--no-report", action="store_true", help="skip writing RESULTS.md and figures"),
    arg("--assemble-only", action="store_true",
        help="run nothing: assemble results.nc (and the report) from the cells finished so far, the rest NaN"),
    arg("--benchmark", choices=["positions-only"], default=None,
        help="instead of the tables, the copycat benchmark: velocities hidden, 30,000 expert transitions, BC-SO, "
             "BC-OH, FCA, PALR and deconf's rows (profiles paper or smoke; default --out results/positions/TASK)"),
    arg("--columns", choices=["palr", "positions"], default=None,
        help="with --benchmark: the observation columns kept, PALR's selection (default; HalfCheetah obs[0:4] and "
             "obs[8:13]) or the task's positions (HalfCheetah's clean obs[0:8], into results/positions/TASK-positions)"),
)
def _experiment(args: argparse.Namespace) -> int:
    if args.benchmark is not None:
        return _benchmark(args)
    if args.columns is not None:
        raise CLIError("--columns applies to --benchmark positions-only, not to the tables")
    from deconf.il.paper.report import write_report
    from deconf.il.paper.protocol import PROFILES
    from deconf.il.paper.sweep import planned_cells, run_sweep

    from dataclasses import replace

    from deconf.il.paper.protocol import task_tables

    if args.max_seeds is not None and args.max_seeds < args.seeds:
        raise CLIError(f"--max-seeds ({args.max_seeds}) must be at least --seeds ({args.seeds})")
    prof = replace(PROFILES[args.profile], task=args.task)
    tabs = task_tables(args.task)
    if args.tables is None:
        args.tables = [t for t in sorted(tabs) if tabs[t].default]
    elif [t for t in args.tables if t not in tabs]:
        raise CLIError(f"--tables: task {args.task} has tables {','.join(sorted(tabs))}; got {','.join(args.tables)}")
    if args.out is None:
        args.out = Path("results") if args.task == "hopper" else Path("results") / args.task
    if (args.only is not None or args.skip is not None) and not planned_cells(args.tables, args.out, prof, args.only,
                                                                              args.skip):
        keys = ", ".join(c.key for c in planned_cells(args.tables, args.out, prof))
        raise CLIError(f"--only {args.only!r} / --skip {args.skip!r} leave no configuration of tables "
                       f"{','.join(args.tables)}; keys: {keys}")
    _out_dir(args, "out", "--out")
    if args.run_seeds is not None:
        from deconf.il.paper.sweep import check_seed_order

        try:
            check_seed_order(args.run_seeds, args.seeds)
        except ValueError as e:
            raise CLIError(f"--run-seeds: {e}") from None
    path = run_sweep(args.tables, seeds=args.seeds, run_seeds=args.run_seeds, profile=prof, out=args.out,
                     workers=args.workers, executor=args.executor, address=args.address, only=args.only,
                     skip=args.skip, assemble_only=args.assemble_only, max_seeds=args.max_seeds)
    if not args.no_report:
        rep = write_report(path)
        print(rep["markdown"])
        print("wrote " + ", ".join(rep["files"]))
    return 0


def _benchmark(args: argparse.Namespace) -> int:
    from deconf.il.paper.positions import BENCHMARK_PROFILES, assemble_only, run_benchmark, write_report

    from dataclasses import replace

    from deconf.il.paper.positions import default_folder
    from deconf.il.tasks import get_task

    unused = [f for f, v in (("--tables", args.tables), ("--run-seeds", args.run_seeds),
                             ("--max-seeds", args.max_seeds), ("--skip", args.skip)) if v is not None]
    if unused:
        raise CLIError(f"{', '.join(unused)} apply to the tables, not to --benchmark")
    if args.profile not in BENCHMARK_PROFILES:
        raise CLIError(f"--benchmark runs with --profile {' or '.join(sorted(BENCHMARK_PROFILES))}; "
                       f"got {args.profile!r}")
    profile = replace(BENCHMARK_PROFILES[args.profile], columns=args.columns or "palr")
    if args.out is None:
        args.out = Path("results") / "positions" / default_folder(get_task(args.task), profile)
    _out_dir(args, "out", "--out")
    try:
        if args.assemble_only:
            path = assemble_only(args.out)
        else:
            path = run_benchmark(args.task, seeds=args.seeds, out=args.out, profile=profile, only=args.only,
                                 workers=args.workers, executor=args.executor, address=args.address)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if not args.no_report:
        rep = write_report(path)
        print(rep["markdown"].read_text())
        print(f"wrote {rep['markdown']}, {rep['figure']}")
    return 0


@command(
    "report",
    "print the tables of a results.nc file written by `deconf experiment`; with -o also write RESULTS.md and figures",
    arg("results", type=Path, help="the results.nc file"),
    arg("--out-dir", "-o", type=Path, default=None,
        help="write RESULTS.md, figure3_mask_learning.png and returns.png into this folder (default: write nothing)"),
)
def _report(args: argparse.Namespace) -> int:
    from deconf.il.paper.report import markdown_tables, open_results, write_report

    if args.results.is_dir():
        raise CLIError(f"{args.results} is a folder; give the results.nc file")
    if not args.results.is_file():
        raise CLIError(f"{args.results}: no such file")
    if args.out_dir is None:
        print(markdown_tables(open_results(args.results), args.results))
        print("(printed only; pass -o FOLDER to write RESULTS.md and figures)")
        return 0
    open_results(args.results)  # a bad file fails before the folder is made
    rep = write_report(args.results, _out_dir(args))
    print(rep["markdown"])
    print("wrote " + ", ".join(rep["files"]))
    return 0


@command(
    "train-expert",
    "train a task's expert with stable-baselines3 (SAC, or TQC from sb3-contrib) and export its actor"
    " (resumes from checkpoints)",
    arg("--task", type=_task_name, default="hopper",
        help="hopper, walker2d or halfcheetah (default: hopper); the algorithm and steps default to the task's recipe"),
    arg("--steps", type=_positive, default=None,
        help="environment steps (default: the task's recipe: 160000 for hopper, 1000000 for walker2d and halfcheetah)"),
    arg("--algo", choices=["sac", "tqc"], default=None, help="default: the task's recipe (sac for hopper, tqc otherwise)"),
    SEED,
    arg("--out", type=Path, default=None, help="actor weights file (default: the task's bundled expert's path)"),
    arg("--checkpoint-dir", type=Path, default=None,
        help="checkpoints, for resuming (default: sac-checkpoints for hopper, TASK-checkpoints otherwise)"),
)
def _train_expert(args: argparse.Namespace) -> int:
    from deconf.il.envs import make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.expert import train_expert
    from deconf.il.tasks import get_task

    task = get_task(args.task)
    recipe = task.expert_recipe
    out = args.out or task.expert_path
    ckpt = args.checkpoint_dir or Path("sac-checkpoints" if task.name == "hopper" else f"{task.name}-checkpoints")
    actor = train_expert(out, env_id=task.env_id, algo=args.algo or recipe.get("algo", "sac"),
                         total_timesteps=args.steps or int(recipe.get("steps", 160_000)), seed=args.seed,
                         checkpoint_dir=ckpt)
    res = evaluate(actor, lambda: make_env(task.env_id), 20, seed=1_000)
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


def _in_import_callback(frame: Any) -> bool:
    """Whether ``frame`` runs inside importlib's module-lock weakref callback, where an exception cannot
    propagate: CPython prints it as "Exception ignored in ..." with a traceback and drops the interrupt."""
    while frame is not None:
        code = frame.f_code
        if code.co_name == "cb" and "importlib" in code.co_filename:
            return True
        frame = frame.f_back
    return False


def _interrupt(signum: int, frame: Any) -> None:
    """SIGINT (and its re-delivery by SIGALRM): raise KeyboardInterrupt, unless it arrived inside importlib's
    callback; then deliver it again 10 ms later, outside it."""
    import signal

    if _in_import_callback(frame):
        signal.setitimer(signal.ITIMER_REAL, 0.01)
        return
    raise KeyboardInterrupt


def _install_interrupt_handler() -> None:
    import signal
    import threading

    if threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer"):
        signal.signal(signal.SIGINT, _interrupt)
        signal.signal(signal.SIGALRM, _interrupt)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``deconf`` with ``argv`` (``sys.argv[1:]`` by default); returns the exit code."""
    args = None
    if argv is None:  # run as the program (not called from Python code, whose handlers stay as they are)
        _install_interrupt_handler()
    try:
        args = build_parser().parse_args(argv)
        return int(args.run(args))
    except (CLIError, ValueError, TypeError, OSError, ArithmeticError) as e:
        message = str(e).splitlines()[0] if str(e) else type(e).__name__
        if os.environ.get("DECONF_DEBUG", "") not in ("", "0"):  # where it came from, for a bug report
            import traceback

            traceback.print_exc()
        print(f"deconf {args.command}: error: {message}", file=sys.stderr)
        _remove_created(getattr(args, "_created_dirs", []))
        return 2
    except KeyboardInterrupt:
        print("deconf: interrupted", file=sys.stderr)
        _remove_created(getattr(args, "_created_dirs", []))
        if argv is None:  # run as the program: exit now with 130. An interrupt that passed through code run by
            # PyRun_* during a (lazy) import leaves CPython's "unhandled KeyboardInterrupt" flag set, and the
            # interpreter would then kill itself with SIGINT at exit although we handled it (seen: 2 in 8 runs).
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
