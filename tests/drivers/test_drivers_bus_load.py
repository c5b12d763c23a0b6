"""The bus budget: worst-case frame bits, load, the 70 % limit, and ``hil analyze bus-load``."""
import argparse
import json
from pathlib import Path

import pytest

from drivers.bus_load import (
    bus_load,
    check_bus_load,
    classic_frame_bits,
    fd_frame_bits,
    frame_time_s,
)
from hil.cli.bus_load import register
from hil.errors import BusLoadError

EXAMPLES = Path(__file__).resolve().parent.parent.parent / "examples" / "bus-load"


def test_classic_worst_case_bits():
    assert classic_frame_bits(8) == 135  # the figure the design quotes
    assert classic_frame_bits(0) == 34 + 13 + 33 // 4 == 55
    assert classic_frame_bits(4) == 95 and classic_frame_bits(2) == 75
    assert classic_frame_bits(8, extended=True) == 54 + 64 + 13 + (54 + 64 - 1) // 4 == 160
    with pytest.raises(ValueError, match="0..8"):
        classic_frame_bits(9)


def test_fd_worst_case_bits():
    # 64 bytes: 17 + 4 stuff + 13 nominal; 1 + 4 + 512 + (133 - 4) + 4 + 21 + 7 at the data rate.
    assert fd_frame_bits(64) == (34, 678)
    assert fd_frame_bits(16) == (34, 1 + 4 + 128 + (149 // 4 - 4) + 4 + 17 + 6)
    # 4 more bytes: 32 data bits, 8 more stuff bits, CRC-21 instead of CRC-17 and one more fixed stuff bit.
    assert fd_frame_bits(20)[1] - fd_frame_bits(16)[1] == 32 + 8 + 4 + 1
    assert frame_time_s(64, True, 1_000_000, 5_000_000) == pytest.approx(34e-6 + 678 / 5e6)
    assert frame_time_s(8, False, 500_000) == pytest.approx(270e-6)
    with pytest.raises(ValueError, match="CAN FD frame"):
        fd_frame_bits(10)


def test_seven_joints_with_ft_at_1khz_refused_on_classic_accepted_on_fd():
    classic = bus_load(7, 1000.0, ft=True, bitrate=1_000_000)
    assert classic.frames_per_cycle == 17  # SYNC, 7 states, 2 F/T, 7 torques
    assert classic.load_percent == pytest.approx(196.2, abs=0.1) and not classic.fits
    with pytest.raises(BusLoadError, match=r"196 % of classic CAN 1 Mbit/s.*use CAN FD"):
        check_bus_load(classic)
    fd = bus_load(7, 1000.0, ft=True, bitrate=1_000_000, fd=True, data_bitrate=5_000_000)
    assert fd.frames_per_cycle == 4 and fd.fits and fd.load_percent == pytest.approx(42.9, abs=0.1)
    check_bus_load(fd)
    # The figures add up: bits and time of every frame.
    assert fd.bits_per_cycle == pytest.approx(sum(f.per_cycle * (f.nominal_bits + f.data_bits) for f in fd.frames))
    assert fd.bus_time_per_cycle_us == pytest.approx(sum(f.per_cycle * f.time_us for f in fd.frames))


def test_limit_is_inclusive_and_rate_scales_the_load():
    # Without heartbeats (which come per time, not per cycle) the load is proportional to the rate.
    a = bus_load(2, 500.0, ft=False, bitrate=1_000_000, heartbeat_period_s=0)
    b = bus_load(2, 1000.0, ft=False, bitrate=1_000_000, heartbeat_period_s=0)
    assert b.load_percent == pytest.approx(2 * a.load_percent) and b.heartbeat_frames_per_cycle == 0
    exact = bus_load(2, 1000.0, ft=False, bitrate=1_000_000, heartbeat_period_s=0,
                     limit_percent=b.load_percent)
    assert exact.fits
    with pytest.raises(ValueError, match="data_bitrate"):
        bus_load(2, 1000.0, ft=True, bitrate=1_000_000, fd=True, data_bitrate=500_000)


def run_cli(argv, capsys):
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="analysis"))
    args = p.parse_args(["bus-load", *argv])
    code = args.func(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_json_from_flags(capsys):
    code, out, _ = run_cli(["--joints", "7", "--rate", "1000", "--ft", "--bitrate", "1000000", "--json"], capsys)
    d = json.loads(out)
    assert code == 1 and d["fits"] is False and d["frames_per_cycle"] == 17
    assert d["bits_per_cycle"] == pytest.approx(1961.7, abs=0.1) and d["load_percent"] > 190
    code, out, _ = run_cli(["--joints", "7", "--rate", "1000", "--ft", "--bitrate", "1000000", "--fd",
                            "--data-bitrate", "5000000", "--json"], capsys)
    d = json.loads(out)
    assert code == 0 and d["fits"] is True and d["frames_per_cycle"] == 4 and d["data_bitrate"] == 5_000_000
    assert {f["name"] for f in d["frames"]} >= {"SYNC", "STATE_FD", "FT_FD", "TORQUE_FD"}


def test_cli_example_configs(capsys):
    code, out, _ = run_cli(["--config", str(EXAMPLES / "arm7-classic.toml"), "--json"], capsys)
    d = json.loads(out)
    assert code == 1 and not d["fits"] and d["n_joints"] == 7 and d["fd"] is False
    code, out, _ = run_cli(["--config", str(EXAMPLES / "arm7-fd.toml"), "--json"], capsys)
    d = json.loads(out)
    assert code == 0 and d["fits"] and d["fd"] is True and d["load_percent"] < 70
    code, out, _ = run_cli(["--config", str(EXAMPLES / "arm7-fd.toml")], capsys)
    assert code == 0 and "fits" in out and "STATE_FD" in out


def test_cli_bad_input_names_the_problem(capsys):
    code, _, err = run_cli(["--joints", "7", "--rate", "1000"], capsys)
    assert code == 2 and "--bitrate" in err
    code, _, err = run_cli(["--config", "x.toml", "--joints", "3"], capsys)
    assert code == 2 and "drop --joints" in err
    code, _, err = run_cli(["--joints", "9", "--rate", "1000", "--bitrate", "1000000"], capsys)
    assert code == 2 and "1..7" in err
    code, _, err = run_cli(["--joints", "2", "--rate", "1000", "--bitrate", "1000000", "--data-bitrate", "5"], capsys)
    assert code == 2 and "add --fd" in err
    code, _, err = run_cli(["--config", "/nonexistent/cfg.toml"], capsys)
    assert code == 2 and "cannot read config file" in err


def test_cli_drive_protocols_name_the_buses_a_7_dof_arm_needs(capsys):
    """7 joints at 1 kHz on classic 1 Mbit/s: neither MIT nor ODrive fits one bus; ODrive fits on
    3 (3 + 2 + 2); MIT with 8-byte replies needs 4 (3 joints on one bus are 81 %)."""
    base = ["--joints", "7", "--rate", "1000", "--bitrate", "1000000", "--json"]
    code, out, _ = run_cli(["--protocol", "mit", *base], capsys)
    d = json.loads(out)
    assert code == 1 and not d["fits"] and d["buses"] == 1 and d["buses_needed"] == 4 and d["protocol"] == "mit"
    code, out, _ = run_cli(["--protocol", "mit", "--buses", "3", *base], capsys)
    d = json.loads(out)
    assert code == 1 and d["joints_per_bus"] == [3, 2, 2] and d["load_percent"] > 70
    code, out, _ = run_cli(["--protocol", "mit", "--buses", "4", *base], capsys)
    d = json.loads(out)
    assert code == 0 and d["fits"] and d["joints_per_bus"] == [2, 2, 2, 1]
    code, out, _ = run_cli(["--protocol", "odrive", "--buses", "3", *base], capsys)
    d = json.loads(out)
    assert code == 0 and d["fits"] and d["buses_needed"] == 3
    code, out, _ = run_cli(["--protocol", "odrive", "--joints", "7", "--rate", "1000", "--bitrate", "1000000"], capsys)
    assert code == 1 and "DOES NOT FIT" in out and "buses needed    3" in out


def test_cli_drive_protocols_refuse_what_they_do_not_cost(capsys):
    code, _, err = run_cli(["--buses", "2", "--joints", "2", "--rate", "1000", "--bitrate", "1000000"], capsys)
    assert code == 2 and "hil-arm protocol runs on one bus" in err
    code, _, err = run_cli(["--protocol", "mit", "--ft", "--joints", "2", "--rate", "1000", "--bitrate", "1000000"],
                           capsys)
    assert code == 2 and "drop --ft" in err
    code, _, err = run_cli(["--protocol", "odrive", "--joints", "2", "--buses", "3", "--rate", "1000",
                            "--bitrate", "1000000"], capsys)
    assert code == 2 and "--buses 3 is more than --joints 2" in err
    code, _, err = run_cli(["--protocol", "mit", "--joints", "2"], capsys)
    assert code == 2 and "needs --rate, --bitrate" in err
