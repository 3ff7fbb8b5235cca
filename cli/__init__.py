"""The ``csql`` command line (Typer app in ``main``; commands grouped by module).

Every command imports the library inside its function, when it runs: ``csql --help``, a typo'd command and a bad
flag answer without loading torch or a simulator. That is the one reason for the function-level imports in ``cli/``.
"""

from pathlib import Path
from typing import Annotated

import typer

REGISTRY_HELP = "Registry root for a name or name@v (default: $CSQL_REGISTRY, else the policies/ store)."
ROOT_HELP = "Registry root (default: $CSQL_REGISTRY, else the policies/ store)."


def registry_path(text: str) -> Path:
    """--registry DIR as given: an empty string is refused (Path('') would silently be the current folder)."""
    if not text.strip():
        raise typer.BadParameter("an empty path; give a folder (--registry . for the current one)")
    return Path(text)


RegistryLookupOpt = Annotated[Path | None, typer.Option("--registry", help=REGISTRY_HELP, parser=registry_path)]
"""--registry where a name is looked up (eval, plot, rollout)."""
RegistryOpt = Annotated[Path | None, typer.Option("--registry", help=ROOT_HELP, parser=registry_path)]
"""--registry that entries are listed in or written to (registry, train, compose, finetune)."""
