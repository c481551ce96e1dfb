"""record: MCAP recording, replay, export and recovery of microforce sessions.

`microforce.record.writer` and `microforce.record.reader` are what every other package uses
to write and read recordings (their layout: `microforce.record.layout`);
`record.load` reads one into numpy arrays (see `record.arrays`)::

    from microforce import record
    rec = record.load("session.mcap")
    adc = rec.stream("s1", "adc")
    adc.t_ns, adc.channels["v_out_v"], adc.frame_seq
"""

from microforce.record.arrays import Recording, StreamArrays, iter_chunks, load

__all__ = ["Recording", "StreamArrays", "iter_chunks", "load"]
