"""Each module of ``app``, ``core`` and ``hardware`` opens with a docstring saying its job."""

from __future__ import annotations

import ast

from .test_imports import MODULES


def test_every_module_opens_with_a_docstring():
    missing = []
    for path in MODULES.values():
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"), str(path)))
        if doc is None or len(doc.split()) < 3:
            missing.append(str(path))
    assert len(MODULES) > 100 and missing == []
