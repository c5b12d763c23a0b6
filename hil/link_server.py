"""The operator link's process (hil.link_process has the why and the wire): a Zenoh session
(:class:`hil.zenoh_io.ZenohLink`) and the loop's sockets, one thread.

Each turn: what the loop sent (replies, telemetry, events; control), then what the network sent:
the newest setpoints' verdicts (at most [zenoh] setpoints_per_cycle a turn, the others counted as
superseded; those the loop's socket cannot take yet are kept, newest winning, for the next turn),
the command and status queries (each held here until the loop's reply, or refused at once when
the loop already has QUERIES_WAITING of them). Between turns it waits for the loop's sockets at
most TURN_S: the setpoints' extra latency. It exits when the loop's end closes.
"""
from __future__ import annotations

import mmap
import os
import pickle
import select
import signal
import socket
import sys
import time

from hil.commands import reply_error
from hil.intake import encode_verdict
from hil.payload import ERROR_TEXT_MAX, RECORD_TEXT_MAX
from hil.link_process import (
    LINK_NICE,
    MESSAGE_MAX,
    QUERY_ID,
    SETPOINT_HEAD,
    SENT,
    SENT_INDEX,
    SETPOINT_MESSAGE_MAX,
    TAG_ANSWER,
    TAG_CONFIG,
    TAG_EVENT,
    TAG_FAILED,
    TAG_READY,
    TAG_REPLY,
    TAG_STATE,
    TAG_STATS,
    TAG_STOP,
    QUERY_MESSAGE_MAX,
    ForwardedQuery,
    encode_query,
)

TURN_S = 0.0005  # the longest wait between two looks at Zenoh's rings [s]
QUERY_HOLD_S = 30.0  # a query the loop has not answered in this long is dropped (the asker has given up)
QUERIES_WAITING = 256  # queries of one kind the loop may have waiting; more are refused as busy
QUERIES_A_TURN = 64  # queries taken off a ring a turn (the rest wait in Zenoh's ring)


