"""The vehicle's CAN frames: DBC (``vehicle.dbc``), packer and parser.

Frames of the ACFR ute (standard 11-bit ids, DLC 8, Intel byte order, raw counts):

================  ======  ==========================================================
frame             id      signals (bits)
================  ======  ==========================================================
``WheelEncoder``  0x110   ``encoder_ticks`` u16 (0-15), ``speed_raw_counts`` int16
                          (16-31), ``counter`` u4 (48-51), ``checksum`` u8 (56-63)
``SteeringLvdt``  0x120   ``steer_raw_counts`` u12 (0-11), ``counter`` u4 (48-51),
                          ``checksum`` u8 (56-63)
================  ======  ==========================================================

The checksum is CRC-8/SAE-J1850 over the two id bytes and data bytes 0..6
(:mod:`protocol.can.checksum`). Calibration to physical units is in
:mod:`protocol.vehicle`. This package imports cantools but never python-can.
"""

from protocol.can.checksum import crc8_j1850, frame_checksum
from protocol.can.dbc import DEFAULT_DBC, DbcError, FrameSpec, load_frames
from protocol.can.packer import CanPacker
from protocol.can.parser import CanParser, CanParserStats, Hysteresis, ParsedFrame, ticks_delta

#: Arbitration id of the ``WheelEncoder`` frame.
WHEEL_ENCODER_ID = 0x110
#: Arbitration id of the ``SteeringLvdt`` frame.
STEERING_LVDT_ID = 0x120

__all__ = [
    "DEFAULT_DBC",
    "STEERING_LVDT_ID",
    "WHEEL_ENCODER_ID",
    "CanPacker",
    "CanParser",
    "CanParserStats",
    "DbcError",
    "FrameSpec",
    "Hysteresis",
    "ParsedFrame",
    "crc8_j1850",
    "frame_checksum",
    "load_frames",
    "ticks_delta",
]
