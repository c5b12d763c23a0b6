"""The bus layer on a real SocketCAN vcan0: the back-to-back bus cases (tests/bus_cases.py, which
the normal suite runs on ``inproc`` and ``virtual``) on python-can's socketcan interface through
``drivers.bus.open_bus`` (``LeanSocketcanBus``, kernel filters, CAN FD on mtu 72); and the one
case that needs another OS process: a bad CRC sent by ``inject.py`` is rejected whole."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from bus_cases import SOCKETCAN, BusCases, read_with_e2e
from drivers.e2e import E2EStatus
from drivers.protocol import ID_JOINT_STATE
from vcanlib import REPO, VCAN, vcan_mtu

pytestmark = pytest.mark.vcan


class TestSocketcanBus(BusCases):
    IFACE = SOCKETCAN
    CHANNEL = VCAN

    def check_fd_ready(self) -> None:
        mtu = vcan_mtu()
        assert mtu == 72, (f"{VCAN} has mtu {mtu}; CAN FD needs 72 (`ip link set {VCAN} mtu 72`; "
                           "the runner creates it so)")

    def test_bad_crc_from_a_third_process_is_rejected_whole(self, protocol, buses):
        fid = ID_JOINT_STATE + 1
        rx = buses(receive_ids=(fid,))
        r = subprocess.run([sys.executable, str(REPO / "tests" / "vcan" / "inject.py"), "--channel", VCAN,
                            "send", "--id", hex(fid), "--counters", "1,2,3", "--bad-crc", "2"],
                           capture_output=True, text=True, timeout=120, cwd=REPO)
        assert r.returncode == 0, r.stderr
        report = json.loads(r.stdout)
        assert len(report["bad_crc"]) == 1 and len(report["good"]) == 2
        got = read_with_e2e(protocol, rx, fid, 3)
        assert got.verdicts == [E2EStatus.OK, E2EStatus.BAD_CRC, E2EStatus.OK]
        assert [d.hex() for d in got.bad_crc] == report["bad_crc"]
        # Frame 2 was rejected whole; frame 3 (a counter step of 2 from frame 1) is accepted.
        assert got.applied == [(1, pytest.approx(0.1)), (3, pytest.approx(0.3))]
        assert got.rejected == 1
