"""Zenoh security is Zenoh's own, passed through [zenoh] config_file: user/password on loopback."""
import json
import time

import numpy as np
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


def test_poll_gives_every_waiting_setpoint_its_verdict_and_its_own_key():
    """ZenohLink.poll on loopback: nothing waiting is one empty list; then every sample, in
    order, validated, with the key it was put on (a put on a wildcard key reaches it too)."""
    import dataclasses
    import time

    from hil.config import embedded_default
    from hil.zenoh_io import ZenohLink

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = embedded_default()
    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, listen=(endpoint,), connect=()))
    server = ZenohLink(cfg, 2)
    server.open()
    other = zenoh.open(session_config(connect=(endpoint,)))
    try:
        assert server.poll() == []
        robot = cfg.robot.name
        pub = other.declare_publisher(f"hil/{robot}/setpoint")
        deadline = time.monotonic() + 60.0  # (bounds a failure only)
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        pub.put(b'{"x0": [0.5, 0.3]}')
        pub.put(b'{"x0": [1e400, 0]}')
        other.put(f"hil/{robot}/*", b'{"K": 100}')
        got = []
        while len(got) < 3 and time.monotonic() < deadline:
            got += server.poll()
            time.sleep(0.01)
        assert [m.source for m in got] == [f"hil/{robot}/setpoint"] * 2 + [f"hil/{robot}/*"]
        assert got[0].request is not None and list(got[0].request.x0) == [0.5, 0.3] and got[0].error is None
        assert got[1].request is None and "finite" in got[1].error and got[1].raw == '{"x0": [1e400, 0]}'
        assert got[2].request is not None and got[2].request.K[0, 0] == 100.0
        pub.undeclare()
    finally:
        other.close()
        server.close()


@pytest.mark.parametrize("raw,ok", [
    (b'{"x0": [0.5, 0.3]}', True), ('{"x0": [0.5, 0.3]}'.encode("utf-16"), True),
    ('{"x0": [0.5, 0.3]}'.encode("utf-16-le"), True), (b'\xef\xbb\xbf{"x0": [0.5, 0.3]}', True),
    (b'{"x0": [0.5, \xff]}', False), (b'{"law": "\xff"}', False),
])
def test_verdict_reads_every_encoding_json_reads(raw, ok):
    """The verdict parses plain UTF-8 from its text (one decode), and anything else from the bytes
    as json does (UTF-16/32, a BOM); bytes that are not text are refused, named as not JSON."""
    from hil.config import embedded_default
    from hil.zenoh_io import ZenohLink

    m = ZenohLink(embedded_default(), 2).verdict("hil/demo-arm/setpoint", raw)
    assert (m.request is not None) == ok and (m.error is None) == ok
    if ok:
        assert list(m.request.x0) == [0.5, 0.3]
    else:
        assert "not valid JSON" in m.error and "\ufffd" in m.raw


