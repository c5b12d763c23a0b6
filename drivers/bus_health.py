"""Bus health from the kernel's error frames (``linux/can/error.h``): python-can's socketcan bus
always reports ``BusState.ACTIVE``; the error frames say more."""
from __future__ import annotations


import enum
from collections import Counter

import can


# linux/can/error.h: error class (in the CAN ID of an error frame) and controller status (data[1]).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_CLASS_NAMES = {CAN_ERR_TX_TIMEOUT: "tx_timeout", CAN_ERR_LOSTARB: "lost_arbitration",
                CAN_ERR_CRTL: "controller", CAN_ERR_PROT: "protocol_violation",
                CAN_ERR_TRX: "transceiver", CAN_ERR_ACK: "no_ack", CAN_ERR_BUSOFF: "bus_off",
                CAN_ERR_BUSERROR: "bus_error", CAN_ERR_RESTARTED: "restarted"}


class BusState(enum.Enum):
    """The controller's fault confinement state (ISO 11898-1)."""

    ERROR_ACTIVE = "error_active"
    ERROR_PASSIVE = "error_passive"
    BUS_OFF = "bus_off"


class BusHealth:
    """Bus state derived from error frames. Feed every received message to :meth:`observe`.

    state: ERROR_ACTIVE until error frames say otherwise; warning: an error counter passed 96;
    tx_error_counter / rx_error_counter: the last values the kernel reported (CAN_ERR_CNT);
    error_frames: how many were seen; by_class: {class name: n}, e.g. ``no_ack``, ``bus_off``.
    """

    def __init__(self) -> None:
        self.state = BusState.ERROR_ACTIVE
        self.warning = False
        self.tx_error_counter = 0
        self.rx_error_counter = 0
        self.error_frames = 0
        self.by_class: Counter = Counter()
        self.transitions = 0

    def _set(self, state: BusState) -> None:
        if state is not self.state:
            self.state = state
            self.transitions += 1

    def observe(self, msg: can.Message) -> bool:
        """True if ``msg`` was an error frame (consumed here), False for a data frame."""
        if not msg.is_error_frame:
            return False
        self.error_frames += 1
        cls = msg.arbitration_id
        data = bytes(msg.data) + bytes(8 - len(msg.data)) if len(msg.data) < 8 else bytes(msg.data)
        for bit, name in _CLASS_NAMES.items():
            if cls & bit:
                self.by_class[name] += 1
        if cls & CAN_ERR_CNT:
            self.tx_error_counter, self.rx_error_counter = data[6], data[7]
        ctrl = data[1] if cls & CAN_ERR_CRTL else 0
        if cls & CAN_ERR_BUSOFF:
            self._set(BusState.BUS_OFF)
            return True
        if cls & CAN_ERR_RESTARTED or ctrl & CAN_ERR_CRTL_ACTIVE:
            self._set(BusState.ERROR_ACTIVE)
            self.warning = False
        if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            self._set(BusState.ERROR_PASSIVE)
        if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            self.warning = True
        if cls & CAN_ERR_CNT:
            worst = max(self.tx_error_counter, self.rx_error_counter)
            if worst >= 128:
                self._set(BusState.ERROR_PASSIVE)
            elif self.state is BusState.ERROR_PASSIVE and not ctrl & (
                    CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self._set(BusState.ERROR_ACTIVE)
            self.warning = worst >= 96
        return True
