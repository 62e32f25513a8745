"""Every dataset reader refuses the same bad values in the same way: a number written `1_0`, `nan`, `inf` or
left empty, and a word outside its vocabulary, each one InputError line naming the file and the record.
The roots are synthetic ones in the real formats, one short video each, edited one value at a time."""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from support.oracles import error_problems

from stipgraph.datasets import jaad, pie, stip
from stipgraph.datasets.synth import generate
from stipgraph.errors import InputError

BAD_NUMBERS = {"1_0": "not a number", "nan": "not a finite number", "inf": "not a finite number", "": "not a number",
               "\u0663": "not a number"}
"""A bad number as the file writes it -> what every reader says of it (float() reads '1_0' as 10 and the
Arabic-Indic digit three as 3.0)."""
BAD_IDS = ["underscore", "nan", "inf", "empty", "non-ascii-digit"]

BAD_WORD = "no-such-word"
PIE_VIDEO = "set01_video_0001"
STIP_SEQUENCE = "synth-town-1"


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One-video synthetic JAAD, PIE and STIP roots (annotations only); copied before each edit."""
    base = tmp_path_factory.mktemp("fields")
    return {fmt: generate(fmt, base / fmt, videos=1, frames=16, write_videos=False) for fmt in ("jaad", "pie", "stip")}


def _copy(sources: dict[str, Path], fmt: str, tmp_path: Path) -> Path:
    return Path(shutil.copytree(sources[fmt], tmp_path / fmt))


def _edit_xml(path: Path, attribute: str, value: str) -> None:
    """Set the first `attribute="..."` of an XML file to `value`."""
    text = path.read_text(encoding="utf-8")
    edited, count = re.subn(rf'\b{attribute}="[^"]*"', f'{attribute}="{value}"', text, count=1)
    assert count == 1, attribute
    path.write_text(edited, encoding="utf-8")


def _edit_element(path: Path, element: str, value: str) -> None:
    """Set the text of the first `<attribute name="element">` of an XML file to `value`."""
    text = path.read_text(encoding="utf-8")
    edited, count = re.subn(rf'(<attribute name="{element}">)[^<]*(<)', rf"\g<1>{value}\g<2>", text, count=1)
    assert count == 1, element
    path.write_text(edited, encoding="utf-8")


def _stip_annotation(root: Path) -> Path:
    return stip.annotation_path(root, STIP_SEQUENCE, "interpolated", "idx00")


def _edit_stip_box(root: Path, value: Any) -> Path:
    """Set x1 of the first box of the front camera's interpolated file to `value` (NaN, Infinity as JSON
    writes them with allow_nan)."""
    path = _stip_annotation(root)
    document = json.loads(path.read_text(encoding="utf-8"))
    first = next(objects for objects in document["frames"].values() if objects)
    first[0]["box"]["x1"] = value
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


def _rejects(read: Callable[[], Any], path: Path, needle: str) -> InputError:
    """`read()` must raise one InputError line naming `path` and a record in it, and saying `needle`."""
    with pytest.raises(InputError) as caught:
        read()
    error = caught.value
    assert error_problems(error, path) == []
    assert error.path == str(path) and error.record, str(error)
    assert str(error).startswith(f"{path}: {error.record}: "), str(error)
    assert needle in error.detail, str(error)
    return error


# ---------------------------------------------------------------- numbers


@pytest.mark.parametrize("bad", list(BAD_NUMBERS), ids=BAD_IDS)
@pytest.mark.parametrize("attribute", ["xtl", "frame"])
def test_jaad_refuses_bad_numbers(sources, tmp_path, bad, attribute):
    root = _copy(sources, "jaad", tmp_path)
    path = jaad.annotation_path(root, "annotations", "video_0001")
    _edit_xml(path, attribute, bad)
    needle = BAD_NUMBERS[bad] if attribute == "xtl" or BAD_NUMBERS[bad] == "not a number" else "not an integer"
    _rejects(lambda: jaad.read_video(root, "video_0001"), path, f"{attribute} is {bad!r}, {needle}")


@pytest.mark.parametrize("bad", list(BAD_NUMBERS), ids=BAD_IDS)
@pytest.mark.parametrize("kind, attribute", [("annotations", "xtl"), ("annotations", "frame"), ("vehicle", "accX")])
def test_pie_refuses_bad_numbers(sources, tmp_path, bad, kind, attribute):
    root = _copy(sources, "pie", tmp_path)
    path = pie.annotation_path(root, kind, PIE_VIDEO)
    _edit_xml(path, attribute, bad)
    needle = BAD_NUMBERS[bad] if attribute != "frame" or BAD_NUMBERS[bad] == "not a number" else "not an integer"
    _rejects(lambda: pie.read_video(root, PIE_VIDEO), path, f"{attribute} is {bad!r}, {needle}")


@pytest.mark.parametrize("bad, shown", [("1_0", "'1_0'"), (float("nan"), "nan"), (float("inf"), "inf"), ("", "''"),
                                        ("\u0663", "'\u0663'")], ids=BAD_IDS)
def test_stip_refuses_bad_numbers(sources, tmp_path, bad, shown):
    root = _copy(sources, "stip", tmp_path)
    path = _edit_stip_box(root, bad)
    needle = BAD_NUMBERS[bad if isinstance(bad, str) else repr(bad)]
    _rejects(lambda: stip.read_video(root, STIP_SEQUENCE), path, f"x1 is {shown}, {needle}")


def test_every_reader_says_the_same_of_the_same_number(sources, tmp_path):
    """'1_0' as a box coordinate: the same words from the JAAD, PIE and STIP readers."""
    jaad_root, pie_root, stip_root = (_copy(sources, fmt, tmp_path) for fmt in ("jaad", "pie", "stip"))
    jaad_path = jaad.annotation_path(jaad_root, "annotations", "video_0001")
    pie_path = pie.annotation_path(pie_root, "annotations", PIE_VIDEO)
    _edit_xml(jaad_path, "xtl", "1_0")
    _edit_xml(pie_path, "xtl", "1_0")
    stip_path = _edit_stip_box(stip_root, "1_0")
    details = {
        _rejects(lambda: jaad.read_video(jaad_root, "video_0001"), jaad_path, "not a number").detail,
        _rejects(lambda: pie.read_video(pie_root, PIE_VIDEO), pie_path, "not a number").detail,
        _rejects(lambda: stip.read_video(stip_root, STIP_SEQUENCE), stip_path, "not a number").detail.replace(
            "x1", "xtl"),
    }
    assert details == {"xtl is '1_0', not a number"}


# ---------------------------------------------------------------- words


def test_jaad_refuses_a_word_outside_its_vocabulary(sources, tmp_path):
    root = _copy(sources, "jaad", tmp_path)
    path = jaad.annotation_path(root, "annotations", "video_0001")
    _edit_element(path, "action", BAD_WORD)
    _rejects(lambda: jaad.read_video(root, "video_0001"), path, f"action value {BAD_WORD!r} is not one of")


def test_pie_refuses_a_word_outside_its_vocabulary(sources, tmp_path):
    root = _copy(sources, "pie", tmp_path)
    path = pie.annotation_path(root, "annotations", PIE_VIDEO)
    _edit_element(path, "action", BAD_WORD)
    _rejects(lambda: pie.read_video(root, PIE_VIDEO), path, f"action value {BAD_WORD!r} is not one of")


def test_stip_refuses_a_split_outside_its_vocabulary(sources, tmp_path):
    root = _copy(sources, "stip", tmp_path)
    path = root / "splits.json"
    document = json.loads(path.read_text(encoding="utf-8"))
    document["default"][BAD_WORD] = document["default"].pop("val")
    path.write_text(json.dumps(document), encoding="utf-8")
    _rejects(lambda: stip.read_splits(root), path, f"split {BAD_WORD!r} is not one of")


def test_jaad_still_reads_the_alias_of_a_word(sources, tmp_path):
    """`vocabulary_aliases` (JAAD's weather 'cloud' -> 'cloudy') go through the shared encoder."""
    root = _copy(sources, "jaad", tmp_path)
    path = jaad.annotation_path(root, "annotations", "video_0001")
    text = path.read_text(encoding="utf-8")
    edited, count = re.subn(r"<weather>[^<]*</weather>", "<weather>cloud</weather>", text, count=1)
    assert count == 1
    path.write_text(edited, encoding="utf-8")
    weather = jaad.read_video(root, "video_0001").scene["weather"]
    assert weather == jaad._manifest()["vocabularies"]["weather"].index("cloudy")
