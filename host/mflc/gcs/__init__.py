"""Ground-station monitoring: a training run published as a MAVLink 2 system (:class:`MavlinkMonitor`, a
callback of the one training loop), for QGroundControl, MAVProxy, MAVSDK or any pymavlink client; see docs/GCS.md.

Layering: this package sits beside the trainer (it imports :mod:`mflc.training` and the design interface) and
below the CLI; nothing in the trainer, the designs, the link or the protocol imports it."""

from mflc.gcs.links import claim_system_id, signing_key
from mflc.gcs.monitor import MavlinkMonitor
from mflc.gcs.params import GcsParam, ParamTable
from mflc.gcs.server import MavlinkServer

__all__ = ["GcsParam", "MavlinkMonitor", "MavlinkServer", "ParamTable", "claim_system_id", "signing_key"]
