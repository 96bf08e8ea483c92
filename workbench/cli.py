"""The `workbench` command line. Turns flags into configs and calls library functions; no logic.

Each command imports its library lazily, so `workbench --help` stays fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from workbench import __version__
from workbench.errors import WorkbenchError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="AMDNet motion detection over MCAP LiDAR logs.")
import_app = typer.Typer(no_args_is_help=True, help="Convert datasets into MCAP logs.")
app.add_typer(import_app, name="import")


def _fail(err: Exception) -> None:
    typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


@app.callback()
def _main(version: bool = typer.Option(False, "--version", help="Print the version and exit.")):
    if version:
        typer.echo(__version__)
        raise typer.Exit()


# Commands are added below, one function each.


def main() -> None:  # pragma: no cover
    try:
        app()
    except WorkbenchError as e:
        _fail(e)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
