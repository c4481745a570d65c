"""Pages generated when the site is built: the API reference and the results pages.

* **API reference** (``api/generated/``): one page per public module (``deconf``, ``deconf.models``,
  ``deconf.checks``, ``deconf.io``, ``deconf.testing``, and each module of ``deconf.il`` and ``deconf.il.paper``,
  whose package pages list their modules): the module's docstring, a summary table of its public names (its
  ``__all__``, else the public names its source defines) and the full autodoc entry of each. A new public name
  or module appears without editing the docs.
* **Results** (``results/``): one page per committed ``results/<name>/RESULTS.md`` of the repository, its figures
  copied next to it, and an index. A new results folder appears at the next build.

The pages are written only when their text changes, so an unchanged rebuild rereads nothing; files of pages that
no longer exist (a results folder removed) are deleted.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
import re
import shutil
import textwrap
import types
from html import escape
from pathlib import Path
from typing import Any

from sphinx.application import Sphinx
from sphinx.pycode import ModuleAnalyzer

REPO = Path(__file__).resolve().parents[2]

#: modules documented name by name (their ``__all__``), then packages documented module by module
NAMED_MODULES = ("deconf", "deconf.models", "deconf.checks", "deconf.io", "deconf.testing")
PACKAGES = ("deconf.il", "deconf.il.paper")
#: names of ``__all__`` that get no entry of their own
SKIP_NAMES = {"__version__"}
IMAGE_SUFFIXES = (".png", ".svg", ".jpg", ".jpeg", ".gif")


# ---------------------------------------------------------------------------------------------- writing
def _write(path: Path, text: str, written: set[Path]) -> None:
    """Write ``text`` to ``path`` unless it already holds exactly that (keeps Sphinx's cache valid)."""
    written.add(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def _copy(src: Path, dst: Path, written: set[Path]) -> None:
    written.add(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists() or dst.read_bytes() != src.read_bytes():
        shutil.copyfile(src, dst)


def _prune(folder: Path, written: set[Path]) -> None:
    """Delete the files under ``folder`` this build did not write, then the folders left empty."""
    if not folder.exists():
        return
    for path in sorted(folder.rglob("*"), reverse=True):
        if path.is_file() and path not in written:
            path.unlink()
        elif path.is_dir() and not any(path.iterdir()):
            path.rmdir()


# ---------------------------------------------------------------------------------------------- API pages
def _title(text: str, char: str = "=") -> str:
    return f"{text}\n{char * len(text)}\n"


def _summary(doc: str | None) -> str:
    """The first paragraph of a docstring as one line, safe inside a table cell."""
    if not doc:
        return ""
    para = inspect.cleandoc(doc).split("\n\n")[0]
    line = " ".join(para.split())
    if line.startswith(">>>"):
        return ""
    return re.sub(r"::$", ":", line)


def _attribute_docs(module: str) -> dict[str, str]:
    """``#:`` comments of a module's data, by name."""
    try:
        found = ModuleAnalyzer.for_module(module).find_attr_docs()
    except Exception:  # a module without source (none of ours): no comments to show
        return {}
    return {name: "\n".join(lines) for (cls, name), lines in found.items() if cls == ""}


def _kind(obj: Any) -> str:
    if inspect.isclass(obj):
        return "exception" if issubclass(obj, BaseException) else "class"
    if inspect.isroutine(obj):
        return "function"
    return "data"  # constants, and type aliases such as ``tuple[tuple[int, ...], ...]``


def _table(rows: list[tuple[str, str]]) -> str:
    out = [".. list-table::", "   :widths: 30 70", "   :class: deconf-summary", ""]
    for ref, text in rows:
        out += [f"   * - {ref}", f"     - {text}" if text else "     -"]
    return "\n".join(out) + "\n"


def public_names(mod: Any) -> list[str]:
    """A module's public names: its ``__all__``, else what its source defines or assigns at the top level
    (classes, functions, constants), in source order, without the ``_private`` ones."""
    if hasattr(mod, "__all__"):
        return [n for n in mod.__all__ if n not in SKIP_NAMES]
    names: list[str] = []
    for node in ast.parse(inspect.getsource(mod)).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
    return [n for n in dict.fromkeys(names) if not n.startswith("_") and hasattr(mod, n)]


#: a constant whose value takes more than this many characters is shown without it (a registry, a table)
MAX_VALUE_CHARS = 80


def named_module_page(modname: str) -> str:
    """One module's page: its docstring, a table of its public names, and each name's full entry."""
    mod = importlib.import_module(modname)
    names = public_names(mod)
    data_docs = _attribute_docs(modname)
    rows, entries = [], []
    for name in names:
        obj = getattr(mod, name)
        kind = _kind(obj)
        target = f"{modname}.{name}"
        if kind == "data":
            doc = data_docs.get(name) or _attribute_docs(getattr(obj, "__module__", modname)).get(name, "")
            rows.append((f":py:data:`~{target}`", _summary(doc)))
            if isinstance(obj, types.GenericAlias):  # autodoc cannot document one (it tries a signature)
                entries.append(f".. py:data:: {target}\n   :value: {obj!r}\n\n"
                               + textwrap.indent(doc or "A type alias.", "   ") + "\n")
                continue
            long = len(repr(obj)) > MAX_VALUE_CHARS or "\n" in repr(obj)
            entries.append(f".. autodata:: {target}\n" + ("   :no-value:\n" if long else ""))
        elif kind in ("class", "exception"):
            rows.append((f":py:class:`~{target}`", _summary(inspect.getdoc(obj))))
            entries.append(f".. auto{kind}:: {target}\n   :members:\n   :show-inheritance:\n")
        else:
            rows.append((f":py:func:`~{target}`", _summary(inspect.getdoc(obj))))
            entries.append(f".. autofunction:: {target}\n")
    parts = [
        _title(f"``{modname}``"),
        f".. automodule:: {modname}\n   :no-members:\n",
        _title("Summary", "-"),
        _table(rows),
        _title("Reference", "-"),
        *entries,
    ]
    inner = [m for m in _submodules(modname) if m not in NAMED_MODULES] if hasattr(mod, "__path__") else []
    if inner:  # what each module of the package is about (its names are documented above)
        parts.append(_title("Modules", "-"))
        for sub in inner:
            # a module shadowed by a function of the same name (deconf.checks.compare) is
            # shown, not indexed: the name belongs to the function
            shadowed = getattr(mod, sub.rpartition(".")[2], None) is not importlib.import_module(sub)
            parts += [_title(f"``{sub}``", "~"),
                      f".. automodule:: {sub}\n   :no-members:\n" + ("   :no-index:\n" if shadowed else "")]
    return "\n".join(parts)


def _submodules(pkgname: str) -> list[str]:
    pkg = importlib.import_module(pkgname)
    return sorted(
        f"{pkgname}.{info.name}" for info in pkgutil.iter_modules(pkg.__path__)
        if not info.name.startswith("_") and not info.ispkg
    )


def _subpackages(pkgname: str) -> list[str]:
    pkg = importlib.import_module(pkgname)
    return sorted(
        f"{pkgname}.{info.name}" for info in pkgutil.iter_modules(pkg.__path__)
        if not info.name.startswith("_") and info.ispkg
    )


def package_page(pkgname: str) -> str:
    """A package's page: its docstring, a table of its modules and subpackages, a toctree of their pages."""
    rows, pages = [], []
    for name in _subpackages(pkgname) + _submodules(pkgname):
        mod = importlib.import_module(name)
        rows.append((f":py:mod:`{name}`", _summary(mod.__doc__)))
        pages.append(name)
    toc = ".. toctree::\n   :hidden:\n\n" + "".join(f"   {p}\n" for p in pages)
    return "\n".join([
        _title(f"``{pkgname}``"),
        f".. automodule:: {pkgname}\n   :no-members:\n",
        _title("Modules", "-"),
        _table(rows),
        toc,
    ])


def api_pages(out: Path, written: set[Path]) -> None:
    for modname in NAMED_MODULES:
        _write(out / f"{modname}.rst", named_module_page(modname), written)
    for pkgname in PACKAGES:
        _write(out / f"{pkgname}.rst", package_page(pkgname), written)
        for modname in _submodules(pkgname):
            _write(out / f"{modname}.rst", named_module_page(modname), written)
    _write(out / CLI_FRAGMENT, cli_fragment(), written)


# ---------------------------------------------------------------------------------------------- command line
#: the CLI's help, included by guide/cli.md (excluded from the build as a page of its own in conf.py)
CLI_FRAGMENT = "cli-commands.md"


def cli_fragment() -> str:
    """Every command's ``--help``, as argparse prints it (80 columns), one section each."""
    import argparse
    import os

    from deconf.cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        parser = build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parts = ["## `deconf`", "", "```text", parser.format_help().rstrip(), "```", ""]
        for name, p in sub.choices.items():
            parts += [f"## `deconf {name}`", "", "```text", p.format_help().rstrip(), "```", ""]
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(parts)


# ---------------------------------------------------------------------------------------------- results
_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")


def results_folders(root: Path = REPO / "results") -> list[Path]:
    """The folders under ``results/`` (at any depth, e.g. ``results/positions/hopper``) that hold a ``RESULTS.md``,
    by path."""
    return sorted(p.parent for p in root.glob("**/RESULTS.md"))


def results_page(folder: Path, out: Path, written: set[Path], name: str | None = None) -> str:
    """The page of one results folder (its RESULTS.md with the title and links made the site's); copies its
    figures into ``out`` and returns the page's title. ``name``: its path under ``results/`` (default: the
    folder's name)."""
    name = name or folder.name
    text = (folder / "RESULTS.md").read_text(encoding="utf-8")
    shown: set[str] = set()

    def link(m: re.Match) -> str:
        bang, label, target = m.groups()
        if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            return m.group(0)  # a web link or an anchor on the page: as written
        path = (folder / target).resolve()
        if path.suffix.lower() in IMAGE_SUFFIXES and path.is_file() and path.parent == folder.resolve():
            shown.add(path.name)
            _copy(path, out / path.name, written)
            return f"{bang}[{label}]({path.name})"
        # any other file (results.nc, another folder): named, not linked, since the site does not hold it
        repo = folder.parents[name.count("/") + 1]
        shown_name = path.relative_to(repo) if path.is_relative_to(repo) else target
        return f"{label} (`{shown_name}`)" if label and label != target else f"`{shown_name}`"

    body = _LINK.sub(link, text)
    lines = body.splitlines()
    title = f"Results: {name}"
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    files = sorted(p.name for p in folder.iterdir() if p.is_file())
    extra = [f for f in files if f.lower().endswith(IMAGE_SUFFIXES) and f not in shown]
    head = [
        f"# {title}",
        "",
        f"*Generated when the site was built from `results/{name}/RESULTS.md` of the repository "
        f"(files in the folder: {', '.join(f'`{f}`' for f in files)}).*",
        "",
    ]
    tail = []
    if extra:
        tail = ["", "## Figures", ""]
        for f in extra:
            _copy(folder / f, out / f, written)
            tail += [f"![{f}]({f})", ""]
    _write(out / "index.md", "\n".join(head + lines + tail) + "\n", written)
    return title


def results_index(entries: list[tuple[str, str]]) -> str:
    toc = "\n".join(f"{name}/index" for name, _ in entries)
    listing = "\n".join(f"- [{title}]({name}/index.md)" for name, title in entries) or "No results folder yet."
    return textwrap.dedent("""\
        # Results

        Every folder of the repository's `results/` that holds a `RESULTS.md` has a page here, made when the site
        is built: its tables and figures, as `deconf report` wrote them from the folder's `results.nc`, or from the
        benchmark scripts it names. To rewrite a study folder's report from its results file, run
        `deconf report results/<name>/results.nc -o results/<name>`; see [the study](../guide/study.md).

        """) + listing + "\n\n```{toctree}\n:hidden:\n\n" + toc + "\n```\n"


def results_pages(out: Path, written: set[Path], root: Path = REPO / "results") -> None:
    """A page per folder of ``root`` that holds a RESULTS.md, and their index, written into ``out``."""
    entries = []
    for folder in results_folders(root):
        name = folder.relative_to(root).as_posix()
        entries.append((name, results_page(folder, out / name, written, name)))
    _write(out / "index.md", results_index(entries), written)


# ---------------------------------------------------------------------------------------------- docstrings
#: docstrings that are not yet valid reStructuredText, shown as written (a literal block) until their module is
#: fixed, so the build stays strict for everything else; object (module.qualname) -> what is wrong
VERBATIM: dict[str, str] = {}


def _qualified(obj: Any) -> str:
    if inspect.ismodule(obj):
        return obj.__name__
    return f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', '')}"


def verbatim_docstring(app: Sphinx, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    """Show a docstring of :data:`VERBATIM` as written (after numpydoc, which then has no say)."""
    if _qualified(obj) not in VERBATIM:
        return
    doc = inspect.getdoc(obj) or ""
    lines[:] = ["*(This docstring is shown as written: it is not valid reStructuredText yet.)*", "", "::", ""]
    lines += [f"    {line}" if line else "" for line in doc.splitlines()] + [""]


def skip_foreign(app: Sphinx, what: str, name: str, obj: Any, skip: bool, options: Any) -> bool | None:
    """Leave out members that another library adds to our classes (scikit-learn's ``set_*_request``)."""
    module = getattr(obj, "__module__", None) or ""
    if module.split(".")[0] in ("sklearn", "gymnasium", "torch"):
        return True
    return None


# ---------------------------------------------------------------------------------------------- math
# Math is rendered at build time as MathML (docutils' own LaTeX converter), which browsers display natively: no
# MathJax, which would come from a CDN. LaTeX the converter does not know is a build warning (an error with -W).
_SIZES = re.compile(r"\\(?:big|Big|bigg|Bigg)[lrm]?(?![a-zA-Z])")


def _mathml(self: Any, tex: str, block: bool) -> str:
    from docutils.utils.math.latex2mathml import tex2mathml
    from sphinx.util import logging

    tex = _SIZES.sub("", tex)  # delimiter sizes (\big, \Big, ...) only fine-tune the layout
    try:
        return tex2mathml(tex, as_block=block)
    except Exception as e:  # noqa: BLE001 - docutils raises SyntaxError and others for unsupported LaTeX
        logging.getLogger(__name__).warning("math not rendered (%s): %s", e, tex, location=self.builder.current_docname)
        return f'<code class="math-source">{escape(tex)}</code>'


def visit_math(self: Any, node: Any) -> None:
    from docutils import nodes

    self.body.append(f'<span class="math notranslate">{_mathml(self, node.astext(), False)}</span>')
    raise nodes.SkipNode


def visit_displaymath(self: Any, node: Any) -> None:
    from docutils import nodes
    from sphinx.util.math import get_node_equation_number

    self.body.append(self.starttag(node, "div", CLASS="math notranslate"))
    if node.get("number"):
        self.body.append(f'<span class="eqno">({get_node_equation_number(self, node)})</span>')
    for part in (p for p in node.astext().split("\n\n") if p.strip()):
        self.body.append(_mathml(self, part, True))
    self.body.append("</div>\n")
    raise nodes.SkipNode


# ---------------------------------------------------------------------------------------------- Sphinx
def generate(app: Sphinx) -> None:
    src = Path(app.srcdir)
    for folder, make in ((src / "api" / "generated", api_pages), (src / "results", results_pages)):
        written: set[Path] = set()
        make(folder, written)
        _prune(folder, written)


def setup(app: Sphinx) -> dict[str, Any]:
    app.connect("builder-inited", generate)
    app.connect("autodoc-process-docstring", verbatim_docstring, priority=900)
    app.connect("autodoc-skip-member", skip_foreign)
    app.add_html_math_renderer("mathml", (visit_math, None), (visit_displaymath, None))
    return {"parallel_read_safe": True, "parallel_write_safe": True}
