"""Structure-aware mutations: XML elements and attributes, JSON values and keys, replaced, copied,
removed, duplicated, renamed, shuffled or nested deep; each operator returns the mutated document."""

from __future__ import annotations

import copy
import json
import math
import random
import xml.etree.ElementTree as ET
from typing import Any, Callable, Mapping
from xml.sax.saxutils import escape, quoteattr

from support.nasty import NASTY_JSON, NASTY_STRINGS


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


def serialize_xml(root: ET.Element) -> bytes:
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


def json_deep_nesting(document: Any, rng: random.Random) -> bytes:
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
