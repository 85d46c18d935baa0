"""A device's object dictionary from the vendor's file (EDS, DCF or XDD), and the checks against it.

canopen reads EDS and DCF itself (`canopen.import_od`); XDD (the XML device description of
CiA 311 / ISO 15745, which maxon ships for EPOS4) it does not, so `import_xdd` turns one into the
same `canopen.objectdictionary.ObjectDictionary`. Two XDD dialects are read:

- CiA 311: `CANopenObjectList/CANopenObject` (+ `CANopenSubObject`) with the attributes `index`,
  `name`, `objectType`, `dataType` (CiA 301 type code), `accessType`, `PDOmapping`,
  `defaultValue`, `lowLimit`, `highLimit`;
- maxon's device profile (`ProfileBody_Device_Maxon`): `parameterList/parameter` with `index`,
  `subIndex`, `dataType/type` or a `dataTypeIDRef` into `dataTypeList` (enums and bit structs),
  `flagsIDRef` into `templateList/flags` (`Access` ro/rw/wo, its `WriteRestrictions="PreOP"`,
  `PdoMapping` T/r), `defaultValue`, `allowedValues` (a numeric range or a list of enum entries)
  and a `unit` (label + multiplier, or a `unitPhysicalQuantityIDRef` into `unitsList`; where a
  parameter has both, as 0x6077 has in maxon's files, its own `unit` is the value's). maxon's files
  describe CAN and EtherCAT devices at once: a parameter whose flags say `Fieldbus... type="CAN"
  restrictions="NotAvailable"` is left out, as the device has no such object on CAN; a default or
  allowed values that hold only under a `conditionalSupport` are not the value's own and are skipped.

Beyond canopen's fields every variable gets `pdo_direction` ("tx", "rx", "both" or "") and
`write_restriction` ("PreOP" or None), and a list of allowed values in `value_descriptions`.
One check (`check_object`) then serves every format: existence, data type, access, PDO
mappability, unit (where the file states one) and the range of a value to be written.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

TYPE_CODES = {"BOOLEAN": dt.BOOLEAN, "INTEGER8": dt.INTEGER8, "INTEGER16": dt.INTEGER16,
              "INTEGER32": dt.INTEGER32, "INTEGER64": dt.INTEGER64, "UNSIGNED8": dt.UNSIGNED8,
              "UNSIGNED16": dt.UNSIGNED16, "UNSIGNED32": dt.UNSIGNED32, "UNSIGNED64": dt.UNSIGNED64,
              "REAL32": dt.REAL32, "REAL64": dt.REAL64, "VISIBLE_STRING": dt.VISIBLE_STRING,
              "OCTET_STRING": dt.OCTET_STRING, "UNICODE_STRING": dt.UNICODE_STRING, "DOMAIN": dt.DOMAIN}
TYPE_NAMES = {code: name for name, code in TYPE_CODES.items()}
_UNSIGNED_BY_BITS = {1: dt.BOOLEAN, 8: dt.UNSIGNED8, 16: dt.UNSIGNED16, 32: dt.UNSIGNED32, 64: dt.UNSIGNED64}
_BITS = {dt.BOOLEAN: 1, dt.INTEGER8: 8, dt.UNSIGNED8: 8, dt.INTEGER16: 16, dt.UNSIGNED16: 16,
         dt.INTEGER32: 32, dt.UNSIGNED32: 32, dt.REAL32: 32, dt.INTEGER64: 64, dt.UNSIGNED64: 64,
         dt.REAL64: 64}
_PDO_311 = {"no": "", "default": "both", "optional": "both", "TPDO": "tx", "RPDO": "rx"}


class DictionaryError(ValueError):
    """A dictionary file that cannot be read; the message names the file and what is wrong."""


def load_dictionary(path: str | Path, node_id: int | None = None) -> ObjectDictionary:
    """The object dictionary in an EDS/DCF (canopen) or XDD/XML (`import_xdd`) file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise DictionaryError(f"{path}: no such dictionary file")
    try:
        if suffix in (".eds", ".dcf"):
            od = canopen.import_od(str(path), node_id)
            for var in variables(od):
                var.pdo_direction = "both" if var.pdo_mappable else ""
                var.write_restriction = None
            return od
        if suffix in (".xdd", ".xdc", ".xml"):
            return import_xdd(path)
    except DictionaryError:
        raise
    except Exception as exc:  # configparser, XML and canopen errors all mean "unreadable"
        what = str(exc).replace("\n", " ")
        raise DictionaryError(f"{path}: not a readable {suffix[1:].upper()} file ({what})") from None
    raise DictionaryError(f"{path}: unknown dictionary format {suffix!r}; use .eds, .dcf or .xdd")


