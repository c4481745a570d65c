"""The examples in the public API's docstrings run, as doctests, on tiny data (seconds each); none is skipped.

Each module below must have examples, and every one of them must pass with the output it shows. A module joins
the list once its docstrings have runnable examples.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import sys

import pytest

MODULES = [
    "deconf",
    "deconf._substitute",
    "deconf.io",
    "deconf.effects",
    "deconf.testing",
    "deconf.models",
    "deconf.models.base",
    "deconf.models.ppca",
    "deconf.models.vae",
    "deconf.models.poisson",
    "deconf.models.deep_exponential",
    "deconf.models.lgssm",
    "deconf.models.dmm",
    "deconf.checks",
    "deconf.checks.heldout",
    "deconf.checks.compare",
    "deconf.checks.plots",
    "deconf.il",
    "deconf.il.envs",
    "deconf.il.tasks",
    "deconf.il.vector_env",
    "deconf.il.copycat",
    "deconf.il.regimes",
    "deconf.il.bc",
    "deconf.il.hidden_dims",
    "deconf.il.input_layout",
    "deconf.il.benchmark",
    "deconf.il.demonstrations",
    "deconf.il.evaluate",
    "deconf.il.dagger",
    "deconf.il.mask_intervention",
    "deconf.il.fca",
    "deconf.il.palr",
    "deconf.il.paper",
    "deconf.il.paper.protocol",
]
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _module(name: str):
    importlib.import_module(name)
    return sys.modules[name]  # deconf.checks.compare is also the name of a function


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name: str) -> None:
    module = _module(name)
    tests = [t for t in doctest.DocTestFinder().find(module, name) if t.examples]
    assert tests, f"{name} has no docstring examples"
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report: list[str] = []
    for test in tests:
        runner.run(test, out=report.append)
    failed, attempted = runner.summarize(verbose=False)
    assert failed == 0, f"{failed} of {attempted} examples of {name} failed:\n" + "".join(report)


@pytest.mark.parametrize("name", MODULES)
def test_no_example_is_skipped(name: str) -> None:
    source = inspect.getsource(_module(name))
    assert "+SKIP" not in source, f"{name} skips a docstring example: make it run on tiny data instead"