def test_the_shipped_access_control_lets_only_operators_command(embedded_cfg, tmp_path):
    """hil/configs/zenoh-acl.json5 on the running controller: an operator's setpoint and
    status are taken and answered; a logged-in viewer reads state but its setpoint is dropped
    and its command gets no reply, while its status read is answered; the loop runs on, unaffected."""
    import dataclasses
    import threading
    from importlib import resources

    from hil.service import Service

    users = _write(tmp_path / "users.txt", "operator:op-secret\nviewer:view-secret\n")
    shipped = resources.files("hil").joinpath("configs", "zenoh-acl.json5").read_text()
    assert '"/etc/hil/zenoh-users.txt"' in shipped
    acl = _write(tmp_path / "acl.json5", shipped.replace('"/etc/hil/zenoh-users.txt"', json.dumps(users)))
    cfg = dataclasses.replace(embedded_cfg, zenoh=dataclasses.replace(embedded_cfg.zenoh, config_file=acl))
    endpoint = cfg.zenoh.listen

    def login(user, password):
        path = _write(tmp_path / f"{user}.json5", json.dumps({"transport": {"auth": {"usrpwd": {
            "user": user, "password": password}}}}))
        return HilClient(cfg.robot.name, endpoint, config_file=path)

    service = Service(cfg, None)
    done = threading.Event()
    seen = {}

    def peers():
        try:
            with login("viewer", "view-secret") as viewer, login("operator", "op-secret") as operator:
                states = viewer.session.declare_subscriber(f"hil/{cfg.robot.name}/state", zenoh.handlers.RingChannel(8))
                seen["viewer_matched"] = viewer.wait_for_robot(1.0)
                viewer.stream({"x0": [0.30, 0.35]})
                try:
                    viewer.command("status", timeout_s=1.0)
                    seen["viewer_reply"] = True
                except HilError as exc:
                    seen["viewer_reply"] = str(exc)
                seen["viewer_status"] = viewer.status(timeout_s=60.0)  # a read: allowed to every user
                assert operator.wait_for_robot(60.0)
                operator.stream({"x0": [0.5, 0.35]})
                deadline = time.monotonic() + 60.0  # (this and the 60 s waits bound a failure only)
                status = operator.command("status", timeout_s=60.0)
                while status["setpoints_accepted"] < 1 and time.monotonic() < deadline:
                    status = operator.command("status", timeout_s=60.0)
                seen["operator_status"] = status
                seen["viewer_state"] = states.try_recv() is not None
                states.undeclare()
        finally:
            done.set()

    try:
        service.loop.startup()
        t = threading.Thread(target=peers)
        t.start()
        summary = service.loop.run(None, stop=done)
        t.join()
        service.loop.shutdown()
    finally:
        service.close()
    assert seen["viewer_matched"] is False  # the controller's subscriber is not declared to it
    assert seen["viewer_reply"].startswith("no reply on hil/demo-arm/cmd")
    assert seen["viewer_state"] is True
    assert seen["viewer_status"]["ok"] and seen["viewer_status"]["robot"] == cfg.robot.name
    st = seen["operator_status"]
    assert st["ok"] and st["setpoints_accepted"] == 1 and st["setpoints_rejected"] == 0
    # (schedule_slip aside: a stall of this machine past 80 ms is not the viewer's doing; see test_flood.py)
    assert set(st["latched_faults"]) <= {"schedule_slip"} and summary.loop_error is None
    assert summary.setpoints_accepted == 1
    np.testing.assert_array_equal(service.loop.smoother.target.x0, [0.5, 0.35])


