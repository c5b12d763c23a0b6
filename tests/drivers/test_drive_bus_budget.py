"""The bus budget per protocol and per bus (PROTOCOLS.md §0): 7 joints at 1 kHz do not fit one
classic 1 Mbit/s bus with MIT mode or ODrive; spread over buses, each bus has its own budget."""
import pytest

from drivers.bus_load import check_bus_load, classic_frame_bits, slots_load
from drivers.joints import by_bus, joints_from_list
from drivers.mit import MitProtocol, mit_slots
from drivers.odrive import OdriveProtocol, odrive_slots
from hil.errors import BusLoadError

RATE, BITRATE = 1000.0, 1_000_000


def test_protocols_md_per_joint_figures():
    # MIT: 8 B command + 6 B (Katz) or 8 B reply; ODrive: 4 B torque + 8 B estimates
    assert classic_frame_bits(8) + classic_frame_bits(6) == 250
    assert classic_frame_bits(8) + classic_frame_bits(8) == 270
    assert classic_frame_bits(4) + classic_frame_bits(8) == 230
    assert slots_load(mit_slots(7, 6), 7, RATE, BITRATE, "mit").load_percent == pytest.approx(175.0)
    assert slots_load(mit_slots(7, 8), 7, RATE, BITRATE, "mit").load_percent == pytest.approx(189.0)
    od7 = slots_load(odrive_slots(7, RATE), 7, RATE, BITRATE, "odrive")
    assert od7.load_percent == pytest.approx(161.0 + 7 * 0.135)  # + heartbeats: 135 bits every 100 cycles
    assert od7.frames_per_cycle == 14 and od7.heartbeat_frames_per_cycle == pytest.approx(0.07)


@pytest.mark.parametrize("protocol, slots", [("mit", mit_slots(7, 6)), ("mit", mit_slots(7, 8)),
                                             ("odrive", odrive_slots(7, RATE))])
def test_seven_joints_at_1khz_do_not_fit_one_classic_bus(protocol, slots):
    load = slots_load(slots, 7, RATE, BITRATE, protocol)
    assert not load.fits
    with pytest.raises(BusLoadError, match=rf"{protocol} bus load \d+ % .* spread the {protocol} joints over more buses"):
        check_bus_load(load)


def test_odrive_fits_on_three_buses_mit_needs_four_at_1khz_under_70_percent():
    # 3 + 2 + 2 joints: ODrive 69.4 % on the 3-joint bus fits under 70 %
    for n in (3, 2, 2):
        check_bus_load(slots_load(odrive_slots(n, RATE), n, RATE, BITRATE, "odrive"))
    # MIT, worst-case stuffing: 3 joints are 75 % (Katz 6 B replies) or 81 % (8 B), over 70 %;
    # PROTOCOLS.md's "3 joints per bus" is at an 80 % target. 2 + 2 + 2 + 1 fits.
    assert slots_load(mit_slots(3, 6), 3, RATE, BITRATE, "mit").load_percent == pytest.approx(75.0)
    assert not slots_load(mit_slots(3, 8), 3, RATE, BITRATE, "mit").fits
    for n in (2, 2, 2, 1):
        check_bus_load(slots_load(mit_slots(n, 8), n, RATE, BITRATE, "mit"))
    # three MIT buses fit at a lower rate: 3 joints of 8 B replies at 860 Hz
    assert slots_load(mit_slots(3, 8), 3, 860.0, BITRATE, "mit").fits


def test_an_openarm_layout_is_budgeted_per_bus():
    tables = []
    models = ["DM8009", "DM8009", "DM4340", "DM4340", "DM4310", "DM4310", "DM4310"]
    for k, model in enumerate(models):
        tables.append({"name": f"J{k + 1}", "channel": f"can{k // 2}", "protocol": "mit", "variant": "damiao",
                       "command_id": k + 1, "reply_id": 0x11 + k, "model": model})
    groups = by_bus(joints_from_list(tables))
    assert sorted(ch for ch, _ in groups) == ["can0", "can1", "can2", "can3"]
    for (ch, _), joints in groups.items():
        load = slots_load(MitProtocol(joints).cycle_slots(RATE), len(joints), RATE, BITRATE, "mit")
        assert load.fits and load.frames_per_cycle == 2 * len(joints)
    od = [{"name": f"A{k}", "channel": "can0", "protocol": "odrive", "command_id": k} for k in range(3)]
    (joints,) = by_bus(joints_from_list(od)).values()
    assert slots_load(OdriveProtocol(joints).cycle_slots(RATE), 3, RATE, BITRATE, "odrive").fits
