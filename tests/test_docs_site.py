"""The documentation site (mkdocs.yml): its generated reference pages are fresh, it builds
with ``mkdocs build --strict`` (a broken link, a missing anchor or a docstring parameter
the signature lacks fails it), and a browser renders a page with its navigation."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from helpers_proc import ROOT

from swarm.launch import refdoc


def test_the_generated_reference_pages_are_fresh():
    assert refdoc.main(["--check", "--docs", str(ROOT / "docs")]) == 0, \
        "docs/reference is stale: run python -m swarm.launch.refdoc --write"


def test_the_cli_reference_names_every_command_and_option():
    from swarm.launch.cli import build_parser

    text = refdoc.cli_markdown()
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, p in sub.choices.items():
        assert f"## `swarm {name}`" in text
        for a in p._actions:
            for opt in a.option_strings:
                if a.help != "==SUPPRESS==" and opt not in ("-h", "--help"):
                    assert f"`{opt}`" in text, (name, opt)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_the_site_builds_strict_with_every_page(site):
    for page in ("index.html", "getting-started/index.html", "reference/api/index.html",
                 "reference/cli-options/index.html", "math/index.html",
                 "tutorials/trajectories/index.html"):
        assert (site / page).is_file(), page
    api = (site / "reference/api/index.html").read_text()
    assert "robot_speed_bound" in api and "abstract_state" in api  # from the docstrings


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome",
                 "headless_shell"):
        path = shutil.which(name)
        if path:
            return path
    return None


def test_a_browser_renders_a_page_with_its_navigation(site):
    browser = _chromium()
    if browser is None:
        pytest.skip("no Chromium on this machine (chromium, chromium-browser, google-chrome)")
    page = (site / "getting-started" / "index.html").as_uri()
    r = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu",
                        "--dump-dom", page], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    dom = r.stdout
    assert 'class="md-nav' in dom and "Getting started" in dom
    assert "Tutorials" in dom and "Reference" in dom  # the navigation's sections
