"""Sphinx configuration of deconf's documentation (``make docs``; see docs/README.md).

Everything the site needs is on this machine: no intersphinx, no remote theme, no CDN; the built HTML works
offline. The API pages and the results pages are generated at build time by ``_ext/deconf_docs.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS / "_ext"))

import deconf  # noqa: E402  (the installed package: `pip install -e ".[docs]"`)

project = "deconf"
author = "the deconf developers"
copyright = "the deconf developers"
version = release = deconf.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "numpydoc",
    "myst_parser",
    "deconf_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# api/generated/cli-commands.md is a fragment that guide/cli.md includes
exclude_patterns = ["_build", "README.md", "_templates", "api/generated/cli-commands.md"]
templates_path = ["_templates"]

# -- autodoc and numpydoc: the docstrings are numpydoc style ---------------------------------------------------
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
# a method without a docstring of its own is left out, not shown with gymnasium's or torch's
autodoc_inherit_docstrings = False
autodoc_default_options = {"members": True, "show-inheritance": True, "no-value": True}
# numpydoc's own member tables would list scikit-learn's inherited methods; autodoc's :members: documents ours
numpydoc_show_class_members = False
numpydoc_xref_param_type = False
numpydoc_class_members_toctree = False
autosummary_generate = False

# -- MyST (the user guide and the generated results pages are Markdown) -----------------------------------------
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3
# the committed RESULTS.md files jump from "#" to "###" (their layout is the report's, not the site's)
suppress_warnings = ["myst.header"]

# -- HTML: Furo's assets ship inside its wheel, so the site works without a network ------------------------------
html_theme = "furo"
html_title = f"deconf {release}"
html_static_path = ["_static"]
html_css_files = ["deconf.css"]
html_show_sourcelink = False
html_copy_source = False
html_last_updated_fmt = None
html_theme_options = {
    "navigation_with_keys": True,
}
# math as MathML made at build time (_ext/deconf_docs.py), not MathJax from a CDN; tests/test_docs.py checks the
# built pages load nothing from the network
html_math_renderer = "mathml"
