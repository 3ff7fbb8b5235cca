"""``csql registry ...``: list, show, verify, remove, export and import registry entries.

Every command takes ``--registry DIR`` (default: ``$CSQL_REGISTRY``, else the default
store, see ``composable_sql.storage.registry.default_root``). Entries are ``name`` (latest) or
``name@VERSION``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from composable_sql.cli import RegistryOpt
from composable_sql.errors import CsqlError

registry_app = typer.Typer(
    no_args_is_help=True,
    help="The policy registry: list, show, verify, rm, export and import entries.",
)
out_console = Console()


def _errors(fn):
    """``cli_errors`` of the main app, looked up at call time (no import cycle)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from composable_sql.cli.common import cli_errors

        return cli_errors(fn)(*args, **kwargs)

    return wrapper


def _registry(root: Path | None, write: bool = False):
    """The registry of ``--registry``; an explicit root that is not a folder is refused for reading (a typo in
    the path is not an empty registry), and, for writing, one that could not be created."""
    from composable_sql.storage.paths import check_registry_root

    reg = check_registry_root(root, write)  # a file is named as one
    if root is not None and not write and not root.is_dir():
        raise CsqlError(f"--registry {root} is not a folder")
    return reg


def _size(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.1f} kB"


@registry_app.command("list")
@_errors
def list_cmd(
    as_json: Annotated[bool, typer.Option(
        "--json", help="Print a JSON list of rows on stdout (strict JSON: non-finite numbers are null).")] = False,
    registry: RegistryOpt = None,
):
    """List every entry (all versions) with kind, task, algo, alpha, size and date."""
    reg = _registry(registry)
    rows = reg.list()
    if as_json:
        from composable_sql.storage.policy_folder import strict_json
        typer.echo(strict_json(rows))
        return
    if not rows:
        out_console.print(f"no entries in {reg.root}", markup=False, highlight=False)
        return
    table = Table("entry", "kind", "task", "algo", "alpha", "size", "created", title=escape(str(reg.root)))
    for r in rows:
        alpha = r.get("alpha")
        table.add_row(*map(escape, (
            r["ref"], str(r.get("kind") or "?"), str(r.get("task") or ""), str(r.get("algo") or ""),
            "" if alpha is None else f"{alpha:g}", _size(r["size_bytes"]),
            str(r.get("created") or r.get("error", "")),
        )))
    out_console.print(table)


@registry_app.command("show")
@_errors
def show_cmd(
    ref: Annotated[str, typer.Argument(metavar="NAME", help="Entry: name (latest) or name@version.")],
    as_json: Annotated[bool, typer.Option("--json", help=(
        "Print the whole card as JSON (plus its path; strict: an unbounded space's +-inf limits are null)."))] = False,
    registry: RegistryOpt = None,
):
    """Show an entry's card (a summary, or the whole card with --json)."""
    reg = _registry(registry)
    card = reg.show(ref)
    path = reg.resolve(ref)
    if as_json:
        from composable_sql.storage.policy_folder import strict_json
        typer.echo(strict_json({**card, "path": str(path)}))
        return
    table = Table("field", "value", title=escape(f"{card['name']}@{card['version']}"),
                  show_header=False)
    table.add_row("path", escape(str(path)))
    for key in ("kind", "task", "algo", "reward_terms", "alpha", "gamma", "seed", "train_steps", "prefill", "parents",
                "policy_class", "networks", "metrics", "command", "created"):
        if card.get(key) not in (None, [], {}):
            value = card[key]
            if isinstance(value, dict):
                value = ", ".join(f"{k}: {_short(v)}" for k, v in value.items())
            table.add_row(key, escape(_short(value)))
    for key in ("observation_space", "action_space"):
        space = card.get(key) or {}
        table.add_row(key, escape(f"{space.get('type')} {space.get('shape', space.get('n'))}"))
    table.add_row("git commit", str((card.get("code_version") or {}).get("git_commit")))
    for fname, digest in (card.get("files") or {}).items():
        f = path / fname
        size = _size(f.stat().st_size) if f.is_file() else "MISSING"
        table.add_row(escape(fname), f"{size}  sha256 {digest[:16]}...")
    out_console.print(table)


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


@registry_app.command("verify")
@_errors
def verify_cmd(
    ref: Annotated[
        str | None, typer.Argument(metavar="[NAME]", help="Entry (name: all versions; name@v: one); default all.")
    ] = None,
    registry: RegistryOpt = None,
):
    """Check schema, payload hashes and weights of entries; exit 1 if any fails."""
    reg = _registry(registry)
    results = reg.verify(ref)
    if not results:
        out_console.print(f"no entries in {reg.root}", markup=False, highlight=False)
        return
    for r, ok, msg in results:
        if ok:
            out_console.print(f"[green]ok[/green]    {escape(str(r))}", highlight=False)
        else:
            out_console.print(f"[red]FAIL[/red]  {escape(str(r))}: {escape(str(msg))}", highlight=False, soft_wrap=True)
    bad = sum(not ok for _, ok, _ in results)
    if bad:
        raise CsqlError(f"{bad} of {len(results)} entries failed verification in {reg.root}")


@registry_app.command("rm")
@_errors
def rm_cmd(
    ref: Annotated[str, typer.Argument(metavar="NAME@VERSION", help="The one version to delete.")],
    registry: RegistryOpt = None,
):
    """Delete one version of an entry (a bare name is refused)."""
    entry = _registry(registry).remove(ref)
    out_console.print(f"removed {entry.ref} ({entry.path})", markup=False, highlight=False)


@registry_app.command("export")
@_errors
def export_cmd(
    ref: Annotated[str, typer.Argument(metavar="NAME", help="Entry: name (latest) or name@version.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The .pt file to write.")],
    overwrite: Annotated[bool, typer.Option(help="Replace an existing file.")] = False,
    registry: RegistryOpt = None,
):
    """Write an entry as one .pt file (plain tensors and strings; torch.load(weights_only=True))."""
    from composable_sql.storage.paths import check_writable

    reg = _registry(registry)
    card = reg.show(ref)
    if output.is_dir():
        raise CsqlError(f"-o {output} is a folder; give a .pt file name")
    check_writable(output, "-o")
    path = reg.export(ref, output, overwrite=overwrite)
    out_console.print(f"wrote {path} ({card['name']}@{card['version']}, {_size(path.stat().st_size)})",
                      markup=False, highlight=False)


@registry_app.command("import")
@_errors
def import_cmd(
    file: Annotated[Path, typer.Argument(metavar="FILE.pt", help="A .pt written by `csql registry export`.")],
    name: Annotated[str | None, typer.Option(help="Entry name (default: the name it was exported under).")] = None,
    registry: RegistryOpt = None,
):
    """Add a .pt export as a new entry (checked in full first; pickled objects are refused)."""
    if name is not None and not name.strip():
        raise CsqlError("--name must not be empty")
    entry = _registry(registry, write=True).import_(file, name=name)
    out_console.print(f"imported {escape(str(file))} as [bold]{escape(entry.ref)}[/bold] ({escape(str(entry.path))})",
                      highlight=False)
