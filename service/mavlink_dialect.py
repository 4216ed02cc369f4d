"""pymavlink in MAVLink 2 mode. `MAVLINK20` must be set before pymavlink's first import, so the
daemon's reader and the simulated autopilot both import it from here; `dialect` holds the named
message ids and enums (MAVLINK_MSG_ID_ATTITUDE, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_TYPE_GCS, ...)."""

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

dialect = mavutil.mavlink
