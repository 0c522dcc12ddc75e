"""Many UDP datagrams in one system call, and their MAVLink packets framed at once (issue 11).

A busy airspace sends tens of thousands of datagrams a second, each one position report.  Read
one ``recvfrom`` at a time and framed in Python, each costs a link thread about 15 µs under the
GIL, which the run loop needs too.  Here:

- :class:`DatagramReader` reads up to ``count`` waiting datagrams with one Linux ``recvmmsg``
  (through ctypes, which releases the GIL for the call) into one preallocated buffer, with each
  datagram's length and sender;
- :func:`frame` (compiled, numba, no GIL) walks every datagram and takes those that are made
  only of whole, unsigned MAVLink 2 packets of known ids whose CRCs check out (the clean ones:
  nearly all of them), giving each packet's place and header.  Every other datagram (MAVLink 1,
  signed, damaged, junk) is left to :class:`~adapters.framing.MavlinkFramer`, which judges it
  exactly as before.

Where ``recvmmsg`` is missing (not Linux), :data:`AVAILABLE` is False and the links read one
datagram at a time, as before.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import itertools
import socket
import sys
from typing import Any

import numba as nb
import numpy as np

from adapters.tlog_kernel import crc_good

_MSG_DONTWAIT = 0x40
_NAME_BYTES = 128  # sockaddr_storage


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.POINTER(_IoVec)), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


def _recvmmsg() -> Any:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(_MMsgHdr), ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_RECVMMSG = _recvmmsg()
AVAILABLE = _RECVMMSG is not None


class DatagramReader:
    """Reads up to ``count`` datagrams of at most ``size`` bytes each, waiting on a non-blocking
    socket, in one call.  Datagram i of the last :meth:`read` is ``data[i * size:i * size +
    lengths[i]]``, from :meth:`source` (i), the address as ``socket.recvfrom`` gives it."""

    def __init__(self, count: int = 64, size: int = 65536) -> None:
        if _RECVMMSG is None:
            raise OSError(errno.ENOSYS, "recvmmsg is not available here")
        self.count, self.size = count, size
        self.data = np.zeros(count * size, dtype=np.uint8)
        self.view = self.data.data  # bytes(view[a:b]): a packet's bytes, cheaply
        self._names = np.zeros((count, _NAME_BYTES), dtype=np.uint8)
        self._iov = (_IoVec * count)()
        self._hdrs = (_MMsgHdr * count)()
        base, names = self.data.ctypes.data, self._names.ctypes.data
        for i in range(count):
            self._iov[i].iov_base = base + i * size
            self._iov[i].iov_len = size
            h = self._hdrs[i].msg_hdr
            h.msg_name = names + i * _NAME_BYTES
            h.msg_namelen = _NAME_BYTES
            h.msg_iov = ctypes.pointer(self._iov[i])
            h.msg_iovlen = 1
        # the headers' fields the kernel writes, as numpy views: reset and read in one step
        raw = np.frombuffer(memoryview(self._hdrs).cast("B"), dtype=np.uint8).reshape(count, ctypes.sizeof(_MMsgHdr))
        at_namelen = _MMsgHdr.msg_hdr.offset + _MsgHdr.msg_namelen.offset
        at_len = _MMsgHdr.msg_len.offset
        self._namelen = raw[:, at_namelen:at_namelen + 4].view(np.uint32)[:, 0]
        self._lengths = raw[:, at_len:at_len + 4].view(np.uint32)[:, 0]
        self.lengths = np.zeros(count, dtype=np.int64)  # of the last read's datagrams
        self._addresses: dict[bytes, Any] = {}

    def read(self, sock: socket.socket) -> int:
        """How many datagrams were waiting (at most ``count``; 0: none).  Raises OSError as
        ``recvfrom`` would (ECONNREFUSED: a udpout destination that is not listening, read as none)."""
        self._namelen[:] = _NAME_BYTES
        assert _RECVMMSG is not None
        got = int(_RECVMMSG(sock.fileno(), self._hdrs, self.count, _MSG_DONTWAIT, None))
        if got < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR, errno.ECONNREFUSED):
                return 0
            raise OSError(err, f"recvmmsg: {errno.errorcode.get(err, err)}")
        self.lengths[:got] = self._lengths[:got]
        return got

    def senders(self, m: int) -> list[tuple[int, int, Any]]:
        """The last read's datagrams ``0..m-1`` as runs of one sender: (first, end, its address)."""
        names, lens = self._names[:m], self._namelen[:m]
        cut = np.flatnonzero((names[1:] != names[:-1]).any(axis=1) | (lens[1:] != lens[:-1])) + 1
        bounds = [0, *cut.tolist(), m]
        return [(a, b, self.source(a)) for a, b in itertools.pairwise(bounds)]

    def datagram(self, i: int) -> bytes:
        start = i * self.size
        return self.data[start:start + int(self.lengths[i])].tobytes()

    def source(self, i: int) -> Any:
        """The sender of datagram i of the last read, as ``recvfrom`` gives it."""
        key = self._names[i, :int(self._namelen[i])].tobytes()
        addr = self._addresses.get(key)
        if addr is None:
            addr = _address(key)
            if len(self._addresses) < 4096:
                self._addresses[key] = addr
        return addr