def _openssl(*args, cwd):
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.fail("openssl is not installed: the TLS test makes its throwaway certificates with it "
                    "(apt-get install openssl)")
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _certificates(d, name="ca"):
    """A throwaway CA (``<name>.pem``) and, signed by it, a certificate for 127.0.0.1 (the robot)
    and one for an operator's machine: EC P-256, valid one day."""
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl("req", "-x509", *ec, "-keyout", f"{name}-key.pem", "-out", f"{name}.pem", "-days", "1",
             "-subj", f"/CN=hil test {name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    for leaf, san in (("robot", "IP:127.0.0.1"), ("operator", "DNS:operator.hil.test")):
        _openssl("req", "-new", *ec, "-keyout", f"{leaf}-key.pem", "-out", f"{leaf}.csr", "-subj", f"/CN={leaf}",
                 cwd=d)
        (d / f"{leaf}.ext").write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                                       "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
        _openssl("x509", "-req", "-in", f"{leaf}.csr", "-CA", f"{name}.pem", "-CAkey", f"{name}-key.pem",
                 "-CAcreateserial", "-days", "1", "-out", f"{leaf}.pem", "-extfile", f"{leaf}.ext", cwd=d)


def test_the_shipped_tls_file_is_the_access_control_file_with_tls():
    """zenoh-acl-tls.json5 is zenoh-acl.json5 plus transport.link.tls: the same login and rules,
    and keys Zenoh knows (a key it does not know would refuse the file)."""
    from importlib import resources

    configs = resources.files("hil").joinpath("configs")
    plain = zenoh.Config.from_json5(configs.joinpath("zenoh-acl.json5").read_text())
    tls = zenoh.Config.from_json5(configs.joinpath("zenoh-acl-tls.json5").read_text())
    for key in ("access_control", "transport/auth"):
        assert json.loads(tls.get_json(key)) == json.loads(plain.get_json(key)), key
    link = json.loads(tls.get_json("transport/link/tls"))
    assert link["enable_mtls"] is True and link["verify_name_on_connect"] is True
    assert {k for k, v in link.items() if v is not None} == {
        "root_ca_certificate", "listen_private_key", "listen_certificate", "enable_mtls", "verify_name_on_connect"}


def test_the_shipped_tls_file_answers_only_peers_with_a_certificate_of_its_ca(tmp_path):
    """On loopback with throwaway certificates: the shipped TLS file on the controller's side; an
    operator with the CA, its own certificate and its login gets a status reply over
    tls/127.0.0.1; a peer without a client certificate, or with one of another CA, gets none."""
    from importlib import resources

    d = tmp_path / "tls"
    d.mkdir()
    _certificates(d)
    other = tmp_path / "other"
    other.mkdir()
    _certificates(other, "other-ca")
    shipped = resources.files("hil").joinpath("configs", "zenoh-acl-tls.json5").read_text()
    users = _write(tmp_path / "users.txt", "operator:op-secret\n")
    for old, new in (("/etc/hil/tls/ca.pem", d / "ca.pem"), ("/etc/hil/tls/robot-key.pem", d / "robot-key.pem"),
                     ("/etc/hil/tls/robot.pem", d / "robot.pem"), ("/etc/hil/zenoh-users.txt", users)):
        assert f'"{old}"' in shipped, old
        shipped = shipped.replace(f'"{old}"', json.dumps(str(new)))
    port = free_tcp_port()
    endpoint = f"tls/127.0.0.1:{port}"
    server = zenoh.open(session_config(listen=(endpoint,), config_file=_write(tmp_path / "robot.json5", shipped)))
    q = server.declare_queryable("hil/arm1/status", lambda query: query.reply(query.key_expr, b'{"ok": true}'))

    def client(name, ca, cert_dir):
        tls = {"root_ca_certificate": str(ca)}
        if cert_dir is not None:
            tls |= {"connect_private_key": str(cert_dir / "operator-key.pem"),
                    "connect_certificate": str(cert_dir / "operator.pem"), "enable_mtls": True}
        conf = {"transport": {"link": {"tls": tls}, "auth": {"usrpwd": {"user": "operator", "password": "op-secret"}}}}
        return HilClient("arm1", (endpoint,), config_file=_write(tmp_path / f"{name}.json5", json.dumps(conf)))

    try:
        with client("operator", d / "ca.pem", d) as operator:
            assert operator.status(timeout_s=60.0) == {"ok": True}
        with client("no-certificate", d / "ca.pem", None) as anonymous:
            with pytest.raises(HilError, match="no reply"):
                anonymous.status(timeout_s=1.0)
        with client("other-ca", d / "ca.pem", other) as stranger:  # its certificate is not of our CA
            with pytest.raises(HilError, match="no reply"):
                stranger.status(timeout_s=1.0)
    finally:
        q.undeclare()
        server.close()


def test_the_controller_takes_every_query_as_drop_so_a_reply_never_blocks_the_loop(tmp_path):
    """A reply goes with its query's QoS, which the peer chooses (BLOCK by default): the
    controller's session takes every query it receives as DROP, keeps a config file's own QoS
    rules before that one, and waits at most DROP_WAIT_US for room on a full link."""
    import dataclasses

    from hil.config import embedded_default
    from hil.zenoh_io import DROP_WAIT_US, link_config

    drop_queries = {"messages": ["query"], "flows": ["ingress"], "overwrite": {"congestion_control": "drop"}}

    def rules(conf):  # the rules as written: Zenoh fills in every key it knows, with null
        return [{k: ({kk: vv for kk, vv in v.items() if vv is not None} if k == "overwrite" else v)
                 for k, v in r.items() if v is not None} for r in json.loads(conf.get_json("qos/network"))]

    cfg = embedded_default()
    conf = link_config(cfg)
    assert rules(conf) == [drop_queries]
    assert json.loads(conf.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop")) == DROP_WAIT_US
    own = {"messages": ["put"], "flows": ["egress"], "key_exprs": ["hil/*/state"], "overwrite": {"priority": "data_low"}}
    path = _write(tmp_path / "qos.json5", json.dumps({"qos": {"network": [own]}}))
    conf = link_config(dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, config_file=path)))
    assert rules(conf) == [own, drop_queries]
