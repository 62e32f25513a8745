"""Seeded mutations of annotation files (XML, JSON, line lists): byte- and text-level operators and the
dispatcher (`operators`, `apply`, `mutate`); structure-aware operators live in `mutate_structure`."""

from __future__ import annotations

import json
import random
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Callable, Sequence

from support.mutate_structure import (
    JSON_TREE_OPERATORS,
    XML_TREE_OPERATORS,
    json_deep_nesting,
    serialize_xml,
)
from support.nasty import (
    BILLION_LAUGHS,
    ENCODINGS,
    EXTERNAL_ENTITY,
    JUNK,
    NASTY_STRINGS,
)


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
        return serialize_xml(root)
    if fmt == "json" and (operator in JSON_TREE_OPERATORS or operator == "deep_nesting"):
        try:
            document = json.loads(data)
        except (ValueError, RecursionError):
            return _flip_bits(data, rng)
        try:
            if operator == "deep_nesting":
                return json_deep_nesting(document, rng)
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
