"""record: MCAP recording, replay, export and recovery of microforce sessions.

`record.mcapio` is the small API every other package uses to write and read recordings.
"""
