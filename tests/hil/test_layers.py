"""Which package may import which: the service (hil) uses the others; none of them imports hil
but for its exception tree, hil.errors, which imports nothing.

    control     → hil.errors (pure: no bus, clock, Zenoh or MCAP)
    drivers     → hil.errors
    sim_target  → drivers, control, hil.errors
    logs        → drivers, control, hil.errors
    hil         → all of them

One documented exception: ``logs.synthetic.run_meta`` (a fixture of the tests and of
``hil.bench.recording``) reads the service's embedded default config, importing ``hil.config``
inside the function. docs/architecture.md ("Dependencies between the packages") says the same.
A second: ``sim_target.cli``'s ``hil sim --protocol mit|odrive --config FILE`` (the command line,
this layer's edge) reads the service's config and builds its arm (``hil.config``,
``hil.controller.build_model``) inside its functions; the drive server gets plain values.
"""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BELOW_THE_SERVICE = ("control", "drivers", "sim_target", "logs")
# (file, module imported) pairs allowed against the rules above: inside a function only.
EXCEPTIONS = {("logs/synthetic.py", "hil.config"),
              # hil sim --protocol mit|odrive --config FILE: the command line reads the config
              ("sim_target/cli.py", "hil.config"), ("sim_target/cli.py", "hil.controller")}
# What of the service every package may import: its exception tree (which imports nothing).
ALLOWED = {"hil", "hil.errors"}
SERVICE_LOADED = ("print(' '.join(sorted(m for m in sys.modules if (m == 'hil' or m.startswith('hil.')) "
                  f"and m not in {sorted(ALLOWED)!r})))")


def _modules(package: str) -> list[str]:
    return sorted(f"{package}.{p.stem}" for p in (ROOT / package).glob("*.py") if p.stem != "__init__")


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(module imported, at module level?) for every import statement in the file."""
    tree = ast.parse(path.read_text(), str(path))
    top = {id(node) for node in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            out.append((node.module, id(node) in top))
    return out


def _is(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _imported_in_fresh_interpreter(module: str) -> list[str]:
    code = f"import sys, {module}; " + SERVICE_LOADED
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    return p.stdout.split()


@pytest.mark.parametrize("module", _modules("logs"))
def test_importing_a_logs_module_imports_nothing_of_the_service(module):
    assert _imported_in_fresh_interpreter(module) == [], f"importing {module} imports the service"


@pytest.mark.parametrize("package", ["control", "drivers", "sim_target"])
def test_importing_the_lower_packages_imports_nothing_of_the_service(package):
    code = f"import sys; [__import__(m) for m in {_modules(package)!r}]; " + SERVICE_LOADED
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == [], f"importing {package} imports the service"


def test_no_module_below_the_service_imports_it_even_inside_a_function():
    found = set()
    for package in BELOW_THE_SERVICE:
        for path in sorted((ROOT / package).glob("*.py")):
            for module, top_level in _imports(path):
                if _is(module, "hil") and module not in ALLOWED:
                    rel = str(path.relative_to(ROOT))
                    found.add((rel, module))
                    assert not top_level, f"{rel} imports {module} at module level"
    assert found == EXCEPTIONS


def test_control_stays_pure():
    """control imports none of the project's I/O packages (bus, recorder, sim, service)."""
    for path in sorted((ROOT / "control").glob("*.py")):
        bad = [m for m, _top in _imports(path) if m not in ALLOWED
               and any(_is(m, p) for p in ("hil", "drivers", "logs", "sim_target"))]
        assert bad == [], f"{path.name} imports {bad}"


def test_control_reads_no_clock():
    """control imports no clock module (the laws' timing is hil/bench/law.py's, outside control)."""
    for path in sorted((ROOT / "control").glob("*.py")):
        clocks = [m for m, _top in _imports(path) if m in ("time", "datetime")]
        assert clocks == [], f"{path.name} imports {clocks}"


def test_the_scan_sees_imports_at_both_levels(tmp_path):
    """The static check itself: module-level and function-level imports are both found."""
    f = tmp_path / "m.py"
    f.write_text("import hil.config\nfrom logs.reader import LogFile\n\ndef g():\n    from hil import errors\n")
    assert _imports(f) == [("hil.config", True), ("logs.reader", True), ("hil", False)]
