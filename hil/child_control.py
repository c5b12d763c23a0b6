"""The control socket of a helper process the loop's process starts (the live view,
hil.live.LiveProcess; the operator link, hil.link_process.LinkProcess): one answer awaited with
a bound, and the stop. Never used in a cycle; both children speak the same two tags here."""
from __future__ import annotations

import subprocess

from hil.errors import ConfigError

TAG_STOP = b"X"  # send what came before, stop, answer the final stats, exit
TAG_ANSWER = b"A"
MESSAGE_MAX = 1 << 20  # the largest control message either side takes


def answer(ctl, proc: subprocess.Popen, timeout_s: float, what: str, who: str, wait_s: float) -> bytes:
    """The child's next control message, within ``timeout_s``; ConfigError naming ``who`` (e.g.
    "[live] the view process") when none comes, or when it closed its end (its exit code, waited
    for at most ``wait_s``)."""
    ctl.settimeout(timeout_s)
    try:
        msg = ctl.recv(MESSAGE_MAX)
    except TimeoutError:
        raise ConfigError(f"{who} gave no answer to {what} within {timeout_s:g} s") from None
    if not msg:
        try:
            code = proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            code = "still running"
        raise ConfigError(f"{who} closed its end (exit {code}) before it answered {what}")
    return msg


def stop(ctl, proc: subprocess.Popen, decode, decode_error: type[Exception], timeout_s: float, wait_s: float,
         who: str) -> dict:
    """Ask the child to stop; its final stats (``decode`` of its answer), or {"last_error": why}.
    The caller closes its sockets and reaps the child afterwards, whatever came of it."""
    try:
        ctl.sendall(TAG_STOP)
        msg = answer(ctl, proc, timeout_s, "stop", who, wait_s)
        final = decode(msg[1:]) if msg[:1] == TAG_ANSWER else {"last_error": repr(msg[:64])}
        proc.wait(timeout=wait_s)
        return final
    except (OSError, ConfigError, subprocess.TimeoutExpired, decode_error) as exc:
        return {"last_error": f"close: {type(exc).__name__}: {exc}"}
