"""The one place pymavlink is imported, with MAVLink 2 selected first."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["mavlink", "mavutil"]