def _within(m, size: int) -> bytes:
    """``m``'s message, at most ``size`` bytes: without its parsed value if need be (the record
    then keeps its text's start), then with its text and reason clipped too."""
    data = encode_verdict(m)
    if len(data) > size:
        data = encode_verdict(m._replace(msg=None))
    if len(data) > size:
        data = encode_verdict(m._replace(msg=None, raw=m.raw[:RECORD_TEXT_MAX // 4],
                                         error=None if m.error is None else m.error[:ERROR_TEXT_MAX]))
    return data


class LinkServer:
    """One ZenohLink between the network and the loop's sockets (the module's doc)."""

    def __init__(self, link, socks: dict, generation: int, sent):
        self.link = link
        self.sent = sent  # the shared counts of messages sent (hil.link_process SENT_INDEX), bumped after each send
        self.sp, self.cmd, self.st, self.out, self.ctl = (socks[k] for k in ("sp", "cmd", "st", "out", "ctl"))
        self.generation = generation
        self.pending: list = []  # verdicts the loop's socket could not take yet, oldest first
        self.superseded = 0  # here: skipped for a newer one while the loop's socket was full
        self.held: dict[int, tuple] = {}  # query id -> (zenoh query, kind, when it was taken)
        self.waiting = {"cmd": 0, "st": 0}  # forwarded, not yet answered
        self.busy = 0
        self.counts = {"setpoints": 0, "commands": 0, "status": 0, "replies": 0, "states": 0, "events": 0,
                       "expired": 0, "unknown_replies": 0}
        self._next_id = 1
        self.stopping = False

    # --- the loop's side --------------------------------------------------------------------------
    def take_out(self) -> bool:
        """Everything the loop sent on ``out``; False when the loop's end is closed."""
        while True:
            try:
                msg = self.out.recv(MESSAGE_MAX)
            except BlockingIOError:
                return True
            if not msg:
                return False
            tag = msg[:1]
            if tag == TAG_REPLY:
                (qid,) = QUERY_ID.unpack_from(msg, 1)
                self.answer(qid, msg[1 + QUERY_ID.size:])
            elif tag == TAG_STATE:
                self.link.publish_state(pickle.loads(msg[1:]))
                self.counts["states"] += 1
            elif tag == TAG_EVENT:
                self.link.publish_event(pickle.loads(msg[1:]))
                self.counts["events"] += 1

    def answer(self, qid: int, payload: bytes) -> None:
        held = self.held.pop(qid, None)
        if held is None:  # (expired here already)
            self.counts["unknown_replies"] += 1
            return
        query, kind, _t = held
        self.waiting[kind] -= 1
        self.counts["replies"] += 1
        self.link.reply(query, payload)

    def control(self) -> bool:
        """One control message; False when the loop's end is closed or it said stop."""
        msg = self.ctl.recv(MESSAGE_MAX)
        if not msg or msg[:1] == TAG_STOP:
            self.stopping = bool(msg)
            return False
        if msg[:1] == TAG_CONFIG:
            cfg, _task_dim, self.generation = pickle.loads(msg[1:])
            self.link.apply_config(cfg)
        elif msg[:1] == TAG_STATS:
            self.ctl.sendall(TAG_ANSWER + pickle.dumps(self.stats()))
        return True

    def stats(self) -> dict:
        return {**self.counts, "superseded": self.superseded + self.link.superseded, "busy": self.busy,
                "held": len(self.held), "pending_setpoints": len(self.pending), "generation": self.generation}

    # --- the network's side -----------------------------------------------------------------------
    def forward_setpoints(self) -> None:
        limit = self.link.cfg.zenoh.setpoints_per_cycle
        new = self.link.poll(limit, None, True)
        if new:
            self.counts["setpoints"] += len(new)
            # (a refused payload longer than RECORD_TEXT_MAX is recorded by its text's start: its
            # parsed value, up to [zenoh] max_payload_bytes, is not the loop's to carry)
            self.pending.extend(m._replace(generation=self.generation,
                                           msg=None if m.request is None and m.size > RECORD_TEXT_MAX else m.msg)
                                for m in new)
            over = len(self.pending) - limit
            if over > 0:
                self.superseded += over
                del self.pending[:over]
        while self.pending:
            m = self.pending[0]
            try:
                self.sp.sendmsg([SETPOINT_HEAD.pack(self.superseded + self.link.superseded, m.size),
                                 _within(m, SETPOINT_MESSAGE_MAX - SETPOINT_HEAD.size)])
            except BlockingIOError:
                return
            self.sent[SENT_INDEX["sp"]] += 1  # (after the send: a count the loop reads is in its socket)
            del self.pending[0]

    def forward_queries(self, kind: str, queries: list) -> None:
        sock, limit = (self.cmd, self.link.cfg.zenoh.max_payload_bytes) if kind == "cmd" else (self.st, 0)
        now = time.monotonic()
        for q in queries:
            self.counts["commands" if kind == "cmd" else "status"] += 1
            if self.waiting[kind] >= QUERIES_WAITING:
                self._busy()
                self.link.reply(q, reply_error(f"the controller is busy: {QUERIES_WAITING} queries already "
                                               "wait for it; send it again"))
                continue
            qid = self._next_id
            self._next_id += 1
            try:
                sock.send(self._forwarded(qid, q, limit) if kind == "cmd" else encode_query(ForwardedQuery(qid)))
            except BlockingIOError:
                self._busy()
                self.link.reply(q, reply_error("the controller is busy: its queue of queries is full; "
                                               "send it again"))
                continue
            self.sent[SENT_INDEX[kind]] += 1
            self.held[qid] = (q, kind, now)
            self.waiting[kind] += 1

    def _forwarded(self, qid: int, q, limit: int) -> bytes:
        """A command query's message: parsed here (a setpoint command's verdict made here too),
        the costly part off the loop's CPU; within QUERY_MESSAGE_MAX."""
        cmd, why, _ = self.link.command(q, limit)
        verdict = None
        if cmd is not None and cmd.name == "setpoint":
            m = self.link.verdict_of("cmd", cmd.args["setpoint"])._replace(generation=self.generation)
            verdict = _within(m, QUERY_MESSAGE_MAX // 2)
            cmd = cmd._replace(args={})  # (the verdict carries the setpoint: its value is not sent twice)
        data = encode_query(ForwardedQuery(qid, cmd, why, verdict))
        if len(data) > QUERY_MESSAGE_MAX:  # (a command's arguments are bounded by its parser; never seen)
            data = encode_query(ForwardedQuery(qid, None, "command too large to forward", None))
        return data

    def _busy(self) -> None:
        self.busy += 1
        self.sent[SENT_INDEX["busy"]] = self.busy

    def expire(self) -> None:
        """Drop the queries held longer than QUERY_HOLD_S (their askers have given up)."""
        if not self.held:
            return
        old = time.monotonic() - QUERY_HOLD_S
        for qid in [i for i, (_q, _k, t) in self.held.items() if t < old]:
            query, kind, _t = self.held.pop(qid)
            self.waiting[kind] -= 1
            self.counts["expired"] += 1
            query.drop()

    def turn(self) -> bool:
        """One turn (the module's doc); False when the loop's end is closed or it said stop."""
        ready, _, _ = select.select([self.out, self.ctl], [], [], TURN_S)
        if self.out in ready and not self.take_out():
            return False
        if self.ctl in ready and not self.control():
            return False
        self.forward_setpoints()
        self.forward_queries("cmd", self.link.poll_commands(QUERIES_A_TURN))
        self.forward_queries("st", self.link.poll_status(QUERIES_A_TURN))
        self.expire()
        return True

    def run(self) -> int:
        while self.turn():
            pass
        if self.stopping:  # (the loop's last replies and events, sent before its stop)
            self.take_out()
        for query, _k, _t in self.held.values():
            query.drop()
        self.held.clear()
        self.link.close()
        if self.stopping:
            self.ctl.sendall(TAG_ANSWER + pickle.dumps(self.stats()))
        return 0


def serve(spec: str) -> int:
    """The child's main: ``spec`` is the five socket fds (sp, cmd, st, out, ctl), comma
    separated; the config comes first on ctl. Answers READY once the session is open, or FAILED
    with the reason."""
    from hil.zenoh_io import ZenohLink

    # It ends when the loop's end closes, after the loop's own shut-down: a signal meant for the
    # daemon (SIGINT, SIGTERM) must not end it first, mid-shut-down.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    fds = [int(f) for f in spec.split(",")]
    socks = dict(zip(("sp", "cmd", "st", "out", "ctl"), (socket.socket(fileno=fd) for fd in fds[:5])))
    sent = memoryview(mmap.mmap(fds[5], 0)).cast(SENT.format)
    for name in ("sp", "cmd", "st", "out"):
        socks[name].setblocking(False)
    ctl = socks["ctl"]
    try:
        os.nice(LINK_NICE)
    except OSError:
        pass  # (a lower priority is a courtesy to the MCAP writer; the link works without it)
    first = ctl.recv(MESSAGE_MAX)
    if first[:1] != TAG_CONFIG:
        return 2
    cfg, task_dim, generation = pickle.loads(first[1:])
    link = ZenohLink(cfg, task_dim)
    try:
        link.open()
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError; the reason goes to the loop
        ctl.sendall(TAG_FAILED + f"[zenoh] could not open the session on {', '.join(cfg.zenoh.listen) or '-'} "
                    f"(connect {', '.join(cfg.zenoh.connect) or '-'}): {exc}".encode())
        return 1
    ctl.sendall(TAG_READY)
    return LinkServer(link, socks, generation, sent).run()


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1]))