def variables(od: ObjectDictionary) -> list[ODVariable]:
    """Every variable of the dictionary, sub-objects included."""
    out = []
    for obj in od.values():
        out.extend(obj.values() if isinstance(obj, (ODRecord, ODArray)) else [obj])
    return out


def absent_why(od: ObjectDictionary, index: int, sub: int, source: str) -> str:
    """How to say that `source` gives the device no object index:sub on CAN."""
    if (index, sub) in getattr(od, "not_on_can", ()):
        return f"{source} has it for EtherCAT only (not available on CAN)"
    return f"not in {source}"


def find(od: ObjectDictionary, index: int, sub: int) -> ODVariable | None:
    """The variable index:sub, or None if the dictionary has no such object or sub-index."""
    obj = od.get(index)
    if obj is None:
        return None
    if isinstance(obj, ODVariable):
        return obj if sub == 0 else None
    try:
        return obj[sub]  # an ODArray makes the members its sub-index 0 announces
    except (KeyError, IndexError, ValueError):
        return None


# ------------------------------------------------------------------ XDD


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _strip_namespaces(root: ET.Element) -> None:
    for element in root.iter():
        element.tag = _local(element.tag)


def _int(text: str | None) -> int | None:
    """An XDD number: 0x.., plain decimal, or CiA 311's bare hex in index/type attributes."""
    if text is None:
        return None
    text = text.strip()
    if not text:
        return None
    try:
        return int(text, 0)
    except ValueError:
        return None


def _hex(text: str) -> int:
    """CiA 311 attributes such as index="1018" and dataType="0007" are hexadecimal without 0x."""
    return int(text, 16) if not text.lower().startswith("0x") else int(text, 0)


def import_xdd(source: str | Path) -> ObjectDictionary:
    """The object dictionary described by an XDD file (CiA 311 or maxon's dialect, see module doc)."""
    try:
        root = ET.parse(str(source)).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DictionaryError(f"{source}: not a readable XDD file ({exc})") from None
    _strip_namespaces(root)
    od = ObjectDictionary()
    od.not_on_can = set()  # (index, sub) the file has for other fieldbuses only (maxon: EtherCAT)
    objects = list(root.iter("CANopenObject"))
    if objects:
        _read_cia311(objects, od)
    else:
        if root.find(".//parameter") is None:
            raise DictionaryError(f"{source}: an XDD without CANopenObjectList or parameterList")
        _MaxonReader(root).read(root, od)
    if not len(od):
        raise DictionaryError(f"{source}: no objects in the XDD")
    return od


def _cia311_variable(element: ET.Element, index: int, sub: int, name: str) -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type = _hex(element.get("dataType", "0007"))
    var.access_type = element.get("accessType", "rw").lower()
    var.pdo_direction = _PDO_311.get(element.get("PDOmapping", "no"), "")
    var.pdo_mappable = bool(var.pdo_direction)
    var.write_restriction = None
    var.default = _int(element.get("defaultValue"))
    var.min = _int(element.get("lowLimit"))
    var.max = _int(element.get("highLimit"))
    return var


def _read_cia311(objects: list[ET.Element], od: ObjectDictionary) -> None:
    for obj in objects:
        index = _hex(obj.get("index", "0"))
        name = obj.get("name", f"0x{index:04X}")
        subs = obj.findall("CANopenSubObject")
        if not subs:
            od.add_object(_cia311_variable(obj, index, 0, name))
            continue
        record = ODRecord(name, index)
        for sub in subs:
            record.add_member(_cia311_variable(sub, index, _hex(sub.get("subIndex", "0")),
                                               sub.get("name", "")))
        od.add_object(record)


@dataclass(frozen=True)
class _Flags:
    access: str
    pdo: str
    restriction: str | None
    on_can: bool = True  # False: `Fieldbus... type="CAN" restrictions="NotAvailable"` (EtherCAT only)


