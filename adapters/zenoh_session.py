"""Opening a Zenoh session from the ``[zenoh]`` configuration (``docs/zenoh.md``).

The Zenoh configuration is built in one place: ``config_file`` (Zenoh's own JSON5: TLS,
mutual TLS, ACL, ...) first, then multicast scouting off, then ``mode``, ``connect`` and
``listen`` from the ``[zenoh]`` section (or the keyword overrides).  Multicast scouting stays
off unless ``config_file`` turns it on.  The caller closes the session, in ``finally``: a
callback subscriber still alive at exit hangs the interpreter.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import zenoh

from gcs.config import ZenohConfig
from gcs.errors import GcsError

#: The encoding of every gcs payload: JSON text, gcs schema version 1.
SCHEMA_VERSION = 1
ENCODING = f"application/json;gcs/{SCHEMA_VERSION}"


class ZenohError(GcsError):
    """Zenoh could not be configured or the session could not be opened."""


def _multicast_in(text: str) -> bool:
    """Does the JSON5 text mention multicast scouting (so that it decides, not us)?"""
    return re.search(r"\bmulticast\b", text) is not None


def build_config(cfg: ZenohConfig, *, mode: str | None = None, connect: Sequence[str] | None = None,
                 listen: Sequence[str] | None = None) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg``; ``mode``/``connect``/``listen`` override the section's.

    Endpoints from the section are applied when it names some (else ``config_file``'s stay);
    an override is always applied, ``[]`` meaning none.
    """
    operation = "opening Zenoh session"
    text = ""
    try:
        if cfg.config_file:
            path = Path(cfg.config_file)
            try:
                text = path.read_text()
            except OSError as exc:
                raise ZenohError(operation, f"cannot read zenoh.config_file {path}: {exc.strerror or exc}") from None
            try:
                conf = zenoh.Config.from_json5(text)
            except Exception as exc:  # zenoh.ZError, but also a PanicException on odd input
                raise ZenohError(operation, f"zenoh.config_file {path}: {exc}") from None
        else:
            conf = zenoh.Config()
        if not _multicast_in(text):
            conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("mode", json.dumps(mode or cfg.mode))
        # the section's endpoints when it names some; an explicit override always (even [] : none)
        for name, section, override in (("connect", cfg.connect, connect), ("listen", cfg.listen, listen)):
            if override is not None or section:
                conf.insert_json5(f"{name}/endpoints", json.dumps(list(section if override is None else override)))
    except ZenohError:
        raise
    except Exception as exc:
        raise ZenohError(operation, f"bad Zenoh configuration: {exc}") from None
    return conf


def open_session(cfg: ZenohConfig, *, mode: str | None = None, connect: Sequence[str] | None = None,
                 listen: Sequence[str] | None = None) -> zenoh.Session:
    """Open a Zenoh session for ``cfg`` (see :func:`build_config`); close it in ``finally``.

    Raises :class:`ZenohError` (a :class:`~gcs.errors.GcsError`) naming the endpoints when it
    cannot be opened, e.g. a client with no router reachable.
    """
    conf = build_config(cfg, mode=mode, connect=connect, listen=listen)
    try:
        return zenoh.open(conf)
    except Exception as exc:
        where = ", ".join(cfg.connect if connect is None else connect) or (
            f"the endpoints of {cfg.config_file}" if cfg.config_file else "no endpoint")
        raise ZenohError("opening Zenoh session", f"{mode or cfg.mode} to {where}: {exc}") from None
