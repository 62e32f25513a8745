"""Seeded mutations of annotation files (XML, JSON, line lists) and the oracles that judge a reader on them."""

from __future__ import annotations

import copy
import json
import math
import os
import random
import signal
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from stipgraph.datasets.records import BEHAVIOUR_NAMES, OBJECT_KINDS, TRACK_KINDS
from stipgraph.errors import InputError

NASTY_STRINGS = (
    "",
    " ",
    "0",
    "-0",
    "1",
    "-1",
    "2",
    "-2",
    "1.5",
    "0.49",
    "-1e9",
    "1000001",
    "2e9",
    "2147483647",
    "2147483648",
    "-2147483649",
    "99999999999999999999999999",
    "1e308",
    "-1e308",
    "1e400",
    "1e-320",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "Infinity",
    "0x10",
    "1_000",
    "\u0661\u0662",
    "true",
    "null",
    "None",
    "[]",
    "{}",
    "abc",
    "n/a",
    "__undefined__",
    "crossing",
    "pedestrian",
    "a\nb",
    "\n",
    "\r\n",
    "\t7\t",
    "\u00e9",
    "\u202e",
    "\u2028",
    "\ufeff",
    "\U0001f600",
    "<",
    "&",
    "]]>",
    "%s%n",
    "../../etc/passwd",
    "9" * 5000,
    "x" * 100_000,
)
"""Replacement values for XML attributes, element text and split lines: wrong types, huge, negative,
NaN, inf, empty, control and odd Unicode characters."""

NASTY_JSON: tuple[Any, ...] = (
    None,
    True,
    False,
    0,
    -1,
    1.5,
    -0.0,
    10**30,
    -(10**30),
    2**63,
    1e308,
    float("nan"),
    float("inf"),
    float("-inf"),
    [],
    {},
    [1, 2, 3],
    {"a": 1},
    [[[]]],
    *NASTY_STRINGS,
)
"""Replacement values for JSON: every wrong type, plus NaN/Infinity (which Python's json accepts)."""

ENCODINGS = ("latin-1", "iso-8859-1", "ascii", "utf-16", "utf-8", "windows-1252", "bogus", "big5", "utf-7", "")
"""Encoding names written into XML declarations (some unknown, some multi-byte)."""

JUNK = (
    b"\x00",
    b"\xff",
    b"\xfe\xff",
    b"\xef\xbb\xbf",
    b"\x85",
    b"\xc3",
    b"\xed\xa0\x80",
    b"<",
    b">",
    b"&",
    b'"',
    b"'",
    b"&#0;",
    b"&#x1F;",
    b"&#1114112;",
    b"&undefined;",
    b"<!--",
    b"-->",
    b"]]>",
    b"<![CDATA[",
    b"<x>",
    b"</x>",
    b"<?pi?>",
    b"<!DOCTYPE a>",
    b"{",
    b"}",
    b"[",
    b"]",
    b",",
    b":",
    b"NaN",
    b"\n",
    b"\r",
    b"\t",
)
"""Byte snippets inserted at random places: control bytes, broken UTF-8, markup and JSON punctuation."""

BILLION_LAUGHS = (
    b'<!DOCTYPE %s [<!ENTITY a0 "lollollollollollollollollollol">'
    + b"".join(b'<!ENTITY a%d "%s">' % (i, b"&a%d;" % (i - 1) * 10) for i in range(1, 10))
    + b"]>"
)
EXTERNAL_ENTITY = b'<!DOCTYPE %s [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
FRAME_ATTRIBUTES = ("crossing_point", "decision_point", "critical_point", "exp_start_point")
"""Per-track integer attributes that hold a frame index of the video, or -1."""


@dataclass(frozen=True)
class Mutation:
    """One mutated file: its bytes, the operators applied in order, and the seed that reproduces it."""

    data: bytes
    operators: tuple[str, ...]
    seed: int


def sniff(data: bytes) -> str:
    """Guess the format of an unmutated file: "xml", "json" or "text" (one item a line)."""
    head = data.lstrip()[:1]
    if head == b"<":
        return "xml"
    if head in (b"{", b"["):
        return "json"
    return "text"


# ---------------------------------------------------------------- byte operators (any format)


