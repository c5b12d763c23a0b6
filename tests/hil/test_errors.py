"""One exception root: every error class the project exports is a HilError, and each name means
one class (review: control had its own root and a second SetpointError)."""
import inspect
import subprocess
import sys

import pytest

import control
import control.errors
import hil.errors
from hil.errors import HilError

MODULES = [hil.errors, control.errors, control]


def _exception_classes(module) -> dict[str, type]:
    return {name: obj for name, obj in vars(module).items()
            if inspect.isclass(obj) and issubclass(obj, BaseException)}


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_every_exported_exception_derives_from_the_one_root(module):
    classes = _exception_classes(module)
    assert classes, f"{module.__name__} exports no exception class"
    for name, cls in classes.items():
        assert issubclass(cls, HilError), f"{module.__name__}.{name} does not derive from hil.errors.HilError"


def test_each_name_is_one_class_everywhere():
    by_name: dict[str, set] = {}
    for module in MODULES:
        for name, cls in _exception_classes(module).items():
            by_name.setdefault(name, set()).add(cls)
    assert {n: c for n, c in by_name.items() if len(c) > 1} == {}
    # control.errors re-exports its branch of the one tree, not copies of it.
    assert all(hil.errors.__dict__[n] is c for n, c in _exception_classes(control.errors).items())


def test_the_tree_in_the_docstring_names_every_class():
    doc = hil.errors.__doc__
    for name in _exception_classes(hil.errors):
        assert name in doc, f"{name} is missing from the tree in hil.errors' docstring"


def test_control_errors_are_caught_as_product_errors_and_stay_value_errors():
    """A law's refusal is a HilError (one except for the product) and, as before, a ValueError."""
    import numpy as np

    from control import Setpoint, inertia_shaping, planar_chain

    model = planar_chain([0.5, 0.4], [1.0, 1.0])
    sp = Setpoint(np.array([0.5, 0.3]), np.zeros(2), np.eye(2) * 100.0, np.eye(2) * 10.0, None)
    with pytest.raises(HilError, match="inertia shaping needs Setpoint.M") as info:
        inertia_shaping(model, np.array([0.3, 0.6]), np.zeros(2), sp, np.zeros(6))
    assert isinstance(info.value, control.UnusableSetpoint) and isinstance(info.value, ValueError)
    with pytest.raises(HilError, match="non-finite torque"):
        control.stiffness_damping(model, np.array([np.nan, 0.6]), np.zeros(2), sp)


def test_the_error_tree_imports_nothing():
    """hil.errors is importable by every layer because it imports no other module (hil/__init__
    only names the version)."""
    code = ("import sys; before = set(sys.modules); import hil.errors; "
            "new = sorted(set(sys.modules) - before - {'hil', 'hil.errors'}); print(new)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout
