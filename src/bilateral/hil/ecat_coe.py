"""The CoE mailbox server of one emulated EtherCAT drive (CANopen over EtherCAT, ETG.1000.6):
what the master writes into SM0 in, what the drive answers through SM1 out.

A mailbox is a 6-byte header (length of the data, address, channel/priority, type in the low
nibble with the counter 1..7 above it) and the data; CoE (type 3) data starts with the CoE
header (number, service in the top nibble: 1 emergency, 2 SDO request, 3 SDO response).
Served here:

- SDO upload and download, expedited (up to 4 bytes) and normal, segmented both ways when the
  data does not fit one mailbox (toggle bit checked), and complete access (all subindices of
  an object in one transfer, subindex 0 padded to 16 bits) unless the drive is emulated
  without it (``complete_access=False``: refused with 0x06010000, unsupported access);
- aborts with the CiA 301 / ETG.1000.6 codes (:data:`ABORT`), sent as an abort transfer
  request (CoE service 2);
- EMCY (:func:`emergency`), sent by the emulator when the drive faults or the fault is reset;
- anything else (another mailbox type, an SDO information request) gets a mailbox error.

The object dictionary (:meth:`CoeServer.objects`): identity from the ESI, the PDO mapping
(0x1600/0x1A00) and assignment (0x1C12/0x1C13) writable in PRE-OP but only to the one mapping
rt_ext/ecat_pdo.h defines (another is refused with an abort: the ESC's process data layout is
fixed), the SM types, the sync parameters, the CiA 402 objects and the manufacturer objects
shared with the CAN drive (0x2010 command watchdog, 0x2011 encoder bits, 0x2013 force, 0x2014
command, which only the process data sets).  Values that live in the drive model are read and
written through the ESC emulation's ``drive(slave)`` / ``drive_set(slave, key, value)``; one it
does not publish is refused with a general error (0x08000000).

Not thread-safe: one thread (the emulator's mailbox thread) serves a server.

About 450 lines, one file on purpose: the SDO transfer and the object dictionary it serves are
read together (each abort code is raised where the entry says why), and split they would
share every private helper.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from operator import getitem, setitem
from typing import Any, Protocol

from .ecat_sii import Esi

__all__ = ["ABORT", "MBX_COE", "CoeServer", "DriveAccess", "SdoAbort", "emergency",
           "mailbox"]

MBX_HEADER = struct.Struct("<HHBB")           # length, address, channel/priority, type|counter
MBX_ERR, MBX_COE = 0x00, 0x03
MBXERR_SYNTAX, MBXERR_UNSUPPORTED_PROTOCOL, MBXERR_SERVICE_NOT_SUPPORTED = 0x01, 0x02, 0x04
MBXERR_INVALID_SIZE = 0x08
COE_EMERGENCY, COE_SDO_REQUEST, COE_SDO_RESPONSE = 1, 2, 3
AL_PREOP = 0x02

ABORT = {
    "toggle": 0x05030000,            # toggle bit not alternated
    "command": 0x05040001,           # client/server command specifier not valid
    "unsupported": 0x06010000,       # unsupported access to an object
    "read_only": 0x06010002,         # attempt to write a read-only object
    "no_object": 0x06020000,         # object does not exist in the object dictionary
    "cannot_map": 0x06040041,        # object cannot be mapped to the PDO
    "pdo_length": 0x06040042,        # number and length of objects would exceed PDO length
    "incompatible": 0x06040043,      # general parameter incompatibility
    "length": 0x06070010,            # data type does not match, length does not match
    "no_subindex": 0x06090011,       # subindex does not exist
    "range": 0x06090030,             # value range of parameter exceeded
    "general": 0x08000000,           # general error
    "state": 0x08000022,             # not transferable in the present device state
}

# data types: struct code; "s" visible string
TYPES = {"u8": "<B", "u16": "<H", "u32": "<I", "i8": "<b", "i16": "<h", "i32": "<i",
         "bool": "<B"}
MODE_VOLTAGE = -1                    # 0x6060: the manufacturer-specific voltage mode
SYNC_FREE_RUN, SYNC_DC0 = 0, 2       # 0x1C32:01 / 0x1C33:01 synchronisation types


class SdoAbort(Exception):
    def __init__(self, code: int):
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class DriveAccess(Protocol):
    """What the server needs of the ESC emulation (``_rt.EcatSlaves``)."""

    def drive(self, slave: int) -> dict: ...

    def drive_set(self, slave: int, key: str, value: int) -> None: ...

    def al_status(self, slave: int) -> tuple[int, int]: ...


@dataclass
class Entry:
    """One subindex: its type, who may write it (``ro``, ``rw``, ``preop``: rw in PRE-OP
    only), and how to read and write it."""
    dtype: str
    access: str
    get: Callable[[], Any]
    put: Callable[[Any], None] | None = None

    def encode(self) -> bytes:
        v = self.get()
        return v.encode() if self.dtype == "s" else struct.pack(TYPES[self.dtype], v)

    def size(self) -> int:
        return len(self.encode()) if self.dtype == "s" else struct.calcsize(TYPES[self.dtype])


@dataclass
class Transfer:
    """A segmented SDO transfer under way: download (``data`` so far, ``size`` announced) or
    upload (``data`` still to send); ``toggle`` is the bit the next segment must carry."""
    upload: bool
    index: int
    sub: int
    ca: bool
    data: bytes
    size: int = 0
    toggle: int = 0


def mailbox(kind: int, counter: int, data: bytes) -> bytes:
    """A mailbox of type ``kind`` (counter 1..7) carrying ``data``."""
    return MBX_HEADER.pack(len(data), 0, 0, kind | (counter & 7) << 4) + data


def emergency(counter: int, code: int, register: int, data: bytes = b"") -> bytes:
    """A CoE emergency mailbox: error code, error register, 5 manufacturer bytes."""
    return mailbox(MBX_COE, counter, struct.pack("<HHB5s", COE_EMERGENCY << 12, code,
                                                 register, data[:5]))


class CoeServer:
    """The CoE side of slave ``slave`` (0-based position) of type ``esi`` on ``seg``.

    ``mailbox_size``: SM0/SM1's size (header included); ``complete_access``: serve complete
    access SDOs; ``encoder_bits``: 0x2011; ``cycle_ns``: 0x1C32/0x1C33 cycle time at start."""

    def __init__(self, esi: Esi, slave: int, seg: DriveAccess, *, mailbox_size: int,
                 complete_access: bool = True, encoder_bits: int = 24, cycle_ns: int = 1000000,
                 serial: int | None = None, versions: tuple[str, str] = ("1", "1")):
        self.esi, self.slave, self.seg = esi, slave, seg
        self.capacity = mailbox_size - MBX_HEADER.size
        self.complete_access = complete_access
        self.counter = 0
        self.transfer: Transfer | None = None
        self.sdo_count = {"requests": 0, "aborts": 0}
        rx, tx = esi.rx_pdos[0], esi.tx_pdos[0]
        self.expected = {rx.index: [e.mapping for e in rx.entries],
                         tx.index: [e.mapping for e in tx.entries]}
        self.mapping = {k: list(v) for k, v in self.expected.items()}
        self.assign = {0x1C12: [rx.index], 0x1C13: [tx.index]}
        self.mode = 0
        self.sync = {0x1C32: [SYNC_FREE_RUN, cycle_ns], 0x1C33: [SYNC_FREE_RUN, cycle_ns]}
        self.od = self.objects(encoder_bits, serial if serial is not None else slave + 1,
                               versions)

    # ---- the object dictionary ---------------------------------------------------------

    def _drive(self, key: str) -> Callable[[], Any]:
        def get() -> int:
            value = self.seg.drive(self.slave).get(key)
            if value is None:           # the drive model does not publish it
                raise SdoAbort(ABORT["general"])
            return int(value)
        return get

    def _drive_put(self, key: str) -> Callable[[Any], None]:
        return lambda v: self.seg.drive_set(self.slave, key, int(v))

    def objects(self, encoder_bits: int, serial: int,
                versions: tuple[str, str]) -> dict[int, dict[int, Entry]]:
        e = self.esi

        def const(dtype: str, v: Any) -> Entry:
            return Entry(dtype, "ro", lambda: v)

        def drive(dtype: str, key: str, writable: bool = False) -> Entry:
            return Entry(dtype, "rw" if writable else "ro", self._drive(key),
                         self._drive_put(key) if writable else None)

        od: dict[int, dict[int, Entry]] = {
            0x1000: {0: const("u32", e.profile | 0x00020000)},     # CiA 402, servo drive
            0x1001: {0: drive("u8", "error_register")},
            0x1008: {0: const("s", e.type_name)},
            0x1009: {0: const("s", versions[0])},
            0x100A: {0: const("s", versions[1])},
            0x1018: {0: const("u8", 4), 1: const("u32", e.vendor_id),
                     2: const("u32", e.product_code), 3: const("u32", e.revision),
                     4: const("u32", serial)},
            0x1C00: {0: const("u8", 4), **{i + 1: const("u8", i + 1) for i in range(4)}},
            0x6040: {0: drive("u16", "controlword", writable=True)},
            0x6041: {0: drive("u16", "statusword")},
            0x603F: {0: drive("u16", "error_code")},
            0x6060: {0: Entry("i8", "rw", lambda: self.mode, self._set_mode)},
            0x6061: {0: Entry("i8", "ro", lambda: self.mode)},
            0x6064: {0: drive("i32", "position")},
            0x2010: {0: drive("u16", "watchdog_ms", writable=True)},
            0x2011: {0: const("u8", encoder_bits)},
            0x2013: {0: drive("i16", "force_mv")},
            0x2014: {0: drive("i32", "command_uv")},     # set by the process data only
        }
        for index, values in self.mapping.items():
            od[index] = self._list_object(values, self.expected[index], "u32",
                                          ABORT["cannot_map"])
        for index, values in self.assign.items():
            od[index] = self._list_object(values, list(values), "u16", ABORT["range"])
        for index, sync in self.sync.items():
            od[index] = {0: const("u8", 32),
                         1: Entry("u16", "preop", partial(getitem, sync, 0),
                                  self._set_sync_mode(sync)),
                         2: Entry("u32", "preop", partial(getitem, sync, 1),
                                  partial(setitem, sync, 1)),
                         3: const("u32", 0), 4: const("u16", 0x0005),  # free run, DC SYNC0
                         5: const("u32", 100000), 6: const("u32", 0), 9: const("u32", 0),
                         10: Entry("u32", "ro", partial(getitem, sync, 1)),
                         11: const("u16", 0), 12: const("u16", 0), 32: const("bool", 0)}
        return od

    def _list_object(self, values: list[int], expected: list[int], dtype: str,
                     wrong_entry: int) -> dict[int, Entry]:
        """An array whose subindex 0 counts the valid entries (a PDO mapping or assignment,
        ``values``); entries may be written, and the count set, only to ``expected``'s (the
        ESC's process data layout is fixed): a different entry is refused with abort
        ``wrong_entry``, a partial count as incompatible."""

        def set_count(n: int) -> None:
            if n > len(expected):
                raise SdoAbort(ABORT["pdo_length"])
            if 0 < n < len(expected):
                raise SdoAbort(ABORT["incompatible"])
            values[:] = expected[:n]

        def set_entry(i: int, v: int) -> None:
            if v != expected[i - 1]:
                raise SdoAbort(wrong_entry)

        obj = {0: Entry("u8", "preop", lambda: len(values), set_count)}
        for i in range(1, len(expected) + 1):
            obj[i] = Entry(dtype, "preop", partial(getitem, expected, i - 1),
                           partial(set_entry, i))
        return obj

    def _set_mode(self, v: int) -> None:
        if v != MODE_VOLTAGE:
            raise SdoAbort(ABORT["range"])
        self.mode = v

    @staticmethod
    def _set_sync_mode(sync: list[int]) -> Callable[[int], None]:
        def put(v: int) -> None:
            if v not in (SYNC_FREE_RUN, SYNC_DC0):
                raise SdoAbort(ABORT["range"])
            sync[0] = v
        return put

    # ---- the mailbox -------------------------------------------------------------------

    def next_counter(self) -> int:
        self.counter = self.counter % 7 + 1
        return self.counter

    def handle(self, raw: bytes) -> bytes | None:
        """The answer to the mailbox ``raw`` (what the master wrote into SM0, header first),
        or None when there is none to give."""
        if len(raw) < MBX_HEADER.size:
            return self._mbx_error(MBXERR_SYNTAX)
        length, _address, _channel, kind = MBX_HEADER.unpack_from(raw)
        data = raw[MBX_HEADER.size:MBX_HEADER.size + length]
        if len(data) < length or length > self.capacity:
            return self._mbx_error(MBXERR_INVALID_SIZE)
        if kind & 0x0F != MBX_COE:
            return self._mbx_error(MBXERR_UNSUPPORTED_PROTOCOL)
        if len(data) < 2:
            return self._mbx_error(MBXERR_SYNTAX)
        service = struct.unpack_from("<H", data)[0] >> 12
        if service != COE_SDO_REQUEST:
            return self._mbx_error(MBXERR_SERVICE_NOT_SUPPORTED)
        if len(data) < 3:
            return self._mbx_error(MBXERR_SYNTAX)
        self.sdo_count["requests"] += 1
        sdo = data[2:]
        ccs = sdo[0] >> 5
        if ccs == 4:                    # the master aborts: no answer
            self.transfer = None
            return None
        t = self.transfer
        if t is not None and ccs not in (0, 3):
            self.transfer = t = None    # a new request ends a transfer left unfinished
        try:
            return self._coe(self._sdo(sdo))
        except SdoAbort as e:
            self.transfer = None
            self.sdo_count["aborts"] += 1
            if ccs in (0, 3):           # a segment: the transfer's object, if any
                index, sub = (t.index, t.sub) if t is not None else (0, 0)
            else:
                index, sub = struct.unpack_from("<HB", sdo.ljust(4, b"\0"), 1)
            # an abort is an "abort transfer request" (CoE service 2) from either side, not a
            # response: SOEM tells it from an answer by exactly that
            return self._coe(struct.pack("<BHBI", 0x80, index, sub, e.code), COE_SDO_REQUEST)

    def _coe(self, sdo: bytes, service: int = COE_SDO_RESPONSE) -> bytes:
        return mailbox(MBX_COE, self.next_counter(),
                       struct.pack("<H", service << 12) + sdo.ljust(8, b"\0"))

    def _mbx_error(self, detail: int) -> bytes:
        return mailbox(MBX_ERR, self.next_counter(), struct.pack("<HH", 0x0001, detail))

    def _sdo(self, sdo: bytes) -> bytes:
        cmd = sdo[0]
        ccs = cmd >> 5
        if ccs == 0:
            return self._download_segment(cmd, sdo[1:])
        if ccs == 3:
            return self._upload_segment(cmd)
        if len(sdo) < 8:
            raise SdoAbort(ABORT["command"])
        index, sub = struct.unpack_from("<HB", sdo, 1)
        ca = bool(cmd & 0x10)
        if ca and not self.complete_access:
            raise SdoAbort(ABORT["unsupported"])
        if ca and sub > 1:
            raise SdoAbort(ABORT["unsupported"])
        if ccs == 2:
            return self._upload(index, sub, ca)
        if ccs == 1:
            if cmd & 0x02:                              # expedited
                n = 4 - (cmd >> 2 & 3) if cmd & 0x01 else 4
                self._write(index, sub, ca, sdo[4:4 + n])
                return struct.pack("<BHB", 0x60, index, sub)
            size = struct.unpack_from("<I", sdo, 4)[0] if cmd & 0x01 else len(sdo) - 8
            part = sdo[8:8 + size]
            if len(part) < size:                        # the rest comes in segments
                self.transfer = Transfer(False, index, sub, ca, part, size)
                return struct.pack("<BHB", 0x60, index, sub)
            self._write(index, sub, ca, part)
            return struct.pack("<BHB", 0x60, index, sub)
        raise SdoAbort(ABORT["command"])

    def _download_segment(self, cmd: int, payload: bytes) -> bytes:
        t = self.transfer
        if t is None or t.upload:
            raise SdoAbort(ABORT["command"])
        if cmd & 0x10 != t.toggle:
            raise SdoAbort(ABORT["toggle"])
        last = bool(cmd & 0x01)
        if last and len(payload) == 7:
            payload = payload[:7 - (cmd >> 1 & 7)]
        t.data += payload
        toggle, t.toggle = t.toggle, t.toggle ^ 0x10
        if last or len(t.data) >= t.size:
            self.transfer = None
            if not last or len(t.data) != t.size:
                raise SdoAbort(ABORT["length"])
            self._write(t.index, t.sub, t.ca, t.data)
        return bytes([0x20 | toggle])

    def _upload(self, index: int, sub: int, ca: bool) -> bytes:
        data = self._read(index, sub, ca)
        flag = 0x10 if ca else 0
        if len(data) <= 4 and not ca:
            return struct.pack("<BHB", 0x43 | (4 - len(data)) << 2, index, sub) + data
        room = self.capacity - 2 - 8                    # CoE header, command..size
        head = struct.pack("<BHBI", 0x41 | flag, index, sub, len(data))
        if len(data) <= room:
            return head + data
        self.transfer = Transfer(True, index, sub, ca, data[room:])
        return head + data[:room]

    def _upload_segment(self, cmd: int) -> bytes:
        t = self.transfer
        if t is None or not t.upload:
            raise SdoAbort(ABORT["command"])
        if cmd & 0x10 != t.toggle:
            raise SdoAbort(ABORT["toggle"])
        room = self.capacity - 2 - 1                    # CoE header, command
        part, t.data = t.data[:room], t.data[room:]
        toggle, t.toggle = t.toggle, t.toggle ^ 0x10
        if t.data:
            return bytes([toggle]) + part
        self.transfer = None
        unused = 7 - len(part) if len(part) < 7 else 0
        return bytes([toggle | unused << 1 | 0x01]) + part.ljust(7, b"\0")

    # ---- reading and writing entries ---------------------------------------------------

    def _object(self, index: int) -> dict[int, Entry]:
        obj = self.od.get(index)
        if obj is None:
            raise SdoAbort(ABORT["no_object"])
        return obj

    def _read(self, index: int, sub: int, ca: bool) -> bytes:
        obj = self._object(index)
        if not ca:
            if sub not in obj:
                raise SdoAbort(ABORT["no_subindex"])
            return obj[sub].encode()
        if len(obj) == 1:
            return obj[0].encode()
        n = obj[0].get()
        out = obj[0].encode() + b"\0" if sub == 0 else b""      # subindex 0 as 16 bits
        return out + b"".join(obj[i].encode() for i in sorted(obj) if 1 <= i <= n)

    def _write(self, index: int, sub: int, ca: bool, data: bytes) -> None:
        obj = self._object(index)
        if not ca:
            if sub not in obj:
                raise SdoAbort(ABORT["no_subindex"])
            self._put(obj[sub], data)
            return
        subs = sorted(i for i in obj if i >= 1)
        pos, count = 0, None
        if sub == 0:
            if len(data) < 2:
                raise SdoAbort(ABORT["length"])
            count, pos = data[0], 2
        writes = []
        for i in subs:
            if pos >= len(data) or (count is not None and i > count):
                break
            n = obj[i].size()
            writes.append((obj[i], data[pos:pos + n]))
            pos += n
        if pos != len(data):
            raise SdoAbort(ABORT["length"])
        if sub == 0:
            self._put(obj[0], b"\0")                    # disable, fill in, enable
        for entry, part in writes:
            self._put(entry, part)
        if sub == 0:
            self._put(obj[0], bytes([count or 0]))

    def _put(self, entry: Entry, data: bytes) -> None:
        if entry.access == "ro" or entry.put is None:
            raise SdoAbort(ABORT["read_only"])
        if entry.access == "preop" and self.seg.al_status(self.slave)[0] & 0x0F != AL_PREOP:
            raise SdoAbort(ABORT["state"])
        if entry.dtype == "s":
            entry.put(data.decode("ascii", "replace"))
            return
        if len(data) != entry.size():
            raise SdoAbort(ABORT["length"])
        entry.put(struct.unpack(TYPES[entry.dtype], data)[0])
