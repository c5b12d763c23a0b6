"""The controller's side of the protocol, reduced to frames, for driving a SimTarget in tests."""
from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.protocol import ID_SYNC, NmtCommand, TorqueMode


class CodecMaster:
    """Sends through the per-cycle codec straight into ``target.handle`` (lockstep, no bus)."""

    def __init__(self, target, fd):
        self.t = target
        self.codec = CycleCodec(target.protocol, fd=fd)
        self.col = self.codec.collector()
        self.tx = TxCounters()

    def send(self, fid, data, feed=True):
        """One frame to the target; its replies go to the collector unless ``feed`` is False."""
        replies = self.t.handle(self.codec.to_message(fid, data))
        if feed:
            self.col.start_cycle(self.tx.get(ID_SYNC))
            for r in replies:
                self.col.feed(r.arbitration_id, r.data)
        return replies

    def nmt(self, cmd):
        self.send(*self.codec.nmt_frame(cmd, 0, self.tx))
        return self.col.finish()

    def enable(self):
        """NMT enable; the heartbeats it triggers are returned, not collected."""
        return self.send(*self.codec.nmt_frame(NmtCommand.ENABLE, 0, self.tx), feed=False)

    def cycle(self, torques=None):
        """SYNC, collect the replies, then (if given) one torque command per joint."""
        replies = self.t.handle(self.codec.to_message(*self.codec.sync_frame(self.tx)))
        self.col.start_cycle(self.tx[ID_SYNC])
        for r in replies:
            self.col.feed(r.arbitration_id, r.data)
        res = self.col.finish()
        if torques is not None:
            for fid, data in self.codec.command_frames(list(torques), TorqueMode.TORQUE, self.tx):
                self.t.handle(self.codec.to_message(fid, data))
        return res
