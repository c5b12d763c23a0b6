#!/bin/sh
# The vcan integration layer (DESIGN.md §7): see tests/vcan/run.py. Arguments after `--` go to pytest.
#   tests/vcan/run.sh [--mode auto|host|uml] [--timeout S] [--keep] [-- PYTEST_ARGS...]
here="$(cd "$(dirname "$0")" && pwd)"
py="$here/../../.venv/bin/python"
[ -x "$py" ] || py=python3
exec "$py" "$here/run.py" "$@"
