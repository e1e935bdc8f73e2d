"""A griffe extension for the API reference: the docstrings' Sphinx roles as code spans.

The package's docstrings are RST-ish prose: ``code`` in double backticks (a code span in
Markdown too) and cross-references such as :func:`train` or :class:`~aero_jax.env.EnvParams`.
Markdown has no roles, so each becomes the code span of its target (``~`` keeps the last
dotted name, as Sphinx shows it); nothing else of a docstring changes.
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:mod|func|class|meth|attr|data|obj|exc|const):`(~?)([^`]+)`")


def _span(match: re.Match) -> str:
    target = match.group(2)
    return f"`{target.rsplit('.', 1)[-1] if match.group(1) else target}`"


def roles_as_code(text: str) -> str:
    """``:func:`a.b``` -> ``a.b`` as a code span; ``:class:`~a.B``` -> ``B``."""
    return _ROLE.sub(_span, text)


class RstRoles(griffe.Extension):
    """Rewrites every docstring's roles once, when its object is loaded."""

    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = roles_as_code(obj.docstring.value)
