"""Lawicel / slcan ASCII protocol, device side: a pure command state machine and codec.

Commands (each terminated by CR) and replies, as a CANUSB / CANable answers them:

=========  =================================  =====================================
command    meaning                            reply
=========  =================================  =====================================
``Sn``     set bitrate preset n = 0..8        CR (BEL when the channel is open)
``sxxyy``  set BTR0/BTR1                      CR (BEL when open)
``O``      open channel                       CR (also when already open)
``L``      open channel listen-only           CR (BEL when open read-write)
``C``      close channel                      CR (also when already closed)
``V``      hardware/software version          ``V1013`` CR
``v``      firmware version (CANable)         ``vhwsim`` CR
``N``      serial number                      ``NSIM1`` CR
``F``      status flags                       ``F00`` CR
``Zn``     timestamps off / on                CR (BEL while the channel is open)
``tIIIL``  transmit a standard frame          ``z`` CR (BEL when closed / listen-only)
``TIIIIIIIIL``  transmit an extended frame    ``Z`` CR
(empty)    no-op                              CR
other      unknown                            BEL
=========  =================================  =====================================

Frames received from the bus are sent to the host as ``tIIILDD..`` CR (standard) or
``TIIIIIIIILDD..`` CR (extended), upper-case hex; with timestamps on, 4 hex digits of
milliseconds (mod 60000) follow the data. The line codec is :mod:`protocol.can.slcan`
(the gateway decodes with it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol.can.slcan import decode_frame as _decode_line
from protocol.can.slcan import encode_frame

__all__ = ["BITRATES", "ERROR", "OK", "LawicelDevice", "decode_frame", "encode_frame"]

OK = b"\r"
ERROR = b"\a"
#: Bitrate presets of the ``Sn`` command, bit/s.
BITRATES = {0: 10_000, 1: 20_000, 2: 50_000, 3: 100_000, 4: 125_000, 5: 250_000,
            6: 500_000, 7: 800_000, 8: 1_000_000}


@dataclass
class LawicelDevice:
    """State of the simulated adapter; :meth:`handle` maps one command to its reply.

    Attributes:
        is_open: channel open (frames flow to the host only then).
        listen_only: opened with ``L``.
        bitrate: last bitrate set, bit/s (None = never set).
        timestamps: ``Z1`` given.
        host_frames: frames the host asked to transmit, ``(id, data, extended)``.
        commands: number of commands handled; errors: number answered with BEL.
    """

    is_open: bool = False
    listen_only: bool = False
    bitrate: int | None = None
    timestamps: bool = False
    host_frames: list[tuple[int, bytes, bool]] = field(default_factory=list)
    commands: int = 0
    errors: int = 0

    def handle(self, command: bytes) -> bytes:
        """Reply to one command (without its CR)."""
        self.commands += 1
        reply = self._handle(command.decode("ascii", errors="replace"))
        if reply == ERROR:
            self.errors += 1
        return reply

    def _handle(self, c: str) -> bytes:
        if c == "":
            return OK
        op = c[0]
        if op == "S" and len(c) == 2 and c[1].isdigit() and int(c[1]) in BITRATES:
            if self.is_open:
                return ERROR
            self.bitrate = BITRATES[int(c[1])]
            return OK
        if op == "s" and len(c) == 5:
            if self.is_open:
                return ERROR
            try:
                int(c[1:], 16)
            except ValueError:
                return ERROR
            self.bitrate = -1  # custom BTR
            return OK
        if op in "OL" and len(c) == 1:
            # python-can's slcan opens twice in a row (set_bitrate ends with O, then
            # __init__ sends O again): re-opening in the same mode is accepted.
            if self.is_open and self.listen_only != (op == "L"):
                return ERROR
            self.is_open, self.listen_only = True, op == "L"
            return OK
        if op == "C" and len(c) == 1:
            self.is_open = self.listen_only = False
            return OK
        if c == "V":
            return b"V1013\r"
        if c == "v":
            return b"vhwsim\r"
        if c == "N":
            return b"NSIM1\r"
        if c == "F":
            return b"F00\r"
        if op == "Z" and c[1:] in ("0", "1"):
            if self.is_open:  # as a real adapter: only while the channel is closed
                return ERROR
            self.timestamps = c[1:] == "1"
            return OK
        if op in "tT":
            if not self.is_open or self.listen_only:
                return ERROR
            try:
                self.host_frames.append(decode_frame(c.encode("ascii")))
            except ValueError:
                return ERROR
            return b"z\r" if op == "t" else b"Z\r"
        return ERROR


def decode_frame(line: bytes) -> tuple[int, bytes, bool]:
    """``(id, data, extended)`` of a ``t``/``T`` line (CR optional); raises ValueError."""
    f = _decode_line(line)
    if f.remote:
        raise ValueError(f"not a data frame line: {line!r}")
    return f.arbitration_id, f.data, f.extended
