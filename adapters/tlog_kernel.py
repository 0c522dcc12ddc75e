"""The compiled walk of the tlog reader's fast path (issue 11): frames a run of records at once.

:meth:`adapters.tlog.TlogReader.blocks` hands the bytes in its buffer to :func:`scan`, which
walks the records from a position for as long as each one is on the reader's fast path: an
8-byte big-endian timestamp at most one step (1 s) after the latest time so far, then an
unsigned MAVLink 2 packet whose header is plausible (incompat flags 0, a payload of at least
one byte, whole in the buffer), of a known id, whose CRC (X.25 over the header after the magic,
the payload and the id's CRC_EXTRA) checks out, and not from the excluded (system, component)
(gcs's own packets, which move no clock).  It stops at the first record that is not, and the
reader's per-record path judges that one exactly as before (garbage, bad CRC, a time jump, a
signed or MAVLink 1 packet, an unknown id...).

The payload of each record of a hot message (a non-zero ``size``) is copied into a row of a
zero-filled matrix, which restores the trailing zero bytes that MAVLink 2 trims: the rows are
the messages' full wire payloads, to be viewed as numpy structured arrays
(:meth:`adapters.decode.Translator.translate_block`).  A payload longer than the dialect's (a
newer dialect's extension fields) is cut to it, as pymavlink's decoder does.  Compiled with
numba (``cache=True``); the GIL is released while it runs.
"""

from __future__ import annotations

import numba as nb
import numpy as np

PAYLOAD_COLUMNS = 40  # bytes per payload row: at least the longest hot payload (ADSB_VEHICLE: 38)


@nb.njit(cache=True, nogil=True)
def crc_good(buf: np.ndarray, p: int, plen: int, extra: int, crc_table: np.ndarray) -> bool:
    """Whether the MAVLink 2 packet at ``buf[p]`` (payload ``plen`` bytes, the id's CRC_EXTRA
    ``extra``) has a good CRC: X.25 over the header after the magic, the payload and CRC_EXTRA."""
    crc = 0xFFFF
    for k in range(p + 1, p + 10 + plen):
        crc = (crc >> 8) ^ int(crc_table[(crc ^ int(buf[k])) & 0xFF])
    crc = (crc >> 8) ^ int(crc_table[(crc ^ extra) & 0xFF])
    return crc == (int(buf[p + 10 + plen]) | (int(buf[p + 11 + plen]) << 8))


@nb.njit(cache=True, nogil=True)
def scan(buf: np.ndarray, pos: int, stop_at: int, end: int, lo_us: int, hi_us: int, prev_us: int, step_us: int,
         crc_table: np.ndarray, extra: np.ndarray, size: np.ndarray, ex_sys: int, ex_comp: int,
         cap: int) -> tuple[int, int, int, int, np.ndarray, np.ndarray]:
    """Walk the fast-path records from ``pos`` (none starting past ``stop_at``; ``cap``: the first guess of how many).

    ``extra[msgid]`` is a known id's CRC_EXTRA (-1: unknown), ``size[msgid]`` a hot id's full
    payload length (0: not hot, its payload is not copied).  ``lo_us`` is the latest time so far (``hi_us`` = ``lo_us + step_us``), ``prev_us``
    the last record's.  Returns (records, the position after them, the latest time, the last
    record's time, their int64 columns [offset, time_us, msgid, sysid, compid, payload length]
    (6, records), their payloads (records, PAYLOAD_COLUMNS), zero-padded).
    """
    cols = np.empty((6, cap), dtype=np.int64)
    payload = np.zeros((cap, PAYLOAD_COLUMNS), dtype=np.uint8)
    m = 0
    n_extra = extra.shape[0]
    while pos <= stop_at and end - pos >= 18:
        ts = 0
        for k in range(8):
            ts = (ts << 8) | int(buf[pos + k])
        if ts < lo_us or ts > hi_us:
            break
        p = pos + 8
        if buf[p] != 0xFD or buf[p + 2] != 0:
            break
        plen = int(buf[p + 1])
        msgid = int(buf[p + 7]) | (int(buf[p + 8]) << 8) | (int(buf[p + 9]) << 16)
        if msgid >= n_extra or extra[msgid] < 0 or plen == 0:
            break
        length = 12 + plen
        if end - p < length:
            break
        sysid, compid = int(buf[p + 5]), int(buf[p + 6])
        if sysid == ex_sys and compid == ex_comp:
            break
        if not crc_good(buf, p, plen, int(extra[msgid]), crc_table):
            break
        if m == cap:  # grow both by half again
            cap = cap + cap // 2 + 16
            c2 = np.empty((6, cap), dtype=np.int64)
            c2[:, :m] = cols[:, :m]
            p2 = np.zeros((cap, PAYLOAD_COLUMNS), dtype=np.uint8)
            p2[:m] = payload[:m]
            cols, payload = c2, p2
        cols[0, m], cols[1, m], cols[2, m], cols[3, m], cols[4, m], cols[5, m] = pos, ts, msgid, sysid, compid, plen
        take = min(plen, size[msgid])
        for k in range(take):
            payload[m, k] = buf[p + 10 + k]
        if ts > lo_us:
            lo_us = ts
            hi_us = ts + step_us
        prev_us = ts
        m += 1
        pos = p + length
    return m, pos, lo_us, prev_us, cols[:, :m].copy(), payload[:m].copy()


def ready() -> None:
    """Build (or load) the compiled walk before anything is timed."""
    z = np.zeros(64, dtype=np.uint8)
    scan(z, 0, 0, 0, 0, 0, 0, 1, np.zeros(256, dtype=np.int64), np.full(1, -1, dtype=np.int64),
         np.zeros(1, dtype=np.int64), 255, 190, 1)
