"""MAVLink 2 signing: the key file, and signing set up on a pymavlink ``MAVLink`` object.

``[fleet] signing_key_file`` names a file holding the 32-byte secret key, either as the 32
raw bytes or as 64 hexadecimal digits (whitespace around them ignored).  With it every
packet gcs sends on its MAVLink links is signed (SHA-256, 48-bit signature, a timestamp in
10 µs units since 2015-01-01 that only goes up), so a vehicle that requires signatures
accepts gcs's commands and refuses anyone else's.  Incoming packets are not checked: gcs
listens to everything it can hear (traffic it does not command is still traffic).

The simulator uses :func:`require_signatures` for ``--signing-key-file``: it then refuses
every unsigned (or wrongly signed) command-type message, as a vehicle with signing enforced
does.  Telemetry requests (SET_MESSAGE_INTERVAL) are COMMAND_LONGs too, so a ground station
without the key gets no telemetry from it either.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

from gcs.errors import ConfigError

KEY_BYTES = 32
_EPOCH_2015_S = 1420070400


def load_signing_key(path: str | Path, key: str = "fleet.signing_key_file") -> bytes:
    """The 32-byte key in ``path``; :class:`ConfigError` naming ``key`` if it cannot be read or is malformed."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(key, f"cannot read {p}: {exc.strerror or exc}", "configuration") from None
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text.decode())
    raise ConfigError(key, f"{p} holds {len(data)} bytes: expected the 32-byte key, raw or as 64 hex digits",
                      "configuration")


def _timestamp_now() -> int:
    return int(max(time.time() - _EPOCH_2015_S, 0.0) * 100_000)


def sign_outgoing(mav: Any, secret_key: bytes, link_id: int = 0) -> None:
    """Sign everything ``mav`` packs from now on."""
    mav.signing.secret_key = secret_key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = max(mav.signing.timestamp, _timestamp_now())
    mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True  # what gcs hears is never refused


def require_signatures(mav: Any, secret_key: bytes, refused_ids: Collection[int]) -> None:
    """Make ``mav`` (a parser) refuse unsigned or badly signed messages whose ids are in ``refused_ids``."""
    refused = frozenset(refused_ids)
    allow: Callable[[Any, int], bool] = lambda _mav, msgid: msgid not in refused  # noqa: E731
    mav.signing.secret_key = secret_key
    mav.signing.sign_outgoing = False
    mav.signing.timestamp = max(mav.signing.timestamp, _timestamp_now())
    mav.signing.allow_unsigned_callback = allow
