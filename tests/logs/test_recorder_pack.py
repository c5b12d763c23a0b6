"""The loop's cycle record: packed by parts (CycleStage.pack_values / set_static: bit for bit the
layout's float64 array, whatever the arrays look like, the rarely-changing values re-read
whenever the smoother hands over a new object) and staged in place (the collector and the law
writing into the record, handed over as one ring record): both give the same bytes, for every
shipped model and task space, both laws, with and without a posture, and past the stage's room."""
import dataclasses
import struct
import time
from importlib import resources

import numpy as np
import pytest

from control.laws import Law, Setpoint
from hil.config import parse_config
from hil.controller import LawTerms
from hil.errors import LogError
from hil.service import Service
from hil.setpoint import SetpointRequest
from hil.zenoh_io import free_tcp_port
from logs.reader import iter_cycles, iter_frames
from logs.stage import CycleStage
from logs.schema import (
    CYCLE_FRAMES_HEADER,
    CYCLE_HEADER,
    FRAME_GROUP,
    KIND_CYCLE_FRAMES,
    RECORD_HEADER,
    STAGE_VALUES_AT,
    CycleBuffer,
    CycleLayout,
    frame_table,
    unpack_frames,
)

N, M = 7, 6


class Stub:
    """A CycleStage without a recorder, and the state (q, dq, f_int) its records are packed of."""

    def __init__(self, rng):
        self.stage = CycleStage(CycleLayout(N, M))
        self.layout = self.stage.layout
        self.q, self.dq, self.f_int = rng.normal(size=N), rng.normal(size=N), rng.normal(size=6)

    def pack(self, late_us, compute_us, *args):
        return self.stage.pack_values(late_us, compute_us, (self.q, self.dq, self.f_int), *args)


def terms(rng, law=0):
    m, n = (rng.normal(size=M) for _ in range(4)), (rng.normal(size=N) for _ in range(6))
    x, v, fe, fv = m
    ti, tf, td, tg, tau, tp = n
    return LawTerms(law, x, v, fe, fv, ti, tf, td, tg, tau, tp)


def expected(loop, late, comp, t, sp, tau_lim, law, wrench, posture) -> bytes:
    given = {"wake_late_us": late, "compute_us": comp, "q": loop.q, "dq": loop.dq, "f_int": loop.f_int,
             "x": t.x, "v": t.v, "x0": sp.x0, "v0": sp.v0, "K": sp.K, "B": sp.B, "f_elastic": t.f_elastic,
             "f_viscous": t.f_viscous, "tau_impedance": t.tau_impedance, "tau_gravity": t.tau_gravity,
             "tau_cmd": t.tau, "tau_limited": tau_lim, "law": law, "M": sp.M, "tau_force": t.tau_force,
             "tau_dynamics": t.tau_dynamics, "wrench": wrench, "posture": posture[0],
             "posture_gains": posture[1:], "tau_posture": t.tau_posture}
    out = np.zeros(loop.layout.size)
    for name, (sl, _shape) in loop.layout.slices.items():
        out[sl] = np.ravel(np.asarray(given[name], dtype=float))
    return out.tobytes()


def setpoint(rng):
    return Setpoint(rng.normal(size=M), rng.normal(size=M), np.diag(rng.uniform(1, 9, M)),
                    np.diag(rng.uniform(1, 9, M)), np.eye(M))


