"""The link layer: transports to the firmware (``transport``), the client of protocol v2 (``client``), the firmware
processes (``firmware_proc``), the in-process firmware (``inproc``) and the fault injector (``faults``).

``inproc`` and ``faults`` register their connection-string schemes with ``transport.open_transport`` when they
are imported, here, so that ``transport`` depends on neither of them.
"""

from mflc.link import faults as _faults  # noqa: F401  (registers "faults:")
from mflc.link import inproc as _inproc  # noqa: F401  (registers "inproc")
