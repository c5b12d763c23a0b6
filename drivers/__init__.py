"""The CAN protocol: the DBC (single definition of every frame), E2E protection, codecs, bus."""
from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.e2e import E2EChecker, E2EStatus, crc8_sae_j1850, crc16_ccitt_false
from drivers.protocol import DEFAULT_DBC, PROTOCOL_VERSION, Decoded, FrameKind, Protocol
from drivers.replies import CycleReplies, Heartbeat, ReplyCollector, check_protocol_versions

__all__ = [
    "DEFAULT_DBC",
    "PROTOCOL_VERSION",
    "CycleCodec",
    "CycleReplies",
    "Decoded",
    "E2EChecker",
    "E2EStatus",
    "FrameKind",
    "Heartbeat",
    "Protocol",
    "ReplyCollector",
    "TxCounters",
    "check_protocol_versions",
    "crc16_ccitt_false",
    "crc8_sae_j1850",
]
