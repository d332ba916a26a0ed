"""``python -m bridge.drive_host``: the drive emulator process (see bridge.host_main)."""

import sys

from bridge.host_main import drive_main

if __name__ == "__main__":
    sys.exit(drive_main())
