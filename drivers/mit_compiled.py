"""The compiled paths of :class:`drivers.mit.MitProtocol` (drivers/_drives.c's ``MitEncoder``,
``MitFeed`` and ``mit_round``) and the Python each is held to (tests/drivers/test_drives_compiled.py).

:class:`MitCompiledPaths` is a base of ``MitProtocol``: its methods read the per-joint constants
and the round's lists ``MitProtocol.__init__`` makes (``_frame_heads``, ``_t_enc``, ``_to_device``,
``_dec``, ``_units``, ``_awaiting``, ``_fresh``, ``_status``...), so the compiled code and its
reference are built from the same values. No I/O.
"""
from __future__ import annotations

from bisect import bisect_right

from drivers.mit_frames import _INF, _OK, REPLY_LENGTHS, _f32
from hil.errors import EncodeRangeError

try:  # the commands and replies of a cycle compiled (drivers/_drives.c); the Python here is its reference
    from drivers import _drives
except ImportError:  # pragma: no cover - the tests require it built
    _drives = None


class MitCompiledPaths:
    """MitProtocol's command encoder, reply feeds and round, compiled where built, and their
    Python references (module doc)."""

    def _compiled_encoder(self):
        """command_frames' encoding in C (drivers/_drives.c), from the same constants; None where
        it was not built."""
        if _drives is None:
            return None
        return _drives.MitEncoder(tuple((ident, head, last, float(sign), float(g), t_max, steps)
                                        for (ident, head, last), (sign, g), (t_max, steps)
                                        in zip(self._frame_heads, self._to_device, self._t_enc)))

    def _command_frames_reference(self, tau: list, torque_on: bool) -> list[tuple[int, bytes]]:
        """command_frames' frames in Python: what the compiled encoder (MitEncoder) is held to."""
        if not torque_on:
            tau = [0.0] * self.n_joints
        out = []
        f32, bisect = _f32, bisect_right
        for t, (t_max, steps), (ident, head, last), (sign, g) in zip(tau, self._t_enc, self._frame_heads,
                                                                    self._to_device):
            if not (-_INF < t < _INF):  # (not finite; a NaN fails the test too)
                raise EncodeRangeError(f"joint {self.joints[len(out)].name}: torque {t!r} is not finite")
            d = sign * t / g  # JointSpec.torque_to_device, its constants taken once
            d = -t_max if d < -t_max else t_max if d > t_max else d
            u = bisect(steps, f32(d))
            out.append((ident, head + bytes((last | (u >> 8), u & 0xFF))))
        return out

    def feeds(self) -> dict:
        """{reply ID: fn(data, t_s) -> FrameVerdict}: :meth:`feed` for each reply ID, made for the
        common case (a reply awaited, of the right length and motor id, with the same error code
        and no special frame pending: only the values change), which it takes with every
        constant bound; any other frame it hands to :meth:`feed`. Make them again after
        :meth:`adopt_registers` (the ranges, hence the tables, may change)."""
        out = {}
        for fid, route in self._route.items():
            if isinstance(route, dict):
                joints = {mid: self._fast_feed(i) for mid, i in route.items()}
                out[fid] = self._shared_feed(fid, joints)
            else:
                out[fid] = self._fast_feed(route, fid)
        return out

    def _shared_feed(self, fid: int, joints: dict):
        slow, get = self.feed, joints.get

        def feed_shared(data, t_s):  # Katz / AK: the motors of a master id told apart by byte 0
            f = get(data[0]) if data else None
            return f(data, t_s) if f is not None else slow(fid, data, t_s)
        return feed_shared

    def _fast_feed(self, i: int, fid: int | None = None):
        """Joint ``i``'s feed of its common case (feeds): compiled (drivers/_drives.c MitFeed) where
        built, else the Python feed_joint it is held to (_fast_feed_reference)."""
        if _drives is None:
            return self._fast_feed_reference(i, fid)
        j = self.joints[i]
        return _drives.MitFeed(self, i, j.reply_id if fid is None else fid, j.variant == "damiao",
                               REPLY_LENGTHS[j.variant], j.command_id & 0xF, self._dec[i], self._units[i],
                               (self._awaiting, self._fresh, self._status, self.last_rx_s, self._last_error,
                                self._pending_special, self.state, self._steady),
                               (self.q, self.dq, self.tau, self.t_motor, self.t_driver), _OK)

    def _fast_feed_reference(self, i: int, fid: int | None = None):
        j = self.joints[i]
        fid = j.reply_id if fid is None else fid
        damiao, lengths = j.variant == "damiao", REPLY_LENGTHS[j.variant]
        mid = j.command_id & 0xF
        ptab, vtab, ttab = self._dec[i]
        d, g, z = self._units[i]
        awaiting, fresh, status, last_rx = self._awaiting, self._fresh, self._status, self.last_rx_s
        last_error, pending, state, steady = self._last_error, self._pending_special, self.state, self._steady
        qv, dqv, tauv, tmv, tdv = self._qv, self._dqv, self._tauv, self._tmv, self._tdv
        slow, this = self.feed, self

        def feed_joint(data, t_s):
            n = len(data)
            if n not in lengths or this._reading_registers or not awaiting[i]:
                return slow(fid, data, t_s)
            b0 = data[0]
            if damiao:
                if b0 & 0xF != mid:
                    return slow(fid, data, t_s)
                error = b0 >> 4
            else:
                error = data[7] if n == 8 else 0
            if error != last_error[i] or pending[i] is not None or state[i] is not steady[i]:
                return slow(fid, data, t_s)
            awaiting[i] = False
            qv[i] = d * (ptab[(data[1] << 8) | data[2]] / g - z)  # (feed's conversions, the same floats)
            dqv[i] = d * vtab[(data[3] << 4) | (data[4] >> 4)] / g
            tauv[i] = d * ttab[((data[4] & 0xF) << 8) | data[5]] * g
            if damiao:
                tmv[i], tdv[i] = float(data[7]), float(data[6])
            elif n == 8:
                tmv[i] = float(data[6])
            last_rx[i] = t_s
            fresh[i] = True
            status[i] = _OK
            return _OK
        return feed_joint

    def _round_reference(self, now_s: float) -> tuple:
        """finish's tuples (drives_mit_round in drivers/_drives.c is held to this): the states,
        faults, vendor codes, fresh, status (the good cycle's, made once, when every joint
        answered), ages and the count missing."""
        fresh = self._fresh
        if False in fresh:
            fresh_t, status_t, missing = tuple(fresh), tuple(self._status), fresh.count(False)
        else:  # (every joint answered: the tuples of a good cycle, made once)
            fresh_t, status_t, missing = self._good
        return (tuple(self.state), tuple(self.fault), tuple(self.vendor_fault), fresh_t, status_t,
                tuple([now_s - t for t in self.last_rx_s]), missing)
