"""The EtherCAT drive's slave information: the ESI file read (:func:`load_esi`) and the SII
EEPROM image generated from it (:func:`sii_image`), which the ESC emulation
(``_rt.EcatSlaves``) serves through its EEPROM interface (0x0500-0x050F).

The image follows ETG.1000.6 / ETG.2010, in 16-bit little-endian words:

- 0x00-0x07, the ESC configuration area (the ESI's ConfigData: PDI control, PDI configuration,
  SYNC impulse length, PDI configuration 2, station alias), its CRC-8 at word 7 (polynomial
  x^8+x^2+x+1, initial value 0xFF, over the 14 bytes of words 0-6, as the ESC checks it);
- 0x08 vendor id, 0x0A product code, 0x0C revision, 0x0E serial number (32 bits each);
- 0x14-0x17 the bootstrap mailbox (none: zero), 0x18-0x1B the standard receive mailbox
  (SM0: offset, size) and send mailbox (SM1), 0x1C the mailbox protocols (CoE, bit 2);
- 0x3E the EEPROM size (in kbit, minus one), 0x3F the SII version (1);
- from 0x40 the categories, each a type word, a length word (in words) and the data: strings
  (10), general (30), FMMU (40), SyncM (41), TxPDO (50), RxPDO (51), then 0xFFFF.

SOEM (ethercatconfig.c, ethercatmain.c) reads exactly these: the identity and mailbox words by
address, then walks the categories for the name (string 1), the CoE details (general + 5), the
SM and FMMU layout and, without CoE mapping, the PDO bit sizes.  :func:`read_sii` walks an image
the same way, for the tests.

Pure data: no I/O beyond reading the ESI file.
"""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

__all__ = ["ESI_PATH", "Esi", "EsiEntry", "EsiPdo", "EsiSm", "crc8", "load_esi", "read_sii",
           "sii_image"]

ESI_PATH = Path(__file__).parent.parent / "bus" / "ethercat" / "bilateral-drive.xml"

# SII word addresses (ETG.2010 table 2)
W_CHECKSUM, W_VENDOR, W_PRODUCT, W_REVISION, W_SERIAL = 0x07, 0x08, 0x0A, 0x0C, 0x0E
W_BOOT_MBX, W_STD_MBX, W_MBX_PROTOCOL = 0x14, 0x18, 0x1C
W_SIZE, W_VERSION, W_CATEGORIES = 0x3E, 0x3F, 0x40
CAT_STRINGS, CAT_GENERAL, CAT_FMMU, CAT_SYNCM, CAT_TXPDO, CAT_RXPDO, CAT_END = (
    10, 30, 40, 41, 50, 51, 0xFFFF)
MBX_PROTO_COE = 0x0004
# general category, CoE details bits
COE_SDO, COE_SDO_INFO, COE_PDO_ASSIGN, COE_PDO_CONFIG, COE_UPLOAD_AT_START, COE_COMPLETE = (
    0x01, 0x02, 0x04, 0x08, 0x10, 0x20)
# FMMU category usage bytes, SyncM category type bytes
FMMU_USAGE = {"Outputs": 1, "Inputs": 2, "MBoxState": 3}
SM_TYPE = {"MBoxOut": 1, "MBoxIn": 2, "Outputs": 3, "Inputs": 4}
# PDO category flags: PdoMandatory, PdoDefault, PdoFixedContent
PDO_MANDATORY, PDO_DEFAULT, PDO_FIXED = 0x0001, 0x0002, 0x0010
# ESI data type names -> CoE data type indices (ETG.1020 / CiA 301)
DATA_TYPES = {"BOOL": 0x0001, "SINT": 0x0002, "INT": 0x0003, "DINT": 0x0004, "USINT": 0x0005,
              "UINT": 0x0006, "UDINT": 0x0007}


@dataclass(frozen=True)
class EsiEntry:
    index: int
    subindex: int
    bits: int
    name: str
    data_type: str

    @property
    def mapping(self) -> int:
        """The entry as a PDO mapping object's value: index, subindex, bit length."""
        return (self.index << 16) | (self.subindex << 8) | self.bits


@dataclass(frozen=True)
class EsiPdo:
    index: int
    sm: int
    name: str
    entries: tuple[EsiEntry, ...]
    mandatory: bool
    fixed: bool

    @property
    def bits(self) -> int:
        return sum(e.bits for e in self.entries)


@dataclass(frozen=True)
class EsiSm:
    start: int
    size: int
    control: int
    enable: int
    kind: str               # MBoxOut, MBoxIn, Outputs, Inputs


