"""Recording every cycle to MCAP without blocking the loop, and reading, replaying logs.

The service (``hil``) uses this package; this package never imports the service
(docs/architecture.md, "Dependencies between the packages"; ``tests/hil/test_layers.py``): its
errors come from :mod:`hil.errors` (the one module of ``hil`` it imports: the exception tree,
which imports nothing), the bits it reads from the cycle record are defined in
:mod:`logs.schema`, and what needs the service's own code (``hil replay --verify`` and ``--to-zenoh``) is in
:mod:`hil.replay`. The one exception is ``logs.synthetic.run_meta``, a test and benchmark
fixture that records the service's embedded default config.
"""
