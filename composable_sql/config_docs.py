"""Config dataclasses <-> the CLI: field docstrings and ``key=value`` overrides."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import typing

from composable_sql.errors import CsqlError


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (CleanRL style)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _coerce(value: str, typ, key: str):
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = value.lower()
            if low not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError
            return low in ("1", "true", "yes")
        if origin is tuple:
            (inner, *_) = typing.get_args(typ)
            return tuple(inner(v) for v in value.replace(" ", "").split(",") if v)
        if typ in (int, float, str):
            return typ(value)
    except ValueError:
        raise CsqlError(f"--set {key}={value}: expected {getattr(typ, '__name__', typ)}") from None
    raise CsqlError(f"--set {key}: this field cannot be set from the command line")


def apply_overrides(cfg, pairs: dict[str, object] | None = None, strings: list[str] | None = None):
    """A copy of ``cfg`` with ``pairs`` (typed) and ``strings`` ("key=value") applied."""
    hints = typing.get_type_hints(type(cfg))
    names = [f.name for f in dataclasses.fields(cfg)]
    updates = dict(pairs or {})
    for item in strings or []:
        if "=" not in item:
            raise CsqlError(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if key not in names:
            raise CsqlError(f"--set {key}: unknown field; fields are {', '.join(names)}")
        updates[key] = _coerce(value.strip(), hints[key], key)
    return dataclasses.replace(cfg, **updates)
