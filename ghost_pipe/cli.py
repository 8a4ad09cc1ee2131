"""The ghost-pipe command line: thin wrappers that parse, call and print.

Expected problems (bad input files, bad configuration) are raised as `click.UsageError` /
`click.ClickException` with a one-line message; click turns them into exit code 2 / 1 without a traceback.
"""

from __future__ import annotations

import click


@click.group()
@click.version_option(package_name="ghost-pipe")
def main() -> None:
    """Reconstruct 3D scenes from long videos with StreamVGGT and a bounded (GHOST) KV cache."""
