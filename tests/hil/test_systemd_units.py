"""The shipped systemd units: the template hil@.service, one arm an instance, as systemd reads it."""
import configparser
import shutil
import subprocess
import sys
from pathlib import Path

from hil import rt

UNITS = Path(__file__).resolve().parents[2] / "hil" / "systemd"


def read_unit(path: Path) -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(path)
    return unit


def test_the_template_runs_one_config_an_arm_and_claims_cpus_in_the_run_dir():
    unit = read_unit(UNITS / "hil@.service")
    service = unit["Service"]
    assert service["Type"] == "notify"
    assert service["ExecStart"] == "/opt/hil/.venv/bin/hil run --config /etc/hil/%i.toml"
    assert unit["Unit"]["ConditionPathExists"] == "/etc/hil/%i.toml"
    # the CPU claims' directory: shared by the arms, kept while any runs, where hil.rt looks
    assert service["RuntimeDirectory"] == "hil" and service["RuntimeDirectoryPreserve"] == "yes"
    assert service["Environment"] == f"{rt.RUN_DIR_ENV}={rt.DEFAULT_RUN_DIR}"
    assert service["WorkingDirectory"] == "/var/lib/hil/%i" and service["StateDirectory"] == "hil/%i"
    assert service["RestartPreventExitStatus"] == "2"  # hil.daemon's EXIT_CONFIG


def test_a_stop_signals_the_daemon_alone_which_closes_its_helper_processes():
    """KillMode=mixed: systemd's SIGTERM goes to the daemon only; the MCAP writer, the operator
    link and the live view are closed by it, after the loop's shut-down (the writer, signalled
    with it, lost the run's last records)."""
    for name in ("hil.service", "hil@.service"):
        service = read_unit(UNITS / name)["Service"]
        assert service["KillMode"] == "mixed" and service["KillSignal"] == "SIGTERM", name


def test_systemd_accepts_an_instance_of_the_template(tmp_path):
    analyze = shutil.which("systemd-analyze")
    assert analyze, "systemd-analyze is not installed (apt-get install systemd)"
    hil = Path(sys.executable).with_name("hil")
    text = (UNITS / "hil@.service").read_text().replace("/opt/hil/.venv/bin/hil", str(hil))
    (tmp_path / "hil@.service").write_text(text)
    p = subprocess.run([analyze, "verify", str(tmp_path / "hil@left.service")], capture_output=True, text=True,
                       timeout=240)
    assert p.returncode == 0 and not p.stderr.strip(), p.stderr
