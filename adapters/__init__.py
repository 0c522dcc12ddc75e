"""Adapters: everything that touches MAVLink, files, sockets and Zenoh.

Wire units are converted to SI here and nowhere else.  Set ``MAVLINK20=1`` before
pymavlink is imported: :mod:`adapters.mav` does it, so import pymavlink through it.
"""
