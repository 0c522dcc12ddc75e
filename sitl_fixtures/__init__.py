"""Fixtures: a multi-vehicle MAVLink simulator (like ArduPilot SITL), its scenarios,
canned tlogs recorded from it, random encounters and analytic ground truth.

* :mod:`sitl_fixtures.motion`     piecewise-linear vehicle model (``state_at(t)``, ``set_velocity``)
* :mod:`sitl_fixtures.scenario`   strict TOML scenario loader and writer
* :mod:`sitl_fixtures.truth`      exact conflict intervals of every pair of tracks
* :mod:`sitl_fixtures.wire`       the MAVLink messages a simulated vehicle sends
* :mod:`sitl_fixtures.record`     scenario -> tlog / truth JSON / gcs config, in virtual time
* :mod:`sitl_fixtures.sim`        the live simulator process (UDP, TCP, one TCP port per vehicle)
* :mod:`sitl_fixtures.encounters` random straight-line encounters with their truth
* :mod:`sitl_fixtures.make_logs`  regenerates the canned logs in ``sitl_fixtures/logs/``

Local frame: metres from the station (x = east, y = north), altitude above MSL.
Angles: ``course_deg`` is clockwise from north (MAVLink, ADS-B); ``heading_seed_deg``
is counter-clockwise from +x (east), as in the seed paper.
"""
