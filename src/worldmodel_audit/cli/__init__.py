"""The `wmaudit` command line: one module per subcommand, `app` parses and dispatches."""

from worldmodel_audit.cli.app import main

__all__ = ["main"]
