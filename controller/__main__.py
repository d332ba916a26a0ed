"""``python -m controller``: the controller as its own process.

This entry point is the one place where ``controller`` reaches into ``bridge``: the process needs a
transport and the drive protocol, the numerics (everything importable from ``controller``) do not.
"""

import sys

from bridge.host_main import controller_main

if __name__ == "__main__":
    sys.exit(controller_main())
