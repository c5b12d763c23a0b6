"""``python -m hil.bench``: ``hil bench`` without the rest of the ``hil`` command line."""
from hil.bench import main

raise SystemExit(main())
