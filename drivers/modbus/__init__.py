"""The ``modbus`` source and sink: TCP or RTU, client or server, ring or latest-value maps
(see ``README.md``).
Register maps (``[source.registers]`` / ``[sink.registers]``)::

    layout = "ring"            # or "latest"
    table = "holding"          # or "input" (read-only: sources only)
    dtype = "float32"          # int16 uint16 int32 uint32 float32 float64
    word_order = "ABCD"        # ABCD CDAB BADC DCBA (see quatd.drivers.modbus.registers)
    scale = 1.0                # physical = raw · scale + offset
    offset = 0.0
    counter_address = 0        # uint32 (same word order): samples written so far
    data_address = 2           # ring: first slot; latest: the values
    slots = 64                 # ring only
    write_ahead = 8            # ring source only: samples the writer may put in the ring
                               # before it advances the counter (a block published at once)

A source slot (or the latest block) holds, in ``dtype``: ``accel 0..K-1 (x, y, z)`` then
``roll, pitch, yaw``.  A sink slot holds two uint16 registers, ``tag`` (the sample number
mod 65536) and ``status`` (the ``quatd.stream.status`` bits; both byte-swapped for BADC/DCBA),
then ``world 0..K-1 (x, y, z)`` in ``dtype``.  Sample n of a ring lives in slot
``n % slots``; the writer fills the slot, then advances the counter.  A controller that
fills several slots (a block) before advancing its counter is rewriting slots that still
look valid, so a source never trusts the ``write_ahead`` oldest slots the counter covers
(set it to the most samples the controller writes per counter update; 8 by default).
An output slot whose
sample never reached quatd (a gap) is written with status ``0xFFFF`` (``NO_SAMPLE``) and
NaN (0 for integer types), never left stale.  A reader accepts slot ``n % slots`` as
sample n only if its tag is ``n % 65536``: a write that lands late (a timed-out request
the server executes after newer ones) then shows as a lost sample, never as wrong data.

Modes: ``client`` (quatd polls the controller's registers and writes results into them) and
``server`` (quatd serves a register map: a controller writes its samples into it, or polls
quatd's results from it).  ``transport = "tcp"`` (host, port) or ``"rtu"`` (serial port).

Polling keeps up with the sample rate: a ring is read when it is a quarter full (or at
``poll_hz``); slots overwritten before they were read are counted (``missed_slots``) and
become a gap the assembler flags.  Reads are at most 125 registers, writes 123.
Connection loss → reconnect with capped exponential backoff, never a busy loop; exception
responses and timeouts are counted and logged with the register address; a short or
malformed response never crashes.
"""
