"""The ``csql`` command line (Typer app in ``main``; commands grouped by module)."""

REGISTRY_HELP = "Registry root for a name or name@v (default: $CSQL_REGISTRY, else the policies/ store)."