class _MaxonReader:
    """maxon's `ProfileBody_Device_Maxon` XDD: parameters with their types, flags, units, ranges."""

    def __init__(self, root: ET.Element) -> None:
        self.flags: dict[str, _Flags] = {}
        for f in root.iter("flags"):
            access = f.find("Access")
            pdo = (f.findtext("PdoMapping") or "").strip()
            not_on_can = any(_local(c.tag).startswith("Fieldbus") and c.get("type") == "CAN"
                             and c.get("restrictions") == "NotAvailable" for c in f)
            self.flags[f.get("uniqueID", "")] = _Flags(
                (access.text or "rw").strip().lower() if access is not None else "rw",
                {"T": "tx", "t": "tx", "R": "rx", "r": "rx"}.get(pdo, ""),
                access.get("WriteRestrictions") if access is not None else None, not not_on_can)
        self.enums: dict[str, tuple[int, int]] = {}  # enum -> (base type code, bits in a struct)
        self.entries: dict[str, int] = {}  # enum entry -> value
        for e in root.iter("enum"):
            base = TYPE_CODES.get((e.findtext("dataType/type") or "UNSIGNED8").strip(), dt.UNSIGNED8)
            size = e.find("dataType/size")
            in_bits = size is not None and size.get("unit") == "bit"
            bits = int(size.text or 0) if in_bits else _BITS.get(base, 8)
            self.enums[e.get("uniqueID", "")] = (base, bits)
            for entry in e.findall("enumEntry"):
                value = _int(entry.findtext("value"))
                if value is not None:
                    self.entries[entry.get("uniqueID", "")] = value
        self.structs: dict[str, int] = {}
        for s in root.iter("struct"):
            bits = sum(self._bits(v) for v in s.findall("varDeclaration"))
            self.structs[s.get("uniqueID", "")] = _UNSIGNED_BY_BITS.get(bits, dt.DOMAIN)
        self.units: dict[str, tuple[str, float]] = {}
        for q in root.iter("unitPhysicalQuantity"):
            unit = q.find("unit")
            if unit is not None:
                self.units[q.get("uniqueID", "")] = self._unit(unit)

    def _bits(self, declaration: ET.Element) -> int:
        size = declaration.find("dataType/size")
        if size is not None and size.get("unit") == "bit":
            return int(size.text or 0)
        ref = declaration.find("dataTypeIDRef")
        if ref is not None:
            enum = self.enums.get(ref.get("uniqueIDRef", ""))
            return enum[1] if enum else 8
        return _BITS.get(TYPE_CODES.get((declaration.findtext("dataType/type") or "").strip(), 0), 8)

    @staticmethod
    def _unit(unit: ET.Element) -> tuple[str, float]:
        factor = float(unit.findtext("multiplier") or 1.0)
        return ((unit.findtext("label") or "").strip(), factor)

    def _type(self, p: ET.Element) -> int:
        """CiA 301 type code: the base type, an enum's base type, or a bit struct's width."""
        name = p.findtext("dataType/type")
        if name:
            return TYPE_CODES.get(name.strip(), dt.DOMAIN)
        ref = p.find("dataTypeIDRef")
        key = ref.get("uniqueIDRef", "") if ref is not None else ""
        if key in self.enums:
            return self.enums[key][0]
        return self.structs.get(key, dt.DOMAIN)

    def read(self, root: ET.Element, od: ObjectDictionary) -> None:
        structured = {_int(s.findtext("index")): (s.findtext("label") or "").strip()
                      for s in root.iter("structuredParameter")}
        records: dict[int, ODRecord] = {}
        for p in root.iter("parameter"):
            index = _int(p.findtext("index"))
            sub = _int(p.findtext("subIndex"))
            if index is None:
                continue
            if not self._flags(p).on_can:
                od.not_on_can.add((index, sub or 0))
                continue
            var = self._variable(p, index, sub or 0)
            if sub is None or (index not in structured and sub == 0):
                od.add_object(var)
            else:
                if index not in records:
                    records[index] = ODRecord(structured.get(index, f"0x{index:04X}"), index)
                    od.add_object(records[index])
                records[index].add_member(var)

    def _flags(self, p: ET.Element) -> _Flags:
        ref = p.find("flagsIDRef")
        return self.flags.get(ref.get("uniqueIDRef", "") if ref is not None else "", _Flags("rw", "", None))

    def _variable(self, p: ET.Element, index: int, sub: int) -> ODVariable:
        var = ODVariable((p.findtext("label") or p.get("uniqueID", "")).strip(), index, sub)
        var.data_type = self._type(p)
        flags = self._flags(p)
        var.access_type = flags.access
        var.pdo_direction = flags.pdo
        var.pdo_mappable = bool(flags.pdo)
        var.write_restriction = flags.restriction
        default = next((d for d in p.findall("defaultValue") if d.find("conditionalSupportIDRef") is None),
                       None)
        if default is not None:
            entry = default.find("enumEntryIDRef")
            var.default = (self.entries.get(entry.get("uniqueIDRef", "")) if entry is not None
                           else _int(default.text) if var.data_type in _BITS else None)
            if var.data_type == dt.VISIBLE_STRING and entry is None:
                var.default = (default.text or "").strip()
        for allowed in p.findall("allowedValues"):
            if allowed.get("varDeclarationIDRef") or allowed.find("conditionalSupportIDRef") is not None:
                continue  # a bit field's range, or valid only under a condition: not the value's own
            lo = _int(allowed.findtext("range/minValue/value"))
            hi = _int(allowed.findtext("range/maxValue/value"))
            if lo is not None and allowed.find("range/minValue/paramIDRef") is None:
                var.min = lo
            if hi is not None and allowed.find("range/maxValue/paramIDRef") is None and \
                    len(allowed.findall("range/maxValue")) == 1:
                var.max = hi
            for entry in allowed.findall("enumEntryIDRef"):
                key = entry.get("uniqueIDRef", "")
                if key in self.entries:
                    var.add_value_description(self.entries[key], key)
        unit = p.find("unit")
        quantity = p.find("unitPhysicalQuantityIDRef")
        if unit is not None:
            var.unit, var.factor = self._unit(unit)
        elif quantity is not None and quantity.get("uniqueIDRef", "") in self.units:
            var.unit, var.factor = self.units[quantity.get("uniqueIDRef", "")]
        return var


