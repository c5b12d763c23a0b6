"""The ``hil`` command line (``hil = hil.cli:main``): :mod:`hil.cli.main` parses and dispatches,
:mod:`hil.cli.common` holds the exit codes, argument types and every command's help; a module a
group of commands (:mod:`~hil.cli.service`: demo, run, send; :mod:`~hil.cli.logs`: replay, logs,
identify; :mod:`~hil.cli.analyze` and :mod:`~hil.cli.bus_load`: analyze; ``hil sim`` is
:mod:`sim_target.cli`, ``hil bench`` :mod:`hil.bench`). docs/cli.md lists them all."""
from hil.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
