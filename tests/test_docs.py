"""The documentation site (``make docs``): built strictly, every local link resolves, nothing comes from the network,
and the front page and an API page render in a real headless browser (Debian's ``chromium``).

The site is built once per session into a temporary folder with ``-W`` (every Sphinx warning is an error). The
browser is found on the PATH; where it is missing and we are root, it is installed with apt-get (``.ci/run`` does
that before the suite); otherwise the browser tests fail, never skip. Set ``DECONF_DOCS_SCREENSHOTS`` to a folder
to keep the screenshots.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
BROWSER_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
REMOTE = ("http:", "https:", "//", "ftp:")


# ---------------------------------------------------------------------------------------------- the build
@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
           "-d", str(out / ".doctrees"), str(DOCS), str(out / "html")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=REPO)
    if proc.returncode != 0:
        pytest.fail(f"sphinx-build -W failed ({proc.returncode}):\n{proc.stderr[-6000:]}", pytrace=False)
    return out / "html"


class _Page(HTMLParser):
    """The ids, links and resources of one HTML page, and the cross-references that link nowhere."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[str] = []       # <a href>
        self.resources: list[str] = []   # what the page loads: <link href>, <script src>, <img src>, ...
        self.headings: list[tuple[str, str]] = []
        self.dangling: list[str] = []    # a Sphinx cross-reference rendered without a link
        self._anchors = 0
        self._heading: list[str] | None = None
        self._tag = ""
        self._xref: list[str] | None = None
        self._xref_depth = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        for key in ("id", "name"):
            if a.get(key) and (key == "id" or tag == "a"):
                self.ids.add(a[key])
        if tag == "a":
            self._anchors += 1
            if "href" in a:
                self.links.append(a["href"])
        elif tag == "link" and "href" in a:
            self.resources.append(a["href"])
        elif tag in ("script", "img", "iframe", "source", "video", "audio", "embed") and a.get("src"):
            self.resources.append(a["src"])
        if tag in ("h1", "h2", "h3"):
            self._heading, self._tag = [], tag
        if self._xref is not None:
            self._xref_depth += 1
        elif "xref" in a.get("class", "").split() and self._anchors == 0:
            self._xref, self._xref_depth = [], 1

    def handle_endtag(self, tag: str) -> None:
        if tag == "a":
            self._anchors -= 1
        if self._heading is not None and tag == self._tag:
            self.headings.append((tag, " ".join("".join(self._heading).split()).rstrip("¶#").strip()))
            self._heading = None
        if self._xref is not None:
            self._xref_depth -= 1
            if self._xref_depth == 0:
                self.dangling.append("".join(self._xref))
                self._xref = None

    def handle_data(self, data: str) -> None:
        if self._heading is not None:
            self._heading.append(data)
        if self._xref is not None:
            self._xref.append(data)


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


@pytest.fixture(scope="module")
def pages(site: Path) -> dict[Path, _Page]:
    return {p: _parse(p) for p in sorted(site.rglob("*.html"))}


def test_the_site_has_its_pages(site: Path) -> None:
    for page in ("index", "guide/factor-models", "guide/sequence-models", "guide/imitation", "guide/tasks",
                 "guide/study", "guide/file-formats", "guide/cli", "api/index", "results/index"):
        assert (site / f"{page}.html").is_file(), page
    for mod in ("deconf", "deconf.models", "deconf.checks", "deconf.io", "deconf.testing", "deconf.il",
                "deconf.il.envs", "deconf.il.tasks", "deconf.il.paper", "deconf.il.paper.protocol"):
        assert (site / "api" / "generated" / f"{mod}.html").is_file(), mod
    # every committed results folder with a RESULTS.md has a page, with its figures
    folders = sorted(p.parent.name for p in (REPO / "results").glob("*/RESULTS.md"))
    assert "v2" in folders
    for name in folders:
        assert (site / "results" / name / "index.html").is_file(), name
    # Sphinx copies figures into _images/, numbering names that repeat across folders (figure3_mask_learning1.png)
    images = [Path(r).name for r in _parse(site / "results" / "v2" / "index.html").resources if "_images/" in r]
    assert any(i.startswith("figure3_mask_learning") and i.endswith(".png") for i in images), images


def test_every_local_link_resolves(site: Path, pages: dict[Path, _Page]) -> None:
    broken = []
    for path, page in pages.items():
        for ref in page.links + page.resources:
            if ref.startswith(REMOTE + ("mailto:", "data:", "javascript:")):
                continue
            parts = urlsplit(ref)
            target = path if not parts.path else (path.parent / unquote(parts.path)).resolve()
            if target.is_dir():
                target = target / "index.html"
            if not target.is_file():
                broken.append(f"{path.relative_to(site)}: {ref} (no file)")
            elif parts.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if unquote(parts.fragment) not in ids:
                    broken.append(f"{path.relative_to(site)}: {ref} (no anchor)")
    assert not broken, f"{len(broken)} broken local links:\n" + "\n".join(broken[:50])


def test_nothing_loads_from_the_network(site: Path, pages: dict[Path, _Page]) -> None:
    remote = [f"{p.relative_to(site)}: {r}" for p, page in pages.items() for r in page.resources if r.startswith(REMOTE)]
    assert not remote, "the site must work offline:\n" + "\n".join(remote[:20])
    for css in site.rglob("*.css"):
        text = css.read_text(encoding="utf-8", errors="replace").replace(" ", "")
        for pattern in ("url(http", "url('http", 'url("http', "@importurl(http", '@import"http', "@import'http"):
            assert pattern not in text, f"{css.relative_to(site)} loads {pattern}..."
    assert not list(site.rglob("*mathjax*")), "no MathJax: it would come from a CDN"


