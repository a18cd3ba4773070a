"""Text from files, made safe for the page.

viser renders markdown with raw HTML enabled, and plotly renders a subset of
HTML in trace names, so a recording's method name, a file name or an error
message that carries markup would run in the page. Every string that comes
from a file or a client goes through :func:`plain` before it reaches
markdown and through :func:`html_text` before it reaches a plot.
"""

from __future__ import annotations

import html
import re

_MARKDOWN_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+\-.!|~>])")


def html_text(value) -> str:
    """``value`` as text with ``<``, ``>``, ``&`` and quotes as entities."""
    return html.escape(str(value), quote=True)


def plain(value) -> str:
    """``value`` shown literally in viser markdown: HTML escaped, markdown syntax backslash-escaped,
    line breaks folded, so it can neither open a tag nor start a link, list or code span."""
    text = " ".join(str(value).split())
    return _MARKDOWN_SPECIAL.sub(r"\\\1", html.escape(text, quote=False))
