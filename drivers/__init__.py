"""The CAN protocol: the DBC (single definition of every frame), E2E protection, codecs, bus."""
from drivers.e2e import E2EChecker, E2EStatus, crc8_sae_j1850
from drivers.protocol import DEFAULT_DBC, PROTOCOL_VERSION, Decoded, FrameKind, Protocol

__all__ = [
    "DEFAULT_DBC",
    "PROTOCOL_VERSION",
    "Decoded",
    "E2EChecker",
    "E2EStatus",
    "FrameKind",
    "Protocol",
    "crc8_sae_j1850",
]