# ------------------------------------------------------------------ checks


def describe(var: ODVariable) -> str:
    """What the file says about a variable, for error messages: type, access, PDO, range, unit."""
    parts = [TYPE_NAMES.get(var.data_type, f"type 0x{var.data_type:04X}"), var.access_type]
    if getattr(var, "write_restriction", None):
        parts.append(f"writable in {var.write_restriction} only")
    direction = getattr(var, "pdo_direction", "both" if var.pdo_mappable else "")
    mappable = {"tx": "TPDO-mappable", "rx": "RPDO-mappable", "both": "PDO-mappable"}
    parts.append(mappable.get(direction, "not PDO-mappable"))
    if var.min is not None or var.max is not None:
        parts.append(f"range {'' if var.min is None else var.min}..{'' if var.max is None else var.max}")
    if var.value_descriptions:
        parts.append("values " + ", ".join(str(v) for v in sorted(var.value_descriptions)))
    if var.unit:
        parts.append(f"unit {var.factor:g} {var.unit}")
    return ", ".join(parts)


def unit_matches(var: ODVariable, label: str, factor: float) -> bool:
    """True if the file states no unit or the same one (labels compared without spaces and dots)."""
    if not var.unit:
        return True
    norm = re.compile(r"[\s.·*]")
    return norm.sub("", var.unit).lower() == norm.sub("", label).lower() and \
        abs(var.factor - factor) <= 1e-9 * max(abs(factor), 1.0)


def value_problem(var: ODVariable, value: int) -> str:
    """Why `value` may not be written to `var` according to the file ("" if it may)."""
    if var.min is not None and value < var.min or var.max is not None and value > var.max:
        lo = "" if var.min is None else _number(var.min)
        hi = "" if var.max is None else _number(var.max)
        return f"value {_number(value)} outside the allowed range {lo}..{hi}"
    if var.value_descriptions and value not in var.value_descriptions:
        allowed = ", ".join(str(v) for v in sorted(var.value_descriptions))
        return f"value {value} not among the allowed values {allowed}"
    return ""


def _number(value: int) -> str:
    """A value for an error line: decimal (currents, times), with the hex beside it where that is
    how such values are written (COB-IDs, mapping entries)."""
    return str(value) if -256 < value < 256 else f"{value} (0x{value & 0xFFFFFFFF:X})"