def test_the_guide_links_every_name_it_mentions(site: Path, pages: dict[Path, _Page]) -> None:
    """A ``{func}`` or ``{class}`` in the hand-written pages that finds no target renders as plain code: a typo."""
    hand_written = [site / "index.html", site / "api" / "index.html", *sorted((site / "guide").glob("*.html"))]
    dangling = {str(p.relative_to(site)): pages[p].dangling for p in hand_written if pages[p].dangling}
    assert not dangling, f"cross-references without a target: {dangling}"


def test_results_pages_follow_the_folders(tmp_path: Path) -> None:
    """A new folder of results/ gets a page at the next build, its figures copied and other files named."""
    sys.path.insert(0, str(DOCS / "_ext"))
    try:
        import deconf_docs
    finally:
        sys.path.remove(str(DOCS / "_ext"))
    root = tmp_path / "results"
    (root / "new").mkdir(parents=True)
    (root / "new" / "RESULTS.md").write_text("# Results (results.nc)\n\n![curve](curve.png)\n\n"
                                             "[the data](results.nc)\n", encoding="utf-8")
    (root / "new" / "curve.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (root / "new" / "extra.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (root / "raw").mkdir()  # no RESULTS.md: no page
    (root / "bench" / "robot").mkdir(parents=True)  # one folder per robot under a benchmark's folder
    (root / "bench" / "robot" / "RESULTS.md").write_text("# Bench\n\n[the data](results.nc)\n", encoding="utf-8")
    out, written = tmp_path / "pages", set()
    deconf_docs.results_pages(out, written, root)
    page = (out / "new" / "index.md").read_text(encoding="utf-8")
    assert page.startswith("# Results: new\n") and "Results (results.nc)" not in page
    assert "![curve](curve.png)" in page and "![extra.png](extra.png)" in page
    assert "[the data]" not in page and "`results/new/results.nc`" in page
    assert (out / "new" / "curve.png").is_file() and (out / "new" / "extra.png").is_file()
    assert not (out / "raw").exists()
    index = (out / "index.md").read_text(encoding="utf-8")
    assert "new/index" in index and "raw" not in index
    nested = (out / "bench" / "robot" / "index.md").read_text(encoding="utf-8")
    assert nested.startswith("# Results: bench/robot\n") and "`results/bench/robot/results.nc`" in nested
    assert "bench/robot/index" in index


# ---------------------------------------------------------------------------------------------- the browser
@pytest.fixture(scope="module")
def chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None and os.geteuid() == 0 and shutil.which("apt-get"):
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "chromium"]):
            subprocess.run(cmd, capture_output=True, timeout=900, env=env)
        found = shutil.which("chromium")
    if found is None:
        pytest.fail("Debian's chromium is needed to render the docs: apt-get update && apt-get install -y chromium "
                    "(.ci/run installs it)", pytrace=False)
    return found


def _browse(chromium: str, page: Path, shot: Path, profile: Path) -> _Page:
    """Screenshot ``page`` into ``shot`` and parse the DOM chromium rendered."""
    url = page.as_uri()
    base = [chromium, *BROWSER_FLAGS, f"--user-data-dir={profile}", "--window-size=1280,1600"]
    proc = subprocess.run([*base, f"--screenshot={shot}", url], capture_output=True, text=True, timeout=180)
    assert shot.is_file() and shot.stat().st_size > 20_000, f"no screenshot of {url}:\n{proc.stderr[-2000:]}"
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    dom = subprocess.run([*base, "--dump-dom", url], capture_output=True, text=True, timeout=180)
    assert dom.returncode == 0 and "<html" in dom.stdout, dom.stderr[-2000:]
    keep = os.environ.get("DECONF_DOCS_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, Path(keep) / shot.name)
    parsed = _Page()
    parsed.feed(dom.stdout)
    return parsed


def test_front_page_in_a_browser(site: Path, chromium: str, tmp_path: Path) -> None:
    dom = _browse(chromium, site / "index.html", tmp_path / "front_page.png", tmp_path / "profile")
    headings = [text for _, text in dom.headings]
    assert ("h1", "deconf") in dom.headings
    for heading in ("Install", "Where to go"):
        assert heading in headings, headings
    links = set(dom.links)
    for page in ("guide/factor-models.html", "guide/imitation.html", "guide/study.html", "api/index.html",
                 "results/index.html"):
        assert page in links, page


def test_api_page_in_a_browser(site: Path, chromium: str, tmp_path: Path) -> None:
    dom = _browse(chromium, site / "api" / "generated" / "deconf.models.html", tmp_path / "api_models.png",
                  tmp_path / "profile")
    assert ("h1", "deconf.models") in dom.headings
    assert {"Summary", "Reference"} <= {text for _, text in dom.headings}
    for name in ("PPCA", "VAE", "PoissonFactorization", "DeepExponentialFamily", "FactorModel", "make"):
        assert f"deconf.models.{name}" in dom.ids, name
    assert "deconf.models.PPCA.posterior_cov" in dom.ids