def _address(name: bytes) -> Any:
    """A sockaddr's bytes as Python's socket module gives the address."""
    family = int.from_bytes(name[:2], sys.byteorder)  # sa_family_t, in the host's order
    if family == socket.AF_INET:
        return socket.inet_ntop(socket.AF_INET, name[4:8]), int.from_bytes(name[2:4], "big")
    if family == socket.AF_INET6:
        return (socket.inet_ntop(socket.AF_INET6, name[8:24]), int.from_bytes(name[2:4], "big"),
                int.from_bytes(name[4:8], "big"), int.from_bytes(name[24:28], "little"))
    return None


# --------------------------------------------------------------------------- framing

CLEAN, SLOW, EMPTY = 0, 1, 2  # what frame says of each datagram


@nb.njit(cache=True, nogil=True)
def walk(data: np.ndarray, pos: int, end: int, extra: np.ndarray, crc_table: np.ndarray,
         cap: int) -> tuple[np.ndarray, int, int]:
    """A stream's run of clean packets from ``pos`` (whole, unsigned MAVLink 2, known ids, CRCs good):
    their int64 columns [offset, length, msgid] (at most ``cap``), how many, and where the run stops
    (the first byte that does not start one; ``end`` if they reach it)."""
    cols = np.empty((3, cap), dtype=np.int64)
    n = 0
    n_extra = extra.shape[0]
    while n < cap and end - pos >= 13 and data[pos] == 0xFD and data[pos + 2] == 0:
        plen = int(data[pos + 1])
        msgid = int(data[pos + 7]) | (int(data[pos + 8]) << 8) | (int(data[pos + 9]) << 16)
        length = 12 + plen
        if plen == 0 or msgid >= n_extra or extra[msgid] < 0 or end - pos < length:
            break
        if not crc_good(data, pos, plen, int(extra[msgid]), crc_table):
            break
        cols[0, n], cols[1, n], cols[2, n] = pos, length, msgid
        n += 1
        pos += length
    return cols[:, :n].copy(), n, pos


@nb.njit(cache=True, nogil=True)
def frame(data: np.ndarray, size: int, lengths: np.ndarray, m: int, extra: np.ndarray,
          crc_table: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Walk datagrams ``0..m-1`` of ``data`` (each at ``i * size``, ``lengths[i]`` bytes).

    ``extra[msgid]`` is a known id's CRC_EXTRA (-1: unknown).  Returns each datagram's kind
    (CLEAN: whole unsigned MAVLink 2 packets of known ids, every CRC good; EMPTY; SLOW: anything
    else, for the per-packet framer), the clean ones' packets as int64 columns [datagram, offset
    in data, length, msgid, sysid, compid], and how many.
    """
    kind = np.zeros(m, dtype=np.uint8)
    cap = m * 2 + 8
    cols = np.empty((6, cap), dtype=np.int64)
    n = 0
    for d in range(m):
        base = d * size
        end = base + lengths[d]
        if end == base:
            kind[d] = EMPTY
            continue
        run, k, stop = walk(data, base, end, extra, crc_table, (end - base) // 13 + 1)
        if stop != end:  # not whole clean packets to its end
            kind[d] = SLOW
            continue
        if n + k > cap:
            cap = 2 * (n + k)
            c2 = np.empty((6, cap), dtype=np.int64)
            c2[:, :n] = cols[:, :n]
            cols = c2
        for r in range(k):
            pos = run[0, r]
            cols[0, n], cols[1, n], cols[2, n], cols[3, n] = d, pos, run[1, r], run[2, r]
            cols[4, n], cols[5, n] = int(data[pos + 5]), int(data[pos + 6])
            n += 1
    return kind, cols[:, :n].copy(), n


def ready() -> None:
    """Build (or load) the compiled walk before anything is timed."""
    frame(np.zeros(16, dtype=np.uint8), 16, np.zeros(1, dtype=np.int64), 1, np.full(1, -1, dtype=np.int64),
          np.zeros(256, dtype=np.int64))
    walk(np.zeros(16, dtype=np.uint8), 0, 16, np.full(1, -1, dtype=np.int64), np.zeros(256, dtype=np.int64), 1)
