"""canopen's PDO receive path against this project's raw codec, per TPDO frame (docs/drives/cia402.md).

``python -m drivers.cia402_bench [N]``: N frames (default 20000) of TPDO1 and TPDO2 of one
drive, each way, on this machine, without a bus:

- canopen: ``Network.notify`` (what its Notifier thread calls for each received frame) into the
  RemoteNode's subscribed ``PdoMap.on_message`` (lock, condition notify), then the mapped
  variables read as ``pdo["..."].raw`` (per-variable decoding), as a canopen application reads them;
- raw: :meth:`drivers.cia402.Cia402Protocol.feed` (a dictionary look-up, one ``struct`` unpack,
  the unit conversion and the statusword check), joint values in rad, rad/s, N m.

It prints microseconds per frame; the figure depends on the machine and its load.
"""
from __future__ import annotations

import sys
import time

import canopen

from drivers import cia402 as c4
from drivers.joints import joint_from_dict

EDS = __import__("pathlib").Path(c4.__file__).parent / "eds" / "cia402_cst_minimal.eds"


def canopen_us(n: int) -> float:
    net = canopen.Network()
    node = net.add_node(1, str(EDS))
    node.tpdo.read(from_od=True)
    t1, t2 = node.tpdo[1], node.tpdo[2]
    f1, f2 = bytearray(c4.pack_tpdo1(0x1237, 12345)), bytearray(c4.pack_tpdo2(-300, 250))
    sink = 0
    start = time.perf_counter()
    for k in range(n // 2):
        net.notify(0x181, f1, k * 1e-3)
        sink += t1["Statusword"].raw + t1["Position actual value"].raw
        net.notify(0x281, f2, k * 1e-3)
        sink += t2["Velocity actual value"].raw + t2["Torque actual value"].raw
    return (time.perf_counter() - start) / n * 1e6


def raw_us(n: int) -> float:
    j = joint_from_dict({"name": "J1", "channel": "can0", "protocol": "cia402", "command_id": 1,
                         "encoder_increments_per_rev": 4096, "rated_torque_nm": 0.5, "gear_ratio": 10})
    p = c4.Cia402Protocol([j])
    f1, f2 = c4.pack_tpdo1(0x1237, 12345), c4.pack_tpdo2(-300, 250)
    p.begin_cycle(0.0)
    start = time.perf_counter()
    for k in range(n // 2):
        p.feed(0x181, f1, k * 1e-3)
        p.feed(0x281, f2, k * 1e-3)
    return (time.perf_counter() - start) / n * 1e6


def main(argv=None) -> int:
    n = int((argv or sys.argv[1:] or ["20000"])[0])
    a, b = canopen_us(n), raw_us(n)
    print(f"canopen PDO path: {a:.2f} us/frame; raw codec: {b:.2f} us/frame; ratio {a / b:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
