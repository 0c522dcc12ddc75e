"""gcs core: pure conflict detection and resolution, no I/O.

Everything in this package is SI (metres, seconds, metres per second) and works on
values handed to it; the clock is injected and randomness is seeded.  Conversions
from wire units (degE7, cm/s, cdeg, mm) happen in :mod:`adapters`.

Angle conventions used in gcs:

* ``*_heading_deg`` / ``course_deg`` in the *track* world (MAVLink, ADS-B, the live
  table) are compass bearings: degrees clockwise from true north, in [0, 360).
* ``theta`` / ``heading_deg`` in the *resolver* world follow the seed paper: degrees
  (or radians for ``theta``) counter-clockwise from the local +x (east) axis.

:mod:`gcs.geodesy` holds the two conversion helpers between them.
"""

__version__ = "0.1.0"
