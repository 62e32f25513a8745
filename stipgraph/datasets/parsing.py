"""What the dataset readers read with: annotation files (XML, line lists) -> their contents, values in them
(XML text, JSON numbers, words of a vocabulary, boxes) -> checked numbers, codes and clipped boxes, or one
InputError line naming the file and the record. The one copy the JAAD, PIE and STIP readers share, so that
every reader refuses the same bad values with the same message."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stipgraph.errors import InputError

MAX_MAGNITUDE = 1e7
"""Largest absolute value of a number field (coordinates, sizes, frame indices, OBD signals)."""

_TOO_LARGE = f"of magnitude at most {MAX_MAGNITUDE:,.0f}"


def show(value: object, limit: int = 60) -> str:
    """repr of a value for a one-line message, cut to about `limit` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def label(text: str) -> str:
    """An identifier from a file as it goes into a record name: verbatim when short and printable."""
    return text if text.isprintable() and len(text) <= 60 else show(text)


def one_line(error: BaseException, limit: int = 200) -> str:
    """An exception's type and text on one line, cut to about `limit` characters."""
    text = " ".join(f"{type(error).__name__}: {error}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_dataset_root(root: Path, dataset: str, folder: str | None = None) -> Path:
    """Refuse a `dataset` root that is not a directory or, with `folder`, has no such folder."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root does not exist", root)
    if folder is not None and not (root / folder).is_dir():
        raise InputError(f"not a {dataset} root: no {folder}/ folder", root)
    return root


def read_text(path: Path) -> str:
    """A text file of lines (split lists, segment lists): UTF-8 with or without a byte-order mark,
    undecodable bytes replaced; a file that cannot be read is one InputError naming it."""
    try:
        return path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as error:
        raise InputError(f"unreadable ({one_line(error)})", path) from None


def parse_xml(path: Path, root_tag: str | None) -> ET.Element:
    """The root element of an XML annotation file, refused when the file is missing, not a regular file
    (a FIFO would block), not well-formed or undecodable, or (with `root_tag`) rooted elsewhere."""
    if not path.exists():
        raise InputError("annotation file is missing", path)
    if not path.is_file():
        raise InputError("annotation path is not a regular file", path)
    try:
        element = ET.parse(path).getroot()
    except ET.ParseError as error:
        raise InputError(f"malformed XML ({one_line(error)})", path) from None
    except (OSError, LookupError, ValueError) as error:  # unreadable, unknown encoding, undecodable bytes
        raise InputError(f"unreadable XML ({one_line(error)})", path) from None
    if root_tag is not None and element.tag != root_tag:
        raise InputError(f"root element is <{label(element.tag)}>, expected <{root_tag}>", path)
    return element


def _text_to_float(value: str | None, path: Path, record: str, name: str) -> float:
    """float() of an XML value, refusing what float() reads but no annotation writes: underscores ('1_0') and
    digits other than ASCII ones (float() reads the Arabic-Indic three as 3.0)."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{name} is {show(value)}, not a number", path, record) from None
    if "_" in str(value) or not str(value).isascii():
        raise InputError(f"{name} is {show(value)}, not a number", path, record)
    return number


def number(value: str | None, path: Path, record: str, name: str) -> float:
    """A number written as XML text, refused unless finite and of magnitude at most `MAX_MAGNITUDE`."""
    result = _text_to_float(value, path, record, name)
    if not math.isfinite(result) or abs(result) > MAX_MAGNITUDE:
        raise InputError(f"{name} is {show(value)}, not a finite number {_TOO_LARGE}", path, record)
    return result


def integer(value: str | None, path: Path, record: str, name: str) -> int:
    """An integer written as XML text ('3' or '3.0'), refused unless of magnitude at most `MAX_MAGNITUDE`."""
    result = _text_to_float(value, path, record, name)
    if not math.isfinite(result) or result != int(result) or abs(result) > MAX_MAGNITUDE:
        raise InputError(f"{name} is {show(value)}, not an integer {_TOO_LARGE}", path, record)
    return int(result)


def json_number(value: Any, path: Path, record: str, name: str) -> float:
    """A JSON number (not a boolean, not a string), refused unless finite and of magnitude at most
    `MAX_MAGNITUDE` (checked before float(), which overflows on a long integer literal)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{name} is {show(value)}, not a number", path, record)
    if abs(value) > MAX_MAGNITUDE or not math.isfinite(value):
        raise InputError(f"{name} is {show(value)}, not a finite number {_TOO_LARGE}", path, record)
    return float(value)


def clip_box(box: tuple[float, float, float, float], width: float, height: float
             ) -> tuple[tuple[float, float, float, float] | None, bool]:
    """A box (x1, y1, x2, y2) clipped to a `width` x `height` image, and whether clipping changed it; the box
    is None when clipping leaves less than a pixel of width or height (nothing left to describe)."""
    x1, y1, x2, y2 = box
    kept = (min(max(x1, 0.0), width), min(max(y1, 0.0), height), min(max(x2, 0.0), width), min(max(y2, 0.0), height))
    if kept == (x1, y1, x2, y2):
        return kept, False
    if kept[2] - kept[0] < 1.0 or kept[3] - kept[1] < 1.0:
        return None, True
    return kept, True


def encode(manifest: Mapping[str, Any], vocabulary: str, value: str | None, path: Path, record: str) -> int:
    """The code of a word of one of a dataset manifest's vocabularies: its index, after the manifest's
    `vocabulary_aliases` map other spellings to it, or the fixed code `ignored_values` gives it."""
    value = (value or "").strip()
    value = manifest.get("vocabulary_aliases", {}).get(vocabulary, {}).get(value, value)
    ignored = manifest.get("ignored_values", {}).get(vocabulary, {})
    if value in ignored:
        return int(ignored[value])
    words = manifest["vocabularies"][vocabulary]
    if value not in words:
        raise InputError(f"{vocabulary} value {show(value)} is not one of {words}", path, record)
    return words.index(value)
