"""The `physreflect` command."""

from __future__ import annotations


def module_doc(module: str) -> str:
    """A module's docstring without importing it, so torch stays out of `--help`."""
    import ast
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return ""
    return ast.get_docstring(ast.parse(Path(spec.origin).read_text(encoding="utf-8"))) or ""
