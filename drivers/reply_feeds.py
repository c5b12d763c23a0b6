"""The generated feeds of :class:`drivers.replies.ReplyCollector`: one function per frame ID that
decodes, checks and applies a frame in one call, without the general path's dispatch.

Made once per collector from the DBC's codecs (:func:`drivers.codec.generate`); the same verdicts
and effects as :meth:`ReplyCollector.feed`'s general path, which the tests compare them with on
random frame streams. The names below are the collector's vocabulary, shared with it.
"""
from __future__ import annotations

from drivers.codec import generate
from drivers.e2e import E2EStatus
from drivers.protocol import DriveState, FtStatus

OK, REPEATED, WRONG_SEQUENCE, BAD_CRC, MISSING = (E2EStatus.OK, E2EStatus.REPEATED,
                                                  E2EStatus.WRONG_SEQUENCE, E2EStatus.BAD_CRC,
                                                  E2EStatus.MISSING)
_DRIVE_STATES = tuple(DriveState(i) for i in range(4))
_FT_STATUSES = tuple(FtStatus(i) for i in range(3))  # a tuple index, not an Enum call (~0.5 us)
_STATE, _STATE_FD, _FT, _HEARTBEAT = "state", "state_fd", "ft", "heartbeat"  # kinds of frame read


def _decode_source(codec, fail: str, prefix: str) -> tuple[list[str], dict, list[str]]:
    """Source of a generated feed's decode: (body lines, reading ``data``, with ``fail`` as the
    statement for a frame of the wrong length or CRC; the names they use; one expression per
    signal in DBC order). One call of the codec's :meth:`~drivers.codec.FrameCodec.decoder_or_none`."""
    body = [f"    v = {prefix}decode(data)", "    if v is None:  # not its length, or a bad CRC", f"        {fail}"]
    return body, {f"{prefix}decode": codec.decoder_or_none()}, [f"v[{k}]" for k in range(len(codec.names))]


def _counter_check_source(fid: int, slot: int, counter: str, kind: str, sample: bool = True) -> list[str]:
    """Source lines of a generated feed: the end-to-end counter check of frame ``fid`` (whose
    counter and count are at ``slot``), rejecting as ``kind``; then the counter kept and the
    frame counted. A sample frame's first copy with this cycle's SYNC counter is accepted at
    once (drivers.e2e.classify's OK for it, without the call: every reply of every cycle takes
    this branch); any other frame (a repeat, another counter, a cycle without a SYNC counter)
    gets classify's verdict (_classify). ``sample`` False (a heartbeat, whose counter is its own,
    never the SYNC's): always _classify's sequence rule."""
    if sample:
        check = [f"    if counter != col._expect or counter == _last[{slot}]:",
                 f"        verdict = _classify({slot}, counter, True)",
                 "        if verdict is not OK:",
                 f"            return _reject({fid}, verdict, {kind}) or verdict"]
    else:
        check = [f"    verdict = _classify({slot}, counter, False)",
                 "    if verdict is not OK:",
                 f"        return _reject({fid}, verdict, {kind}) or verdict"]
    return [f"    counter = {counter}", *check, f"    _last[{slot}] = counter", f"    _ok[{slot}] += 1"]


def state_feed(col, fid: int, j: int, codec):
    """feed() for one classic joint-state frame as one function: decode (the codec's
    decoder_or_none), classify, apply. The same verdicts and effects as the general path
    (tests compare the two on random frame streams)."""
    body, ns, values = _decode_source(codec, f"return _reject({fid}, BAD_CRC, _STATE) or BAD_CRC", "_c")
    ns.update(_reject=col._reject, _classify=col._classify, BAD_CRC=BAD_CRC, OK=OK, _STATE=_STATE,
              _DS=_DRIVE_STATES, col=col, _last=col._last, _ok=col._ok, qv=col._qv, dqv=col._dqv,
              ds=col.drive_state, fresh=col._fresh, status=col._status, got=col._got)
    i_counter, i_state = codec.counter_index, codec.index["State"]
    i_pos, i_vel = codec.index["Position"], codec.index["Velocity"]
    body += [
        *_counter_check_source(fid, col._handlers[fid][4], values[i_counter], "_STATE"),
        f"    qv[{j}] = {values[i_pos]}",
        f"    dqv[{j}] = {values[i_vel]}",
        f"    ds[{j}] = _DS[({values[i_state]}) & 3]",
        f"    fresh[{j}] = True",
        f"    status[{j}] = OK",
        f"    got.add({fid})",
        "    return OK",
    ]
    return generate("feed", "data", body, ns, f"<feed {codec.name}>")


