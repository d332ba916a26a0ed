"""Typed errors of the drive protocol.

::

    ValueError
     +-- FrameError                 a frame or message that must not be sent or applied
          +-- WrongDlcError         payload length differs from the DBC's DLC
          +-- CrcMismatchError      E2E CRC-8 does not match
          +-- CounterError          alive counter repeated or skipped (``lost`` frames)
          +-- OutOfRangeError       a field outside its DBC range (also unknown enum values)
          +-- NonFiniteError        NaN or infinity where a number is required
          +-- UnknownFrameError     arbitration id not in the database
    ProtocolDefinitionError         the fast codec's layout disagrees with the DBC (RuntimeError)
"""

from __future__ import annotations


class FrameError(ValueError):
    """Base class: a frame or message that was rejected."""


class WrongDlcError(FrameError):
    """The payload length is not the message's DLC."""


class CrcMismatchError(FrameError):
    """The E2E CRC-8 in byte 0 does not match the frame contents and Data ID."""


class CounterError(FrameError):
    """The alive counter was repeated or skipped more than allowed.

    ``repeated`` is True for a repeated counter; ``lost`` is the number of frames missed (counter delta - 1,
    known modulo 15 only).
    """

    def __init__(self, message: str, *, repeated: bool = False, lost: int = 0) -> None:
        super().__init__(message)
        self.repeated = repeated
        self.lost = lost


class OutOfRangeError(FrameError):
    """A field value outside its DBC range or enum."""


class NonFiniteError(FrameError):
    """NaN or infinity given for a numeric field."""


class UnknownFrameError(FrameError):
    """The arbitration id is not a message of this protocol."""


class ProtocolDefinitionError(RuntimeError):
    """The hand-written fast codec's layout does not match the DBC."""
