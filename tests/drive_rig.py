"""Shared by the drive server and bring-up tool tests: [[joint]] configs of the shipped 2-link arm
on a bus of the test's own, and the controller's side of a bus played by hand (a protocol, its
frames sent, what comes back fed to it)."""
from __future__ import annotations

import uuid
from pathlib import Path

from drivers.bus import BusSpec, open_bus
from drivers.frame import frames_of
from hil.config import parse_config

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "hil" / "configs"

MIT_JOINTS = {
    "ak": [dict(variant="ak", model="AK10-9-V1.1", command_id=1, reply_id=0),
           dict(variant="ak", model="AK80-9", command_id=2, reply_id=0)],
    "katz": [dict(variant="katz", p_max=12.5, v_max=65.0, t_max=65.0, command_id=1),
             dict(variant="katz", p_max=12.5, v_max=65.0, t_max=18.0, command_id=2)],
    "damiao": [dict(variant="damiao", model="DM8009", command_id=1, reply_id=0x11),
               dict(variant="damiao", model="DM4340", command_id=2, reply_id=0x12)],
}
TORQUE_LIMITS = {"ak": "[60.0, 18.0]", "katz": "[60.0, 18.0]", "damiao": "[54.0, 28.0]"}


def _value(v) -> str:
    return f'"{v}"' if isinstance(v, str) else repr(v)


def drive_config_text(protocol: str, variant: str, channel: str, interface: str = "inproc",
                      timeout_s: float = 0.02, rate_hz: float | None = None, extra_joint: dict | None = None) -> str:
    """The shipped ``{mit,odrive}-2link-embedded.toml`` as a separate-process config
    (``[sim] embedded = false``) on ``interface`` ``channel``, with ``variant`` joints."""
    base = "mit-2link-embedded.toml" if protocol == "mit" else "odrive-2link-embedded.toml"
    text = (CONFIGS / base).read_text()
    head = text[:text.index("\n[[joint]]") + 1]
    head = head.replace('interface = "inproc"', f'interface = "{interface}"')
    head = head.replace("embedded = true", "embedded = false")
    if rate_hz is not None:
        head = head.replace("rate_hz = 1000", f"rate_hz = {rate_hz:g}")
    if protocol == "mit":
        head = head.replace("torque_nm = [60.0, 18.0]", f"torque_nm = {TORQUE_LIMITS[variant]}")
        tables = MIT_JOINTS[variant]
    else:
        tables = [dict(variant=variant, command_id=k, gear_ratio=9.0, reports="motor", max_age_s=0.0025,
                       feedback_period_s=0.001) for k in (0, 1)]
    out = [head.rstrip("\n# ").rstrip() + "\n"]
    for name, t in zip(("shoulder", "elbow"), tables):
        t = {"name": name, "channel": channel, "protocol": protocol, **t, "timeout_s": timeout_s,
             **(extra_joint or {})}
        out.append("\n[[joint]]\n" + "".join(f"{k} = {_value(v)}\n" for k, v in t.items()))
    return "".join(out)


def drive_config(protocol: str, variant: str, interface: str = "inproc", **kw):
    channel = f"t-{uuid.uuid4().hex[:8]}"
    return parse_config(drive_config_text(protocol, variant, channel, interface, **kw), "<test>")


class Host:
    """The controller's end of one bus: ``protocol``'s frames sent, the answers fed back."""

    def __init__(self, protocol, channel: str, interface: str = "inproc"):
        self.protocol = protocol
        self.bus = open_bus(BusSpec(interface, channel))
        self.received: list = []

    def send(self, frames) -> None:
        frames = list(frames)
        if frames:
            self.bus.send_many(frames_of(frames))

    def read(self, t_s: float) -> list:
        """Every waiting frame fed to the protocol at time ``t_s``; the verdicts."""
        out = []
        for msg in self.bus.drain():
            self.received.append(msg)
            out.append(self.protocol.feed(msg.arbitration_id, bytes(msg.data), t_s))
        return out

    def close(self) -> None:
        self.bus.shutdown()