def test_packing_is_the_layout_bit_for_bit_and_follows_new_objects():
    rng = np.random.default_rng(3)
    loop = Stub(rng)
    sp, wrench, posture = setpoint(rng), np.zeros(M), (rng.normal(size=N), 5.0, 0.5)
    for k in range(60):
        if k % 7 == 3:  # the smoother moves X0: a new setpoint with new x0, v0, the same gains
            sp = sp._replace(x0=sp.x0 + 1e-3, v0=rng.normal(size=M))
        if k == 20:
            sp = sp._replace(K=np.diag(rng.uniform(1, 9, M)), M=2.0 * np.eye(M))
        if k == 30:
            wrench = np.full(M, 0.25)
        if k == 40:
            posture = (posture[0], 6.0, 0.5)  # a gain changes, same target array
        law = 1 if k >= 50 else 0
        t = terms(rng, law)
        tau_lim = rng.normal(size=N)
        args = (3.0 + k, 200.0 - k, t, sp, tau_lim, law, wrench, posture)
        assert loop.pack(*args) == expected(loop, *args), k
    # Special values pass through untouched (-0.0, NaN with a payload, inf).
    t = terms(rng)
    t.x[:3] = (-0.0, np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", "<f8")[0], np.inf)
    args = (1.0, 2.0, t, sp, rng.normal(size=N), 0, wrench, posture)
    assert loop.pack(*args) == expected(loop, *args)


def test_odd_arrays_are_converted_and_wrong_sizes_named():
    rng = np.random.default_rng(4)
    loop = Stub(rng)
    sp = setpoint(rng)
    # An integer setpoint array, a Fortran-ordered gain, a non-contiguous law term.
    sp_odd = sp._replace(x0=np.arange(M), B=np.asfortranarray(rng.normal(size=(M, M))))
    t = terms(rng)
    t = t._replace(tau_gravity=rng.normal(size=2 * N)[::2])
    posture = (rng.normal(size=N), 1.0, 0.0)
    args = (1.0, 2.0, t, sp_odd, rng.normal(size=N), 0, np.zeros(M), posture)
    assert loop.pack(*args) == expected(loop, *args)
    with pytest.raises(LogError, match="tau_cmd has 6 values"):
        loop.pack(1.0, 2.0, t._replace(tau=np.zeros(6)), sp, rng.normal(size=N), 0, np.zeros(M), posture)
    with pytest.raises(LogError, match="x0 has 5 values"):
        loop.pack(1.0, 2.0, t, sp._replace(x0=np.zeros(5)), rng.normal(size=N), 0, np.zeros(M), posture)
    with pytest.raises(LogError, match="M has 1 values"):  # a setpoint without M, as at the start
        Stub(rng).pack(1.0, 2.0, t, sp._replace(M=None), rng.normal(size=N), 0, np.zeros(M), posture)


# --- the staged record against the packed one, in the running loop -------------------------------
def shipped(name: str):
    """A shipped embedded config on a free loopback port and a private in-process channel."""
    cfg = parse_config(resources.files("hil").joinpath("configs", name).read_text(), name)
    port = free_tcp_port()
    return dataclasses.replace(
        cfg, zenoh=dataclasses.replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
        bus=dataclasses.replace(cfg.bus, channel=f"pack-{port}"),
        loop=dataclasses.replace(cfg.loop, cpu_affinity="off"))


def split_record(rec: bytes, layout: CycleLayout):
    """(header fields, values bytes, frames bytes) of a KIND_CYCLE_FRAMES ring record."""
    kind, length, nf, *header = CYCLE_FRAMES_HEADER.unpack_from(rec)
    assert kind == KIND_CYCLE_FRAMES and length == len(rec) - RECORD_HEADER.size
    nv = 8 * layout.size
    assert len(rec) == CYCLE_FRAMES_HEADER.size + nv + nf
    return tuple(header), rec[CYCLE_FRAMES_HEADER.size:CYCLE_FRAMES_HEADER.size + nv], rec[len(rec) - nf:]


@pytest.mark.parametrize("config", ["embedded-sim.toml", "planar3-embedded.toml", "panda-embedded.toml"])
def test_staged_record_is_the_packed_record(config, tmp_path):
    """Every cycle of a run goes to the recorder staged (one ring record built in place) when the
    stiffness law runs, as parts otherwise; each staged record is byte for byte the record the
    parts give (the header, CycleStage.pack_values of the same inputs, the frames), through stiffness,
    the posture term on and off, inertia shaping and back, a stage without room for the frames
    and torque off; the file holds every cycle with those values and every frame."""
    cfg = shipped(config)
    service = Service(cfg, tmp_path / "run.mcap")
    loop, rec = service.loop, service.recorder
    stage = loop.stage
    layout = loop.layout
    staged, parts, expected = [], [], []
    real_cycle, real_law, real_step = rec.cycle, loop.controller.law, loop.safety.step
    inputs = {}

    def spy_law(q, dq, f_int, sp, law, wrench, posture, out=None):
        terms = real_law(q, dq, f_int, sp, law, wrench, posture, out=out)
        # The reference: the same law without the record buffer (arrays of its own).
        ref = real_law(q.copy(), dq.copy(), f_int.copy(), sp, law, wrench, posture)
        assert ref.tau.tobytes() == terms.tau.tobytes()
        inputs["law"] = (ref, sp, law, wrench, posture)
        return terms

    def spy_step(*args, **kw):
        res = real_step(*args, **kw)
        inputs["tau_limited"] = res.tau.copy()
        return res

    def check_staged(raw: bytes, nf: int) -> None:
        terms, sp, law, wrench, posture = inputs["law"]
        head, vals, fb = split_record(raw, layout)
        late, comp = struct.unpack_from("<dd", vals)
        packed = stage.pack_values(late, comp, (loop.q, loop.dq, loop.f_int), terms, sp, inputs["tau_limited"], law,
                                   wrench, posture)
        assert vals == packed, f"cycle {head[0]}: staged values differ from the packed ones"
        assert raw == CYCLE_FRAMES_HEADER.pack(KIND_CYCLE_FRAMES, len(raw) - RECORD_HEADER.size, len(fb),
                                               *head) + packed + fb
        assert nf == len(fb)
        staged.append(head[0])
        expected.append((head[0], packed, fb))

    def spy_put(n, nf, *header):  # the staged hand-off (Recorder.staged_put)
        ok = real_put(n, nf, *header)
        if ok:  # (else the record goes on to cycle(None, ...))
            assert len(stage.record) == n
            check_staged(bytes(stage.record), nf)
        return ok

    def spy_cycle(header, values, frames):
        if header is None:
            check_staged(bytes(values), frames)
        else:
            parts.append(header[0])
            fb = bytes(frames) if not isinstance(frames, list) else b"".join(frames)
            expected.append((header[0], bytes(values), fb))
        return real_cycle(header, values, frames)

    real_put = stage.put
    rec.cycle, loop.controller.law, loop.safety.step, stage.put = spy_cycle, spy_law, spy_step, spy_put
    try:
        loop.startup()
        k = 0

        def run(n):
            nonlocal k
            for _ in range(n):
                loop.cycle(k, time.monotonic_ns())
                k += 1

        run(20)
        loop.smoother.apply(SetpointRequest(posture_stiffness=4.0, posture_damping=0.3))  # the null-space posture term
        run(20)
        loop.smoother.apply(SetpointRequest(posture_stiffness=0.0, posture_damping=0.0))
        run(10)
        loop.smoother.law = Law.INERTIA
        run(10)
        loop.smoother.law = Law.STIFFNESS
        run(10)
        # Room for the SYNC group (one 2-byte frame), not for the replies: they and the torques spill
        stage.set_frame_room(FRAME_GROUP.size + len(frame_table((0,), (0,), (2,))) + 2)
        run(5)
        stage.set_frame_room(None)
        run(5)
        loop.safety.disable()  # torque off: the limited torque is zeros of the stage's own
        run(5)
        loop.shutdown()
    finally:
        del rec.cycle, loop.controller.law, loop.safety.step
        stage.put = real_put
        service.close()
    n = 85
    assert len(staged) == n - 15 and len(parts) == 15  # inertia shaping and the spilled cycles by parts
    assert all(c == 0.0 for c in list(iter_cycles(tmp_path / "run.mcap"))[-1]["tau_limited"])
    cycles = list(iter_cycles(tmp_path / "run.mcap"))
    assert [c["cycle"] for c in cycles] == list(range(n))
    for c, (k, values, _fb) in zip(cycles, expected):
        assert c["cycle"] == k
        got = np.zeros(layout.size)
        for name, (sl, _shape) in layout.slices.items():
            got[sl] = np.ravel(c[name])
        assert got.tobytes() == values, k
    frames = [m for _t, m in iter_frames(tmp_path / "run.mcap")]
    logged = []
    for _k, _v, fb in expected:
        logged += [(t, fid, len(data), list(data)) for t, fid, _flags, data in unpack_frames(fb)]
    assert [(f["t_ns"], f["id"], f["dlc"], f["data"]) for f in frames] == logged
    per_cycle = {len(fb) for _k, _v, fb in expected[-15:-5]}
    assert len(per_cycle) == 1  # the spilled cycles logged as many frames as the next ones


def test_cycle_buffer_views_are_the_layout():
    layout = CycleLayout(3, 3)
    buf = CycleBuffer(layout)
    for name, (sl, shape) in layout.slices.items():
        view = getattr(buf, name)
        assert np.shares_memory(view, buf.values) and view.shape == (shape if len(shape) > 1 else view.shape)
        view[...] = 7.0
        assert (buf.values[sl] == 7.0).all()
        assert buf.flat[name].shape == (sl.stop - sl.start,)
    stage = bytearray(STAGE_VALUES_AT + 8 * layout.size)
    staged = CycleBuffer(layout, stage, STAGE_VALUES_AT)
    staged.q[:] = (1.0, 2.0, 3.0)
    assert stage[STAGE_VALUES_AT + 16:STAGE_VALUES_AT + 40] == np.array([1.0, 2.0, 3.0]).tobytes()
    with pytest.raises(ValueError, match="multiple of 8"):
        CycleBuffer(layout, stage, 3)
    assert CYCLE_HEADER.size + 9 == CYCLE_FRAMES_HEADER.size <= STAGE_VALUES_AT
