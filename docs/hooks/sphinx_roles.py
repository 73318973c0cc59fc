"""MkDocs hook: the docstrings' Sphinx roles (``:class:`~pkg.mod.Name```) as links.

The docstrings cross-reference with Sphinx's roles, which mkdocstrings leaves as text: a role
arrives in a page's HTML as ``:class:<code>~pkg.mod.Name</code>``. This hook turns each into an
autorefs reference, which mkdocs-autorefs resolves to the object's anchor in the API
reference once every page is rendered (``optional``: a name it cannot place, such as a module
named relative to its package, stays plain code, without a warning). A leading ``~`` shows the
last component only, as in Sphinx.
"""

from __future__ import annotations

import html
import re

ROLE = re.compile(
    r":(?:mod|class|func|meth|attr|data|exc|obj|const):<code>"
    r"(?:(?P<named>[^<]*?) &lt;(?P<to>[\w.]+)&gt;|(?P<short>~?)(?P<target>[\w.]+)(?P<call>\(\))?)</code>"
)


def link(match: re.Match) -> str:
    """The autorefs element for one role's match (``~name``, ``name`` or ``title <name>``)."""
    if match.group("to"):
        target, title, call = match.group("to"), html.unescape(match.group("named")), ""
    else:
        target, call = match.group("target"), match.group("call") or ""
        title = target.rsplit(".", 1)[-1] if match.group("short") else target.lstrip(".")
    if target.startswith("."):  # relative to a package the hook does not know: plain code
        return f"<code>{html.escape(title)}{call}</code>"
    return f'<autoref identifier="{html.escape(target)}" optional><code>{html.escape(title)}{call}</code></autoref>'


def on_page_content(html_text: str, **kwargs) -> str:
    """MkDocs' ``on_page_content`` event: every role of the page as a reference."""
    return ROLE.sub(link, html_text)
