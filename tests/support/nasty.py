"""Hostile values the fuzzer plants: strings, encodings, junk bytes and XML entity tricks."""

from __future__ import annotations

from typing import Any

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
