"""Command line: parses options, shows progress, words errors. The work lives in the library.

Each command calls one library function (``idnrefine.pipeline``, ``idnrefine.fusion`` ...) and
passes it a progress callback; nothing below this module prints.
"""

from __future__ import annotations

import sys
import traceback

import click

from idnrefine import __version__
from idnrefine.errors import IdnError


class _Group(click.Group):
    """Turns :class:`IdnError` (and bad input in general) into one line and exit code 2."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except IdnError as exc:
            if ctx.obj and ctx.obj.get("debug"):
                traceback.print_exc()
            click.echo(f"error: {exc}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted: finished outputs are kept; rerun to resume", err=True)
            ctx.exit(130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="idnrefine")
@click.option("--debug", is_flag=True, help="Show tracebacks for errors.")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """Complete, planar-consistent depth and normal maps from noisy multi-view stereo."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