@dataclass(frozen=True)
class Esi:
    """One device of an ESI file, the parts the SII and the CoE server need."""
    vendor_id: int
    vendor_name: str
    product_code: int
    revision: int
    type_name: str
    name: str
    group: str
    profile: int
    fmmus: tuple[str, ...]
    sms: tuple[EsiSm, ...]
    rx_pdos: tuple[EsiPdo, ...]
    tx_pdos: tuple[EsiPdo, ...]
    coe: dict[str, bool] = field(default_factory=dict)
    dc_assign_activate: int = 0
    eeprom_bytes: int = 2048
    config_data: bytes = b""

    @property
    def coe_details(self) -> int:
        """The general category's CoE details byte (SDO is implied by a CoE element)."""
        c = self.coe
        return (COE_SDO | (COE_SDO_INFO if c.get("SdoInfo") else 0)
                | (COE_PDO_ASSIGN if c.get("PdoAssign") else 0)
                | (COE_PDO_CONFIG if c.get("PdoConfig") else 0)
                | (COE_UPLOAD_AT_START if c.get("PdoUpload") else 0)
                | (COE_COMPLETE if c.get("CompleteAccess") else 0))

    def sm(self, kind: str) -> EsiSm:
        return next(s for s in self.sms if s.kind == kind)


def _num(text: str | None) -> int:
    """An ESI number: decimal or #x hex."""
    t = (text or "").strip()
    return int(t[2:], 16) if t[:2].lower() == "#x" else int(t, 0)


def _flag(v: str | None) -> bool:
    return (v or "").strip().lower() in ("1", "true")


def _text(el: ET.Element, tag: str) -> str:
    found = el.find(tag)
    return (found.text or "").strip() if found is not None else ""


def _pdo(el: ET.Element) -> EsiPdo:
    entries = tuple(EsiEntry(_num(_text(e, "Index")), _num(_text(e, "SubIndex") or "0"),
                             _num(_text(e, "BitLen")), _text(e, "Name"), _text(e, "DataType"))
                    for e in el.findall("Entry"))
    return EsiPdo(_num(_text(el, "Index")), _num(el.get("Sm")), _text(el, "Name"), entries,
                  _flag(el.get("Mandatory")), _flag(el.get("Fixed")))


def load_esi(path: Path | str = ESI_PATH) -> Esi:
    """The (first) device of the ESI file at ``path``; ValueError if it lacks what the SII
    needs."""
    from ..bus.ethercat.master import ESI_MAX_BYTES
    from ..config.yaml_source import read_bounded

    def fail(problem: str) -> NoReturn:
        raise ValueError(f"{path}: {problem}")

    root = ET.fromstring(read_bounded(str(path), ESI_MAX_BYTES, "an ESI (XML) file", fail))
    dev = root.find("Descriptions/Devices/Device")
    if dev is None:
        raise ValueError(f"{path}: no Descriptions/Devices/Device")
    typ = dev.find("Type")
    if typ is None:
        raise ValueError(f"{path}: the device has no Type")
    sms = tuple(EsiSm(_num(s.get("StartAddress")), _num(s.get("DefaultSize") or "0"),
                      _num(s.get("ControlByte")), _num(s.get("Enable") or "1"),
                      (s.text or "").strip())
                for s in dev.findall("Sm"))
    coe_el = dev.find("Mailbox/CoE")
    coe = {k: _flag(v) for k, v in coe_el.attrib.items()} if coe_el is not None else {}
    dc = [m for m in dev.findall("Dc/OpMode") if _num(_text(m, "AssignActivate") or "0")]
    eeprom = dev.find("Eeprom")
    return Esi(
        vendor_id=_num(_text(root, "Vendor/Id")), vendor_name=_text(root, "Vendor/Name"),
        product_code=_num(typ.get("ProductCode")), revision=_num(typ.get("RevisionNo")),
        type_name=(typ.text or "").strip(), name=_text(dev, "Name"),
        group=_text(dev, "GroupType"), profile=_num(_text(dev, "Profile/ProfileNo") or "0"),
        fmmus=tuple((f.text or "").strip() for f in dev.findall("Fmmu")), sms=sms,
        rx_pdos=tuple(_pdo(p) for p in dev.findall("RxPdo")),
        tx_pdos=tuple(_pdo(p) for p in dev.findall("TxPdo")), coe=coe,
        dc_assign_activate=_num(_text(dc[0], "AssignActivate")) if dc else 0,
        eeprom_bytes=_num(_text(eeprom, "ByteSize")) if eeprom is not None else 2048,
        config_data=bytes.fromhex(_text(eeprom, "ConfigData")) if eeprom is not None else b"")


