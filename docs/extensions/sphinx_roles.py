"""A griffe extension for the API reference (mkdocs.yml): the docstrings' few reST
habits shown as Markdown.

The docstrings are plain prose with ``literals``, which Markdown renders as code; they
also name other objects with reST roles (``:class:`exutorso.case.Case```) and end a
paragraph with ``::`` before an indented example. Here a role becomes the code span of
its target (``~a.b.C`` shows ``C``) and a closing ``::`` a single colon, so that neither
shows as punctuation in the rendered page. Nothing else of a docstring is changed.
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|exc|obj|const|ref|term):`(~?)([^`<]+?)(?:\s*<[^>]*>)?`")
_LITERAL_INTRO = re.compile(r"(?<=\S)::[ \t]*$", re.MULTILINE)


def _role(m: re.Match) -> str:
    target = m.group(2).strip()
    return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"


def markdown(text: str) -> str:
    """The docstring ``text`` with its reST roles and ``::`` introductions as Markdown."""
    return _LITERAL_INTRO.sub(":", _ROLE.sub(_role, text))


class SphinxRoles(griffe.Extension):
    """Rewrites every docstring as it is loaded (see the module docstring)."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)
