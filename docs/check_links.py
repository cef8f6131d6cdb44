"""Check the built documentation site's internal links: every relative link's file exists, and its ``#anchor`` too.

``make docs`` runs it after Sphinx: ``python docs/check_links.py docs/_build/html``. Sphinx's ``linkcheck`` builder
fetches external links and does not check the anchors of the site's own pages, which is what breaks when an object
moves (a source page's "[docs]" link to ``api/x.html#name``). Links with a scheme (``https:``, ``mailto:``) are
not followed: the check needs no network.
"""

from __future__ import annotations

import argparse
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

#: (tag, attribute) pairs whose value is a link
LINK_ATTRIBUTES = {("a", "href"), ("link", "href"), ("img", "src"), ("script", "src"), ("iframe", "src")}


class _PageParser(HTMLParser):
    """Collects a page's anchors (``id`` and ``<a name>``) and its links, with their line numbers."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.anchors: set[str] = set()
        self.links: list[tuple[int, str]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if value is None:
                continue
            if name == "id" or (tag == "a" and name == "name"):
                self.anchors.add(value)
            if (tag, name) in LINK_ATTRIBUTES:
                self.links.append((self.getpos()[0], value))


def _parse(path: Path) -> _PageParser:
    parser = _PageParser()
    parser.feed(path.read_text(encoding="utf-8", errors="replace"))
    parser.close()
    return parser


def broken_links(site: Path) -> list[str]:
    """
    :param site: the built HTML site's folder
    :return: one line per broken internal link, ``page:line: link (why)``; empty when every link resolves
    """
    site = site.resolve()
    pages = {path: _parse(path) for path in sorted(site.rglob("*.html"))}
    problems = []
    for page, parsed in pages.items():
        for line, link in parsed.links:
            parts = urlsplit(link)
            if parts.scheme or parts.netloc or link.startswith("//"):
                continue  # external: not fetched
            target = (page.parent / unquote(parts.path)).resolve() if parts.path else page
            where = f"{page.relative_to(site)}:{line}: {link}"
            if not target.exists():
                problems.append(f"{where} (no file {target.relative_to(site) if site in target.parents else target})")
                continue
            fragment = unquote(parts.fragment)
            if not fragment or target.suffix != ".html":
                continue
            anchors = pages[target].anchors if target in pages else _parse(target).anchors
            if fragment not in anchors:
                problems.append(f"{where} (no anchor #{fragment} in {target.relative_to(site)})")
    return problems


def main(argv: list[str] | None = None) -> int:
    """:return: the exit status: 0 when every internal link resolves, 1 otherwise (each broken one printed)"""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("site", nargs="?", default="docs/_build/html", help="the built site (default: %(default)s)")
    args = parser.parse_args(argv)
    site = Path(args.site)
    if not (site / "index.html").is_file():
        print(f"{site}/index.html not found: build the site first (make docs)", file=sys.stderr)
        return 1
    problems = broken_links(site)
    for problem in problems:
        print(problem, file=sys.stderr)
    if problems:
        print(f"{len(problems)} broken internal link(s) in {site}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
