"""mkdocs hook: render the Sphinx cross-reference roles of the numpydoc docstrings as code.

The docstrings follow numpydoc, whose cross references are Sphinx roles (``:func:`lq```).
mkdocstrings renders the docstring's Markdown, so the role's name stays in the page as raw text
(``:func:<code>lq</code>``). This hook, registered in mkdocs.yml (``hooks:``), drops the role
name and a leading ``~`` (Sphinx's "show the last component" marker), leaving the code span. The
docstrings stay valid numpydoc for the ones who read them in a terminal or with Sphinx.
"""

from __future__ import annotations

import re

#: a role's name before its code span, as Python-Markdown renders ``:role:`target```
_ROLES = r":(?:py:)?(?:func|class|meth|mod|data|attr|exc|obj|const|ref|term):"
_ROLE = re.compile(_ROLES + r"<code>(~?)([^<]*)</code>")
#: a role left as literal text, where the docstring put it inside a code span (a Returns type)
_LITERAL_ROLE = re.compile(_ROLES + r"`(~?)([^`<]*)`")


def _target(match: re.Match[str]) -> str:
    target = match.group(2)
    if match.group(1):  # ``~pidplus.control.lq`` shows as ``lq``
        target = target.rsplit(".", 1)[-1]
    return target


def _code(match: re.Match[str]) -> str:
    return f"<code>{_target(match)}</code>"


def strip_roles(html: str) -> str:
    """``html`` with every rendered Sphinx role reduced to its code span."""
    return _LITERAL_ROLE.sub(_target, _ROLE.sub(_code, html))


def on_page_content(html: str, **_: object) -> str:
    """Mkdocs event: the page's HTML after Markdown (and mkdocstrings) rendering."""
    return strip_roles(html)