def ft_feed(col, fid: int, layout: tuple, codec):
    """feed() for one classic F/T half as one function: decode, classify (a sample frame),
    the sensor's status, the half kept and the sample applied once both halves of one
    counter are in (_on_ft_half, _sensor_status inline). The same verdicts and effects as
    the general path (tests compare the two on random frame streams)."""
    half, i_status, idx, limits = layout
    body, ns, values = _decode_source(codec, f"return _reject({fid}, BAD_CRC, _FT) or BAD_CRC", "_c")
    ns.update(_reject=col._reject, _classify=col._classify, BAD_CRC=BAD_CRC, OK=OK, _FT=_FT, col=col,
              _last=col._last, _ok=col._ok, got=col._got, halves=col._ft_halves, _ST=_FT_STATUSES,
              FAULT=FtStatus.FAULT, SAT=FtStatus.SATURATED, FT_OK=FtStatus.OK)
    body += [
        *_counter_check_source(fid, col._handlers[fid][4], values[codec.counter_index], "_FT"),
        f"    got.add({fid})",
        f"    s = {values[i_status]}",
    ]
    names = []
    for k, i in enumerate(idx):
        ns[f"_lo{k}"], ns[f"_hi{k}"] = limits[k]
        body.append(f"    a{k} = {values[i]}")
        names.append(f"a{k}")
    sat = " or ".join(f"a{k} <= _lo{k} or a{k} >= _hi{k}" for k in range(len(idx)))
    body += [
        "    st = _ST[s] if 0 <= s <= 2 else FAULT",
        f"    if st is FT_OK and ({sat}):",
        "        st = SAT",
        f"    halves[{half}] = h = (counter, ({', '.join(names)},), st)",
        f"    o = halves[{1 - half}]",
        "    if o is not None and o[0] == counter:  # both halves of one sample",
        # (max(h[2], o[2]) as its comparison: a builtin min or max call parses its arguments)
        f"        col._apply_ft({'h[1] + o[1]' if half == 0 else 'o[1] + h[1]'}, o[2] if o[2] > h[2] else h[2])",
        "        halves[0] = halves[1] = None",
        "    return OK",
    ]
    return generate("feed", "data", body, ns, f"<feed {codec.name}>")


def heartbeat_feed(col, fid: int, layout: tuple, codec, Heartbeat):
    """feed() for one heartbeat frame as one function: decode, classify (by the sequence
    rule alone: a heartbeat's counter is its own, never the SYNC's), the drive's state,
    fault code and protocol version kept and the heartbeat listed (_on_heartbeat inline).
    The same verdicts and effects as the general path (tests compare the two)."""
    j, i_state, i_fault, i_version = layout
    slot = col._handlers[fid][4]
    body, ns, values = _decode_source(codec, f"return _reject({fid}, BAD_CRC, _HEARTBEAT) or BAD_CRC", "_c")
    ns.update(_reject=col._reject, _classify=col._classify, BAD_CRC=BAD_CRC, OK=OK, _HEARTBEAT=_HEARTBEAT,
              _DS=_DRIVE_STATES, col=col, _last=col._last, _ok=col._ok, ds=col.drive_state,
              fc=col.fault_code, pv=col.protocol_version, Heartbeat=Heartbeat)
    body += _counter_check_source(fid, slot, values[codec.counter_index], "_HEARTBEAT", sample=False)
    if j < col.n:  # (a heartbeat of a joint past this arm's is checked and counted only)
        body += [
            f"    ds[{j}] = state = _DS[({values[i_state]}) & 3]",
            f"    fc[{j}] = fault = {values[i_fault]}",
            f"    pv[{j}] = version = {values[i_version]}",
            f"    col._heartbeats.append(Heartbeat({j}, state, fault, version))",
        ]
    body.append("    return OK")
    return generate("feed", "data", body, ns, f"<feed {codec.name}>")
