"""Fixtures: a multi-vehicle MAVLink simulator (like ArduPilot SITL), its scenarios,
canned tlogs recorded from it, random encounters and analytic ground truth.

* :mod:`sitl_fixtures.motion`     the analytic piecewise-linear model of scenarios (``state_at(t)``)
* :mod:`sitl_fixtures.scenario`   strict TOML scenario loader and writer
* :mod:`sitl_fixtures.truth`      exact conflict intervals of every pair of tracks
* :mod:`sitl_fixtures.wire`       the MAVLink messages a simulated vehicle sends
* :mod:`sitl_fixtures.record`     scenario -> tlog / truth JSON / gcs config, in virtual time
* :mod:`sitl_fixtures.sim`        the live simulator process (UDP, TCP, one port per vehicle; --truth-out)
* :mod:`sitl_fixtures.vehicle`    its physics: 0.05 s ticks, acceleration-limited velocity, exact tracks
* :mod:`sitl_fixtures.autopilot`  the personality interface (one vehicle's flight software), ParamTable
* :mod:`sitl_fixtures.ardupilot`  the ArduCopter personality (modes, commands, missions, GUIDED, params)
* :mod:`sitl_fixtures.mission`    the MAVLink mission protocol, vehicle side
* :mod:`sitl_fixtures.truthlog`   the live run's truth as JSON lines
* :mod:`sitl_fixtures.referee`    judges a truth file (exact min separation, arrivals, modes, commands)
* :mod:`sitl_fixtures.encounters` random straight-line encounters with their truth
* :mod:`sitl_fixtures.make_logs`  regenerates the canned logs in ``sitl_fixtures/logs/``

Local frame: metres from the station (x = east, y = north), altitude above MSL.
Angles: ``course_deg`` is clockwise from north (MAVLink, ADS-B); ``heading_seed_deg``
is counter-clockwise from +x (east), as in the seed paper.
"""
