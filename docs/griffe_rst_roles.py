"""A griffe extension for this site: the package's docstrings use Sphinx roles
(:func:`plan_sweep`, :class:`~focalsweep.psf.settings.PSFSettings`) that Markdown would show
literally; they are rendered as inline code (the last component where the target starts with ~).
Loaded by mkdocstrings (mkdocs.yml, handlers.python.options.extensions); not part of the package."""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:func|class|mod|meth|attr|data|obj|exc|const):`(~?)([^`]+)`")


def _code(m: re.Match) -> str:
    target = m.group(2)
    return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"


class RSTRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(_code, obj.docstring.value)
