"""MkDocs hooks (mkdocs.yml): pages that are generated elsewhere and may be missing.

``OPTIONAL`` lists pages of the navigation that another step writes (the plugin
reference, generated from the registered plugins). While such a file is missing, its
navigation entry is left out and the links to it show as their text, and the build says
so once (INFO); every other missing page or link still fails a strict build. When the
file is there, these hooks change nothing.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.optional_pages")

#: pages (relative to docs/) that may be missing
OPTIONAL = ("plugins-reference.md",)


def _missing(config) -> set[str]:
    return {p for p in OPTIONAL if not (Path(config["docs_dir"]) / p).is_file()}


def _prune(nav, missing: set[str]):
    out = []
    for item in nav:
        if isinstance(item, dict):
            kept = {}
            for title, value in item.items():
                if isinstance(value, list):
                    value = _prune(value, missing)
                    if value:
                        kept[title] = value
                elif value not in missing:
                    kept[title] = value
            if kept:
                out.append(kept)
        elif item not in missing:
            out.append(item)
    return out


def on_config(config, **kwargs):
    missing = _missing(config)
    if missing and config["nav"]:
        config["nav"] = _prune(config["nav"], missing)
        log.info("optional pages not there (left out of the navigation, links shown as text): %s",
                 ", ".join(sorted(missing)))
    return config


def on_page_markdown(markdown, page, config, **kwargs):
    for name in _missing(config):
        markdown = re.sub(r"\[([^\]]+)\]\((?:\.\./)*" + re.escape(name) + r"(?:#[^)]*)?\)", r"\1", markdown)
    return markdown