def _empty(data: bytes, rng: random.Random) -> bytes:
    return b""


def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data))] if data else data


def _flip_bits(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def _replace_bytes(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        out[rng.randrange(len(out))] = rng.choice(b'\x00\xff<>&"/=0123456789-.eE\n{}[],:\x85\xc3')
    return bytes(out)


def _insert_junk(data: bytes, rng: random.Random) -> bytes:
    at = rng.randint(0, len(data))
    return data[:at] + rng.choice(JUNK) * rng.choice((1, 1, 2, 100)) + data[at:]


def _delete_span(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    start = rng.randrange(len(data))
    return data[:start] + data[start + rng.randint(1, max(1, len(data) // 10)) :]


def _duplicate_span(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    start = rng.randrange(len(data))
    end = min(len(data), start + rng.randint(1, max(1, len(data) // 10)))
    return data[:end] + data[start:end] + data[end:]


def _text(data: bytes) -> str:
    return data.decode("utf-8", errors="replace")


def _utf16(data: bytes, rng: random.Random) -> bytes:
    return _text(data).encode(rng.choice(("utf-16", "utf-16-le", "utf-16-be")))


def _utf32(data: bytes, rng: random.Random) -> bytes:
    return _text(data).encode(rng.choice(("utf-32", "utf-32-le")))


def _latin1_odd(data: bytes, rng: random.Random) -> bytes:
    """Latin-1 bytes that are invalid UTF-8 (\\xe9, \\xa0, \\x85, ...) in place of some letters."""
    out = bytearray(data)
    letters = [i for i, byte in enumerate(out) if 97 <= byte <= 122]
    for index in rng.sample(letters, min(len(letters), rng.randint(1, 6))):
        out[index] = rng.choice(b"\xe9\xe8\xa0\x85\xfc\xff\x80\x9d")
    return bytes(out)


def _utf8_bom(data: bytes, rng: random.Random) -> bytes:
    return b"\xef\xbb\xbf" + data


def _declare_encoding(data: bytes, rng: random.Random) -> bytes:
    body = data[data.index(b"?>") + 2 :] if data.startswith(b"<?xml") and b"?>" in data else data
    encoding = rng.choice(ENCODINGS).encode()
    return b'<?xml version="1.0" encoding="' + encoding + b'"?>' + body


def _entity_bomb(data: bytes, rng: random.Random) -> bytes:
    """A DTD with exponential (billion laughs) or external entities, referenced inside the file."""
    start = data.find(b"<")
    name_end = start + 1
    while 0 <= start and name_end < len(data) and data[name_end : name_end + 1] not in b" />\t\n":
        name_end += 1
    if start < 0 or start + 1 == name_end:
        return BILLION_LAUGHS % b"a" + b"<a>&a9;</a>"
    root = data[start + 1 : name_end]
    header, reference = (BILLION_LAUGHS, b"&a9;") if rng.random() < 0.7 else (EXTERNAL_ENTITY, b"&e;")
    body = data[start:]
    close = body.find(b">")
    if close > 0 and body[close - 1 : close] != b"/":
        body = body[: close + 1] + reference + body[close + 1 :]
    return header % root + body


BYTE_OPERATORS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "empty": _empty,
    "truncate": _truncate,
    "flip_bits": _flip_bits,
    "replace_bytes": _replace_bytes,
    "insert_junk": _insert_junk,
    "delete_span": _delete_span,
    "duplicate_span": _duplicate_span,
    "utf16": _utf16,
    "utf32": _utf32,
    "latin1_odd": _latin1_odd,
    "utf8_bom": _utf8_bom,
}
XML_BYTE_OPERATORS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "declare_encoding": _declare_encoding,
    "entity_bomb": _entity_bomb,
}


# ---------------------------------------------------------------- XML tree operators


def _key(element: ET.Element) -> str:
    name = element.get("name")
    return f"{element.tag}[{name}]" if name is not None else str(element.tag)


def _xml_fields(root: ET.Element) -> dict[tuple[str, str], list[ET.Element]]:
    """Distinct fields (element key, '@attribute' or '#text') -> the elements carrying them."""
    fields: dict[tuple[str, str], list[ET.Element]] = {}
    for element in root.iter():
        key = _key(element)
        for name in element.attrib:
            fields.setdefault((key, "@" + name), []).append(element)
        if len(element) == 0 or (element.text or "").strip():
            fields.setdefault((key, "#text"), []).append(element)
    return fields


def _xml_elements(root: ET.Element) -> dict[str, list[tuple[ET.Element, ET.Element]]]:
    """Element key -> (parent, child) pairs for every non-root element."""
    groups: dict[str, list[tuple[ET.Element, ET.Element]]] = {}
    for parent in root.iter():
        for child in parent:
            groups.setdefault(_key(child), []).append((parent, child))
    return groups


def _pick_group(groups: Mapping[Any, list], rng: random.Random) -> Any:
    """Uniform over distinct keys, then over occurrences: rare fields get hit as often as common ones."""
    key = rng.choice(sorted(groups, key=str))
    return rng.choice(groups[key])


def _nasty_for(value: str, rng: random.Random) -> str:
    try:
        number = float(value)
    except ValueError:
        number = None
    if number is not None and math.isfinite(number) and rng.random() < 0.4:
        return repr(rng.choice((-number, number + 1, number - 1, number * 1000, number + 0.5, -number - 1)))
    return rng.choice(NASTY_STRINGS)


def _x_replace_value(root: ET.Element, rng: random.Random) -> bool:
    fields = _xml_fields(root)
    if not fields:
        return False
    key = rng.choice(sorted(fields))
    element = rng.choice(fields[key])
    if key[1] == "#text":
        element.text = _nasty_for(element.text or "", rng)
    else:
        name = key[1][1:]
        element.set(name, _nasty_for(element.get(name, ""), rng))
    return True


def _x_copy_value(root: ET.Element, rng: random.Random) -> bool:
    """A value taken from another field of the same file (an id where a frame belongs, and so on)."""
    fields = _xml_fields(root)
    if not fields:
        return False
    source_key = rng.choice(sorted(fields))
    source = rng.choice(fields[source_key])
    value = source.text or "" if source_key[1] == "#text" else source.get(source_key[1][1:], "")
    target_key = rng.choice(sorted(fields))
    target = rng.choice(fields[target_key])
    if target_key[1] == "#text":
        target.text = value
    else:
        target.set(target_key[1][1:], value)
    return True


def _x_remove_attribute(root: ET.Element, rng: random.Random) -> bool:
    fields = {key: items for key, items in _xml_fields(root).items() if key[1].startswith("@")}
    if not fields:
        return False
    key = rng.choice(sorted(fields))
    rng.choice(fields[key]).attrib.pop(key[1][1:], None)
    return True


def _x_remove_element(root: ET.Element, rng: random.Random) -> bool:
    groups = _xml_elements(root)
    if not groups:
        return False
    parent, child = _pick_group(groups, rng)
    parent.remove(child)
    return True


def _x_duplicate_element(root: ET.Element, rng: random.Random) -> bool:
    groups = _xml_elements(root)
    if not groups:
        return False
    parent, child = _pick_group(groups, rng)
    index = list(parent).index(child)
    for _ in range(rng.choice((1, 1, 1, 2, 10))):
        parent.insert(index + 1, copy.deepcopy(child))
    return True


def _x_shuffle_children(root: ET.Element, rng: random.Random) -> bool:
    parents = [element for element in root.iter() if len(element) > 1]
    if not parents:
        return False
    parent = rng.choice(parents)
    children = list(parent)
    if rng.random() < 0.5:
        children.reverse()
    else:
        rng.shuffle(children)
    parent[:] = children
    return True


def _x_rename(root: ET.Element, rng: random.Random) -> bool:
    """Rename one element (the root included) or one attribute name."""
    fields = _xml_fields(root)
    elements = list(root.iter())
    new_name = rng.choice(("x", "track", "box", "frame", "pedestrian", "attribute", "id", "Track", "ns:box"))
    attribute_fields = [key for key in fields if key[1].startswith("@")]
    if attribute_fields and rng.random() < 0.5:
        key = rng.choice(sorted(attribute_fields))
        element = rng.choice(fields[key])
        value = element.attrib.pop(key[1][1:])
        element.set(new_name.replace(":", "_"), value)
    else:
        rng.choice(elements[:1] * 3 + elements).tag = new_name.replace(":", "_")
    return True


def _x_deep_nesting(root: ET.Element, rng: random.Random) -> bool:
    """Wrap one element in a chain of 10 to 50,000 new elements, or add such a chain as a child."""
    groups = _xml_elements(root)
    depth = rng.choice((10, 100, 1000, 50_000))
    if groups and rng.random() < 0.5:
        parent, child = _pick_group(groups, rng)
        index = list(parent).index(child)
        parent.remove(child)
        top = ET.Element(child.tag if rng.random() < 0.5 else "n")
        parent.insert(index, top)
    else:
        parent = rng.choice(list(root.iter()))
        top = ET.SubElement(parent, rng.choice(("n", "box", "track", "frame", "attribute", "pedestrian")))
        child = None
    bottom = top
    for _ in range(depth - 1):
        bottom = ET.SubElement(bottom, top.tag)
    if child is not None:
        bottom.append(child)
    return True


XML_TREE_OPERATORS: dict[str, Callable[[ET.Element, random.Random], bool]] = {
    "replace_value": _x_replace_value,
    "copy_value": _x_copy_value,
    "remove_attribute": _x_remove_attribute,
    "remove_element": _x_remove_element,
    "duplicate_element": _x_duplicate_element,
    "shuffle_children": _x_shuffle_children,
    "rename": _x_rename,
    "deep_nesting": _x_deep_nesting,
}


def _serialize_xml(root: ET.Element) -> bytes:
    """Serialize without recursion limits getting in the way (ElementTree writes recursively)."""
    try:
        return ET.tostring(root, encoding="utf-8", xml_declaration=False)
    except RecursionError:
        return _serialize_iterative(root)


def _serialize_iterative(root: ET.Element) -> bytes:
    parts: list[str] = []
    stack: list[tuple[ET.Element, bool]] = [(root, False)]
    while stack:
        element, closing = stack.pop()
        if closing:
            parts.append(f"</{element.tag}>")
            parts.append(escape(element.tail or ""))
            continue
        attributes = "".join(f" {name}={quoteattr(value)}" for name, value in element.attrib.items())
        parts.append(f"<{element.tag}{attributes}>" + escape(element.text or ""))
        stack.append((element, True))
        stack.extend((child, False) for child in reversed(list(element)))
    return "".join(parts).encode("utf-8")


# ---------------------------------------------------------------- JSON tree operators


def _json_slots(value: Any, path: tuple = ()) -> list[tuple[tuple, Any]]:
    """Every (path, value) in a JSON document, iteratively."""
    slots: list[tuple[tuple, Any]] = []
    stack = [(path, value)]
    while stack:
        here, item = stack.pop()
        slots.append((here, item))
        if isinstance(item, dict):
            stack.extend((here + (key,), child) for key, child in item.items())
        elif isinstance(item, list):
            stack.extend((here + (index,), child) for index, child in enumerate(item))
    return slots


def _pattern(path: tuple) -> str:
    return "/".join("*" if isinstance(part, int) else str(part) for part in path)


def _json_pick(document: Any, rng: random.Random, containers_only: bool = False) -> tuple | None:
    groups: dict[str, list[tuple]] = {}
    for path, item in _json_slots(document):
        if path and (not containers_only or isinstance(item, (dict, list))):
            groups.setdefault(_pattern(path), []).append(path)
    if not groups:
        return None
    return _pick_group(groups, rng)


def _json_get(document: Any, path: tuple) -> Any:
    for part in path:
        document = document[part]
    return document


def _j_replace_value(document: Any, rng: random.Random) -> Any:
    path = _json_pick(document, rng)
    if path is None:
        return copy.deepcopy(rng.choice(NASTY_JSON))
    value = _json_get(document, path)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and rng.random() < 0.4:
        new = rng.choice((-value, value + 1, value - 1, value * 1000, value + 0.5, str(value)))
    else:
        new = copy.deepcopy(rng.choice(NASTY_JSON))
    _json_get(document, path[:-1])[path[-1]] = new
    return document


def _j_remove(document: Any, rng: random.Random) -> Any:
    path = _json_pick(document, rng)
    if path is None:
        return document
    del _json_get(document, path[:-1])[path[-1]]
    return document


def _j_duplicate(document: Any, rng: random.Random) -> Any:
    path = _json_pick(document, rng)
    if path is None:
        return document
    parent = _json_get(document, path[:-1])
    if isinstance(parent, list):
        for _ in range(rng.choice((1, 1, 2, 10))):
            parent.insert(path[-1] + 1, copy.deepcopy(parent[path[-1]]))
    else:
        parent[_new_key(str(path[-1]), rng)] = copy.deepcopy(parent[path[-1]])
    return document


def _j_rename(document: Any, rng: random.Random) -> Any:
    keyed = [path for path, _ in _json_slots(document) if path and isinstance(path[-1], str)]
    if not keyed:
        return document
    path = rng.choice(keyed)
    parent = _json_get(document, path[:-1])
    parent[_new_key(path[-1], rng)] = parent.pop(path[-1])
    return document


def _new_key(key: str, rng: random.Random) -> str:
    """Another name for a JSON key; numeric keys (frame numbers) get huge, negative or odd numbers."""
    if key.strip().lstrip("-").isdigit() and rng.random() < 0.7:
        number = int(key)
        return rng.choice(
            (str(number * 1000), str(-number - 1), "999999999", "2147483648", "-1", " 1", "1e3", "01", "\u0661")
        )
    return rng.choice(("x", "", "id", "0", key.upper(), key + "_"))


def _j_shuffle(document: Any, rng: random.Random) -> Any:
    lists = [item for _, item in _json_slots(document) if isinstance(item, list) and len(item) > 1]
    if lists:
        rng.shuffle(rng.choice(lists))
    return document


def _j_copy_value(document: Any, rng: random.Random) -> Any:
    source, target = _json_pick(document, rng), _json_pick(document, rng)
    if source is None or target is None or target[: len(source)] == source or source[: len(target)] == target:
        return document
    _json_get(document, target[:-1])[target[-1]] = copy.deepcopy(_json_get(document, source))
    return document


JSON_TREE_OPERATORS: dict[str, Callable[[Any, random.Random], Any]] = {
    "replace_value": _j_replace_value,
    "copy_value": _j_copy_value,
    "remove_element": _j_remove,
    "duplicate_element": _j_duplicate,
    "shuffle_children": _j_shuffle,
    "rename": _j_rename,
}
_NEST_MARK = "\u0000nest\u0000"


def _json_deep_nesting(document: Any, rng: random.Random) -> bytes:
    """Wrap one value in 10 to 100,000 arrays or objects (spliced in as text: json.dumps recurses)."""
    depth = rng.choice((10, 100, 1000, 100_000))
    path = _json_pick(document, rng)
    inner = json.dumps(document if path is None else _json_get(document, path))
    opening, closing = ("[", "]") if rng.random() < 0.5 else ('{"a":', "}")
    nested = opening * depth + inner + closing * depth
    if path is None:
        return nested.encode("utf-8")
    _json_get(document, path[:-1])[path[-1]] = _NEST_MARK
    return json.dumps(document).replace(json.dumps(_NEST_MARK), nested, 1).encode("utf-8")


# ---------------------------------------------------------------- text (one item a line) operators


def _t_lines(data: bytes, rng: random.Random, action: str) -> bytes:
    lines = data.split(b"\n")
    index = rng.randrange(len(lines))
    if action == "remove":
        del lines[index]
    elif action == "duplicate":
        lines.insert(index, lines[index])
    else:
        lines[index] = rng.choice(NASTY_STRINGS + ("video_9999", "video_0001 ", "VIDEO_0001", "video_")).encode(
            "utf-8", errors="surrogatepass"
        )
    return b"\n".join(lines)


TEXT_OPERATORS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "remove_element": lambda data, rng: _t_lines(data, rng, "remove"),
    "duplicate_element": lambda data, rng: _t_lines(data, rng, "duplicate"),
    "replace_value": lambda data, rng: _t_lines(data, rng, "replace"),
}


def operators(fmt: str) -> tuple[str, ...]:
    """Names of the operators available for one format ("xml", "json" or "text")."""
    names = list(BYTE_OPERATORS)
    if fmt == "xml":
        names += list(XML_BYTE_OPERATORS) + list(XML_TREE_OPERATORS)
    elif fmt == "json":
        names += list(JSON_TREE_OPERATORS) + ["deep_nesting"]
    else:
        names += list(TEXT_OPERATORS)
    return tuple(names)


def apply(data: bytes, operator: str, rng: random.Random, fmt: str | None = None) -> bytes:
    """Apply one named operator; a tree operator on bytes that no longer parse falls back to `flip_bits`."""
    fmt = fmt or sniff(data)
    if operator in BYTE_OPERATORS:
        return BYTE_OPERATORS[operator](data, rng)
    if fmt == "xml" and operator in XML_BYTE_OPERATORS:
        return XML_BYTE_OPERATORS[operator](data, rng)
    if fmt == "text" and operator in TEXT_OPERATORS:
        return TEXT_OPERATORS[operator](data, rng)
    if fmt == "xml" and operator in XML_TREE_OPERATORS:
        try:
            root = ET.fromstring(data)
        except (ET.ParseError, ValueError, LookupError):
            return _flip_bits(data, rng)
        try:
            XML_TREE_OPERATORS[operator](root, rng)
        except RecursionError:
            return _flip_bits(data, rng)
        return _serialize_xml(root)
    if fmt == "json" and (operator in JSON_TREE_OPERATORS or operator == "deep_nesting"):
        try:
            document = json.loads(data)
        except (ValueError, RecursionError):
            return _flip_bits(data, rng)
        try:
            if operator == "deep_nesting":
                return _json_deep_nesting(document, rng)
            document = JSON_TREE_OPERATORS[operator](document, rng)
        except RecursionError:
            return _flip_bits(data, rng)
        return json.dumps(document, ensure_ascii=rng.random() < 0.5).encode("utf-8", errors="surrogatepass")
    raise ValueError(f"operator {operator!r} does not apply to format {fmt!r}")


_STRUCTURAL = ("replace_value", "copy_value", "remove_attribute", "remove_element", "duplicate_element", "rename")


def mutate(
    data: bytes,
    seed: int,
    rounds: int | None = None,
    only: Sequence[str] | None = None,
    fmt: str | None = None,
) -> Mutation:
    """Deterministically mutate the bytes of one file: 1-4 rounds (or `rounds`) of operators drawn from
    `only` or from every operator of the format, structural ones weighted up."""
    rng = random.Random(seed)
    fmt = fmt or sniff(data)
    names = tuple(only) if only else operators(fmt)
    weights = [4 if name in _STRUCTURAL else 1 for name in names]
    count = rounds if rounds is not None else rng.choice((1, 1, 1, 2, 2, 3, 4))
    applied = []
    for _ in range(count):
        name = rng.choices(names, weights)[0]
        data = apply(data, name, rng, fmt)
        applied.append(name)
    return Mutation(data=data, operators=tuple(applied), seed=seed)


# ---------------------------------------------------------------- oracles


def _in_vocab(value: int, name: str, manifest: Mapping[str, Any] | None, unknown: bool = False) -> bool:
    """Whether an encoded value is an index of its vocabulary, an ignored value, or -1 where `unknown`."""
    if unknown and value == -1:
        return True
    if manifest is None:
        return True
    if name in manifest.get("binary_traffic_flags", ()):
        return value in (0, 1)
    if name not in manifest.get("vocabularies", {}):
        return True
    ignored = manifest.get("ignored_values", {}).get(name, {}).values()
    return 0 <= value < len(manifest["vocabularies"][name]) or value in ignored


def _track_problems(
    track: Any, video: Any, kinds: Sequence[str], manifest: Mapping[str, Any] | None, person: bool
) -> list[str]:
    name = f"track {track.track_id!r}"
    problems: list[str] = []
    if not isinstance(track.track_id, str) or not track.track_id:
        problems.append(f"{name}: id is not a non-empty string")
    if track.kind not in kinds:
        problems.append(f"{name}: kind {track.kind!r} not in {list(kinds)}")
    frames, boxes, occlusion = (np.asarray(a) for a in (track.frames, track.boxes, track.occlusion))
    length = len(frames)
    if frames.ndim != 1 or not np.issubdtype(frames.dtype, np.integer):
        return problems + [f"{name}: frames are not a 1-D integer array ({frames.dtype}, {frames.shape})"]
    if length and (frames.min() < 0 or frames.max() >= video.n_frames):
        problems.append(f"{name}: frames outside [0, {video.n_frames})")
    if length > 1 and not np.all(np.diff(frames) > 0):
        problems.append(f"{name}: frames not strictly increasing")
    if boxes.shape != (length, 4) or not np.issubdtype(boxes.dtype, np.floating):
        return problems + [f"{name}: boxes shape {boxes.shape} dtype {boxes.dtype}, expected ({length}, 4) floats"]
    if not np.all(np.isfinite(boxes)):
        problems.append(f"{name}: non-finite box coordinate")
    else:
        x1, y1, x2, y2 = boxes.T
        if np.any(x1 < 0) or np.any(y1 < 0) or np.any(x2 > video.width) or np.any(y2 > video.height):
            problems.append(f"{name}: box outside the {video.width}x{video.height} image")
        if np.any(x2 < x1) or np.any(y2 < y1):
            problems.append(f"{name}: box with x2 < x1 or y2 < y1")
    if occlusion.shape != (length,) or (length and (occlusion.min() < 0 or occlusion.max() > 2)):
        problems.append(f"{name}: occlusion not ({length},) values 0..2")
    for label, values in track.behaviour.items():
        values = np.asarray(values)
        if person and label not in BEHAVIOUR_NAMES:
            problems.append(f"{name}: unknown behaviour {label!r}")
        if values.shape != (length,) or not np.issubdtype(values.dtype, np.integer):
            problems.append(f"{name}: behaviour {label} shape {values.shape} dtype {values.dtype}")
        elif not all(_in_vocab(int(v), label, manifest) for v in np.unique(values)):
            problems.append(f"{name}: behaviour {label} value out of range")
    for label, value in track.attributes.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, str, np.integer, np.floating)):
            problems.append(f"{name}: attribute {label} has type {type(value).__name__}")
        elif isinstance(value, (float, np.floating)) and not math.isfinite(value):
            problems.append(f"{name}: attribute {label} is {value}")
        elif isinstance(value, (int, np.integer)):
            if label in FRAME_ATTRIBUTES and not (value == -1 or 0 <= value < video.n_frames):
                problems.append(f"{name}: attribute {label} = {value} is not -1 or a frame")
            elif label == "crossing" and value not in (-1, 0, 1):
                problems.append(f"{name}: attribute crossing = {value}")
            elif label in ("num_lanes", "group_size") and value < 0:
                problems.append(f"{name}: attribute {label} = {value} is negative")
            elif not _in_vocab(int(value), label, manifest):
                problems.append(f"{name}: attribute {label} = {value} out of range")
    return problems


def video_problems(video: Any, manifest: Mapping[str, Any] | None = None) -> list[str]:
    """Everything wrong with one `Video` record (empty when valid); vocabulary-coded values are
    checked against `manifest` when given."""
    problems: list[str] = []
    for field_name in ("n_frames", "width", "height"):
        value = getattr(video, field_name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            return [f"{field_name} = {value!r} is not a positive integer"]
    if not (isinstance(video.fps, (int, float)) and math.isfinite(video.fps) and video.fps > 0):
        problems.append(f"fps = {video.fps!r}")
    if not isinstance(video.clipped_boxes, int) or video.clipped_boxes < 0:
        problems.append(f"clipped_boxes = {video.clipped_boxes!r}")
    ids = [track.track_id for track in video.tracks]
    if len(set(ids)) != len(ids):
        problems.append("duplicate track ids")
    for track in video.tracks:
        problems += _track_problems(track, video, TRACK_KINDS, manifest, person=True)
    for track in video.objects:
        problems += _track_problems(track, video, OBJECT_KINDS, manifest, person=False)
    for name, values in video.context.items():
        values = np.asarray(values)
        if values.shape != (video.n_frames,):
            problems.append(f"context {name}: shape {values.shape}, expected ({video.n_frames},)")
        elif not np.all(np.isfinite(values.astype(np.float64))):
            problems.append(f"context {name}: non-finite value")
        elif values.size and name.endswith("_known") and not set(np.unique(values).tolist()) <= {0, 1}:
            problems.append(f"context {name}: values other than 0/1")
        elif values.size and not all(_in_vocab(int(v), name, manifest) for v in np.unique(values)):
            problems.append(f"context {name}: value out of range")
    for name, value in video.scene.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            problems.append(f"scene {name} = {value!r}")
        elif not _in_vocab(int(value), name, manifest, unknown=True):
            problems.append(f"scene {name} = {value!r}")
    return problems


def error_problems(error: BaseException, path: Any) -> list[str]:
    """Everything wrong with a rejection of the file `path`: it must be an InputError whose message
    is one line and names that file."""
    if not isinstance(error, InputError):
        return [f"{type(error).__name__} instead of InputError: {str(error)[:200]}"]
    message = str(error)
    problems = []
    if "\n" in message or "\r" in message or not message.isprintable():
        problems.append(f"message is not one printable line: {message[:200]!r}")
    if str(path) not in message:
        problems.append(f"message does not name {path}: {message[:200]!r}")
    if len(message) > 2000:
        problems.append(f"message is {len(message)} characters long")
    return problems


def split_problems(splits: Any, videos: Sequence[str], split_names: Sequence[str]) -> list[str]:
    """Everything wrong with a video -> split map: keys must be known videos, values known splits."""
    if not isinstance(splits, dict):
        return [f"splits are a {type(splits).__name__}, not a dict"]
    known = set(videos)
    problems = [f"unknown video {key!r}" for key in splits if key not in known]
    problems += [f"{key!r} in unknown split {value!r}" for key, value in splits.items() if value not in split_names]
    return problems[:5]


class Hang(BaseException):
    """Raised inside a reader that ran past its time limit (a BaseException, so no reader swallows it)."""


@dataclass
class Outcome:
    """How one reader call on one mutated file went."""

    status: str  # "parsed", "rejected" (a clean InputError) or "failed"
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0


def judge(
    read: Callable[[], Any],
    path: str | Path,
    check: Callable[[Any], list[str]],
    timeout: float = 10.0,
) -> Outcome:
    """Call `read()` on a mutated `path`: it must return a result `check` finds nothing wrong with, or
    raise a clean InputError naming `path`; anything else, or running past `timeout` seconds, fails.

    In the main thread a SIGALRM interrupts a reader that hangs in Python code; one stuck inside a
    single C call is caught when that call returns."""
    use_alarm = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")

    def on_alarm(signum: int, frame: Any) -> None:
        raise Hang(f"no result after {timeout} s")

    previous = signal.signal(signal.SIGALRM, on_alarm) if use_alarm else None
    start = time.perf_counter()
    try:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, timeout)
        try:
            result = read()
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
    except Hang as error:
        return Outcome("failed", [f"hang: {error}"], time.perf_counter() - start)
    except Exception as error:  # the point of the oracle: any exception type is judged, not propagated
        problems = error_problems(error, path)
        return Outcome("failed" if problems else "rejected", problems, time.perf_counter() - start)
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, previous)
    seconds = time.perf_counter() - start
    if seconds > timeout:
        return Outcome("failed", [f"hang: took {seconds:.1f} s"], seconds)
    problems = check(result)
    return Outcome("failed" if problems else "parsed", problems, seconds)


class Sandbox:
    """A writable stand-in for a read-only dataset root: a tree of symlinks to its files, in which
    one file at a time is replaced by mutated bytes and then restored."""

    def __init__(self, source: str | Path, dest: str | Path):
        self.source = Path(source).resolve()
        self.root = Path(dest)
        for folder, _, files in os.walk(self.source):
            relative = Path(folder).relative_to(self.source)
            (self.root / relative).mkdir(parents=True, exist_ok=True)
            for name in files:
                os.symlink(Path(folder) / name, self.root / relative / name)

    def write(self, relative: str | Path, data: bytes) -> Path:
        """Replace one file (relative to the root) by `data`; returns its path in the sandbox."""
        path = self.root / relative
        if path.is_symlink() or path.exists():
            path.unlink()
        path.write_bytes(data)
        return path

    def restore(self, relative: str | Path) -> None:
        """Put the original file back (or remove the path if the source has no such file)."""
        path = self.root / relative
        if path.is_symlink() or path.exists():
            path.unlink()
        if (self.source / relative).exists():
            os.symlink(self.source / relative, path)
