"""Per-joint configuration: parsing with errors that name the key, units converted once."""
import math

import pytest

from drivers.joints import by_bus, joint_from_dict, joints_from_list
from drivers.motor_models import MOTOR_MODELS, MitRanges
from hil.errors import ConfigError

DM = {"name": "J1", "channel": "can0", "protocol": "mit", "variant": "damiao", "command_id": 1,
      "reply_id": 0x11, "model": "DM8009"}


def test_a_damiao_joint_takes_its_model_ranges_and_overrides():
    j = joint_from_dict(DM)
    assert j.ranges == MitRanges(12.5, 45.0, 54.0, 500.0, 5.0) and j.reply_id == 0x11 and j.reports == "output"
    j = joint_from_dict({**DM, "t_max": 40})
    assert j.ranges.t_max == 40.0 and j.ranges.v_max == 45.0


def test_odrive_defaults_motor_side_and_a_streamed_age():
    j = joint_from_dict({"name": "A", "channel": "can1", "protocol": "odrive", "command_id": 3, "gear_ratio": 9})
    assert (j.variant, j.reports, j.ranges, j.reply_id) == ("0.6", "motor", None, None)
    assert j.max_age_s > 0


@pytest.mark.parametrize("change, match", [
    ({"protocol": "canopen"}, r"protocol = 'canopen': allowed are \['hil-arm', 'mit', 'odrive', 'cia402', 'moteus'\]"),
    ({"variant": "robstride"}, r"variant = 'robstride': allowed are \['katz', 'ak', 'damiao'\]"),
    ({"direction": 0}, r"direction = 0: allowed are 1 and -1"),
    ({"reply_id": 0}, r"reply_id = 0: must be an integer in 1\.\.2046"),
    ({"reply_id": 1}, r"reply_id = 0x1: must differ from command_id"),
    ({"command_id": 0x7FF}, r"command_id = 2047: must be an integer in 1\.\.2046"),
    ({"model": "DM9999"}, r"motor model 'DM9999' is not in the table; known models are"),
    ({"model": "AK80-9"}, r"model = 'AK80-9' is a ak motor; variant is 'damiao'"),
    ({"gear_ratio": 0}, r"gear_ratio = 0: must be > 0"),
    ({"reports": "both"}, r"reports = 'both': allowed are \['output', 'motor'\]"),
    ({"kp": 3}, r"unknown keys \['kp'\]; allowed are"),
    ({"t_max": float("nan")}, r"t_max = nan: must be a finite number"),
])
def test_bad_keys_are_named_with_what_is_allowed(change, match):
    with pytest.raises(ConfigError, match=match):
        joint_from_dict({**DM, **change})


def test_required_keys_and_ranges_without_a_model():
    for key in ("name", "channel", "protocol", "command_id"):
        with pytest.raises(ConfigError, match=rf"{key} is required"):
            joint_from_dict({k: v for k, v in DM.items() if k != key})
    with pytest.raises(ConfigError, match=r"variant is required for protocol 'mit': one of \['katz', 'ak', 'damiao'\]"):
        joint_from_dict({k: v for k, v in DM.items() if k != "variant"})
    with pytest.raises(ConfigError, match=r"reply_id is required for DaMiao"):
        joint_from_dict({k: v for k, v in DM.items() if k != "reply_id"})
    with pytest.raises(ConfigError, match=r"p_max: give a model"):
        joint_from_dict({k: v for k, v in DM.items() if k != "model"})
    j = joint_from_dict({**{k: v for k, v in DM.items() if k != "model"}, "p_max": 12.5, "v_max": 30, "t_max": 10})
    assert j.ranges == MitRanges(12.5, 30.0, 10.0)
    with pytest.raises(ConfigError, match=r"MIT ranges apply to protocol 'mit' only"):
        joint_from_dict({"name": "A", "channel": "c", "protocol": "odrive", "command_id": 1, "t_max": 3})
    with pytest.raises(ConfigError, match=r"odrive drives reply on their own ids"):
        joint_from_dict({"name": "A", "channel": "c", "protocol": "odrive", "command_id": 1, "reply_id": 3})


def test_an_id_used_twice_on_one_bus_is_refused_and_joints_group_by_bus():
    j2 = {**DM, "name": "J2", "command_id": 2, "reply_id": 0x12}
    with pytest.raises(ConfigError, match=r"J2\)\.reply_id = 0x11 on can0 is already used by J1"):
        joints_from_list([DM, {**j2, "reply_id": 0x11}])
    with pytest.raises(ConfigError, match=r"two joints are named 'J1'"):
        joints_from_list([DM, {**j2, "name": "J1"}])
    joints = joints_from_list([DM, j2, {**DM, "name": "J3", "channel": "can1"}])
    groups = by_bus(joints)
    assert [j.name for j in groups[("can0", "mit")]] == ["J1", "J2"] and [j.name for j in groups[("can1", "mit")]] == ["J3"]


def test_units_are_converted_once_both_ways():
    j = joint_from_dict({"name": "A", "channel": "c", "protocol": "odrive", "command_id": 1, "gear_ratio": 10,
                         "direction": -1, "zero_offset_rad": 0.3})
    # motor side: q = d (p / g - offset); torque t_dev = d tau / g
    assert j.position_to_joint(13.0) == pytest.approx(-(1.3 - 0.3))
    assert j.position_to_device(j.position_to_joint(13.0)) == pytest.approx(13.0)
    assert j.velocity_to_joint(20.0) == pytest.approx(-2.0)
    assert j.torque_to_device(5.0) == pytest.approx(-0.5) and j.torque_to_joint(-0.5) == pytest.approx(5.0)
    out = joint_from_dict({**DM, "gear_ratio": 10})  # MIT reports at the output: the ratio is not applied
    assert out.position_to_joint(1.0) == 1.0 and out.torque_to_device(2.0) == 2.0


def test_the_model_table_is_consistent():
    for name, m in MOTOR_MODELS.items():
        assert m.name == name and m.family in ("katz", "ak", "damiao") and m.source
        r = m.ranges
        assert all(math.isfinite(x) and x > 0 for x in r)
