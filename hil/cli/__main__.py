"""``python -m hil.cli ...``: the ``hil`` command."""
from hil.cli.main import main

raise SystemExit(main())
