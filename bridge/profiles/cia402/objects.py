"""CiA 402 (CANopen drive profile) facts the cia402 profile needs: its EDS, the statusword states,
the operation mode and the CiA 301 emergency codes used. The EDS (``cia402_cst.eds``, in this folder)
is the profile's single source of truth, as ``fjr_drive.dbc`` is for the native protocol.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

EDS_NAME = "cia402_cst.eds"
SYNC_ID = 0x80
MODE_CST = 10
#: The controller host's node id as a CANopen master (its heartbeat is 0x700 + this: 0x77F).
MASTER_NODE_ID = 0x7F
#: Heartbeats the master configures: each drive produces one every HEARTBEAT_MS (0x1017), the master
#: one too, and a drive declares the master lost after HEARTBEAT_CONSUMER_MS without one (0x1016).
HEARTBEAT_MS = 100
HEARTBEAT_CONSUMER_MS = 300

# Statusword values (CiA 402; canopen's State402.SW_MASK reads them back).
NOT_READY, SWITCH_ON_DISABLED, READY_TO_SWITCH_ON = 0x00, 0x40, 0x21
SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT = 0x23, 0x27, 0x07, 0x08
STATE_NAMES = {
    NOT_READY: "NOT READY TO SWITCH ON",
    SWITCH_ON_DISABLED: "SWITCH ON DISABLED",
    READY_TO_SWITCH_ON: "READY TO SWITCH ON",
    SWITCHED_ON: "SWITCHED ON",
    OPERATION_ENABLED: "OPERATION ENABLED",
    QUICK_STOP_ACTIVE: "QUICK STOP ACTIVE",
    FAULT: "FAULT",
}
#: CiA 301 emergency error codes used.
EMCY_HEARTBEAT = 0x8130  # life guard or heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC = 0x8100  # communication, generic: CANopenNode's code for a SYNC timeout (CO_SYNC.c)
#: CiA 402 emergency codes of a drive that measures what its PDO objects cannot carry: a velocity
#: (motor 0x606C or load 0x60E5) and a position (0x6064, 0x60E4). CiA 402 names them "velocity speed
#: controller" and "position controller", the classes drives use for overspeed and position faults.
EMCY_VELOCITY = 0x8400
EMCY_POSITION = 0x8500
EMCY_DESCRIPTIONS = {
    EMCY_HEARTBEAT: "heartbeat error",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
    EMCY_SYNC: "communication",
    EMCY_VELOCITY: "velocity speed controller",
    EMCY_POSITION: "position controller",
}
#: Error register (0x1001) bits with the EMCY: generic, communication, device profile specific.
ERROR_REGISTER_GENERIC, ERROR_REGISTER_COMMUNICATION, ERROR_REGISTER_PROFILE = 0x01, 0x10, 0x20


def eds_path() -> Path:
    """The packaged bridge/profiles/cia402/cia402_cst.eds."""
    return Path(str(resources.files("bridge.profiles.cia402").joinpath(EDS_NAME)))
