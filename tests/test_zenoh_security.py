"""Zenoh security is Zenoh's own, passed through [zenoh] config_file: user/password on loopback."""
import json

import pytest
import zenoh

from hil.client import HilClient
from hil.errors import ConfigError, HilError
from hil.zenoh_io import free_tcp_port, session_config


def _write(path, text):
    path.write_text(text)
    return str(path)


@pytest.fixture
def secured(tmp_path):
    port = free_tcp_port()
    users = _write(tmp_path / "users.txt", "operator:secret\n")
    server_cfg = _write(tmp_path / "server.json5", json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "robot", "password": "robotpw", "dictionary_file": users}}}}))
    server = zenoh.open(session_config(listen=(f"tcp/127.0.0.1:{port}",), config_file=server_cfg))
    # A command queryable that answers as the controller would (test stand-in for the loop).
    q = server.declare_queryable("hil/arm1/cmd", lambda query: query.reply(query.key_expr, b'{"ok": true}'))
    yield port, tmp_path
    q.undeclare()
    server.close()


def test_right_credentials_get_a_reply(secured):
    port, tmp = secured
    good = _write(tmp / "good.json5", json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "operator", "password": "secret"}}}}))
    with HilClient("arm1", (f"tcp/127.0.0.1:{port}",), config_file=good) as client:
        assert client.command("status", timeout_s=3.0) == {"ok": True}


def test_wrong_credentials_get_nothing(secured):
    port, tmp = secured
    bad = _write(tmp / "bad.json5", json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "operator", "password": "guess"}}}}))
    with HilClient("arm1", (f"tcp/127.0.0.1:{port}",), config_file=bad) as client:
        with pytest.raises(HilError, match="no reply"):
            client.command("status", timeout_s=1.0)


def test_a_config_file_cannot_turn_scouting_back_on(tmp_path):
    loud = _write(tmp_path / "loud.json5", json.dumps({"scouting": {"multicast": {"enabled": True},
                                                                     "gossip": {"enabled": True}}}))
    conf = session_config(connect=("tcp/127.0.0.1:1",), config_file=loud)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False


def test_unusable_config_file_is_named(tmp_path):
    broken = _write(tmp_path / "broken.json5", "{ this is not json5")
    with pytest.raises(ConfigError, match="broken.json5.*not a usable Zenoh config"):
        session_config(config_file=broken)