def crc8(data: bytes) -> int:
    """CRC-8, polynomial 0x07, initial value 0xFF, not reflected: the ESC's check of the SII
    configuration area."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _category(kind: int, data: bytes) -> bytes:
    if len(data) % 2:
        data += b"\0"
    return struct.pack("<HH", kind, len(data) // 2) + data


def _pdo_category(pdos: tuple[EsiPdo, ...], string: dict[str, int]) -> bytes:
    out = b""
    for p in pdos:
        flags = (PDO_MANDATORY if p.mandatory else 0) | PDO_DEFAULT | (PDO_FIXED if p.fixed else 0)
        out += struct.pack("<HBBBBH", p.index, len(p.entries), p.sm, 0, string[p.name], flags)
        for e in p.entries:
            out += struct.pack("<HBBBBH", e.index, e.subindex, string[e.name],
                               DATA_TYPES[e.data_type], e.bits, 0)
    return out


def sii_image(esi: Esi, serial: int = 0, alias: int = 0, complete_access: bool = True) -> bytes:
    """The SII EEPROM image of one slave of type ``esi``, ``esi.eeprom_bytes`` long (padded
    with 0xFF, as an erased EEPROM reads), with serial number ``serial`` and configured station
    alias ``alias``.  ``complete_access=False``: a firmware without SDO complete access, whose
    CoE details say so (a master then does not try it)."""
    config = bytearray(esi.config_data[:14].ljust(14, b"\0"))
    struct.pack_into("<H", config, 8, alias)
    words = bytearray(W_CATEGORIES * 2)
    words[0:14] = config
    struct.pack_into("<H", words, W_CHECKSUM * 2, crc8(bytes(config)))
    struct.pack_into("<IIII", words, W_VENDOR * 2, esi.vendor_id, esi.product_code,
                     esi.revision, serial)
    out_mbx, in_mbx = esi.sm("MBoxOut"), esi.sm("MBoxIn")
    struct.pack_into("<HHHH", words, W_STD_MBX * 2, out_mbx.start, out_mbx.size, in_mbx.start,
                     in_mbx.size)
    struct.pack_into("<H", words, W_MBX_PROTOCOL * 2, MBX_PROTO_COE if esi.coe else 0)
    struct.pack_into("<HH", words, W_SIZE * 2, esi.eeprom_bytes * 8 // 1024 - 1, 1)

    names = [esi.type_name, esi.group, esi.name]
    for p in esi.rx_pdos + esi.tx_pdos:
        names += [p.name] + [e.name for e in p.entries]
    strings: list[str] = []
    for n in names:
        if n not in strings:
            strings.append(n)
    string = {s: i + 1 for i, s in enumerate(strings)}
    encoded = [s.encode("ascii") for s in strings]
    if any(len(s) > 255 for s in encoded) or len(encoded) > 255:
        raise ValueError("SII strings: at most 255 of at most 255 characters")
    str_data = bytes([len(encoded)]) + b"".join(bytes([len(s)]) + s for s in encoded)

    general = bytearray(32)
    general[0], general[3] = string[esi.group], string[esi.type_name]   # group, name
    general[5] = (esi.coe_details & ~(0 if complete_access else COE_COMPLETE)) if esi.coe else 0
    general[16:18] = struct.pack("<H", 0x0011)      # ports 0 and 1: MII (the 'YY' physics)
    fmmu = bytes(FMMU_USAGE[f] for f in esi.fmmus)
    syncm = b"".join(struct.pack("<HHBBBB", s.start, s.size, s.control, 0, s.enable,
                                 SM_TYPE[s.kind]) for s in esi.sms)
    cats = (_category(CAT_STRINGS, str_data) + _category(CAT_GENERAL, bytes(general))
            + _category(CAT_FMMU, fmmu) + _category(CAT_SYNCM, syncm)
            + _category(CAT_TXPDO, _pdo_category(esi.tx_pdos, string))
            + _category(CAT_RXPDO, _pdo_category(esi.rx_pdos, string))
            + struct.pack("<H", CAT_END))
    image = bytes(words) + cats
    if len(image) > esi.eeprom_bytes:
        raise ValueError(f"SII image of {len(image)} bytes exceeds the {esi.eeprom_bytes}-byte "
                         "EEPROM")
    return image.ljust(esi.eeprom_bytes, b"\xff")


def read_sii(image: bytes) -> dict:
    """Decode an SII image as a master reads it: identity and mailbox words, then the
    categories by type ({type: data}); for the tests."""
    w = struct.unpack_from("<64H", image)
    info: dict = {
        "crc_ok": crc8(image[:14]) == w[W_CHECKSUM] & 0xFF,
        "vendor_id": w[W_VENDOR] | w[W_VENDOR + 1] << 16,
        "product_code": w[W_PRODUCT] | w[W_PRODUCT + 1] << 16,
        "revision": w[W_REVISION] | w[W_REVISION + 1] << 16,
        "serial": w[W_SERIAL] | w[W_SERIAL + 1] << 16,
        "rx_mailbox": (w[W_STD_MBX], w[W_STD_MBX + 1]),
        "tx_mailbox": (w[W_STD_MBX + 2], w[W_STD_MBX + 3]),
        "mailbox_protocols": w[W_MBX_PROTOCOL], "size_kbit": w[W_SIZE] + 1,
        "version": w[W_VERSION], "categories": {},
    }
    a = W_CATEGORIES * 2
    while a + 2 <= len(image):
        kind, = struct.unpack_from("<H", image, a)
        if kind == CAT_END:
            break
        n, = struct.unpack_from("<H", image, a + 2)
        info["categories"][kind] = image[a + 4:a + 4 + 2 * n]
        a += 4 + 2 * n
    return info
