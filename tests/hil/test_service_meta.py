"""The run's metadata names the versions that made it (MCAP metadata ``run``)."""
import importlib.metadata

from hil.config import embedded_default
from hil.controller import build_model
from hil.service import run_meta


def test_run_metadata_records_the_installed_versions():
    cfg = embedded_default()
    run = run_meta(cfg, build_model(cfg))["run"]
    assert run["zenoh"] == importlib.metadata.version("eclipse-zenoh")
    assert run["mcap"] == importlib.metadata.version("mcap")
    assert run["python-can"] == importlib.metadata.version("python-can")
