"""Rebuild `stipgraph/data/jaad_demo.tar.gz` from a JAAD 2.0 clone: the default train and val videos'
annotation files, byte for byte, in a deterministic archive (sorted members, fixed mtime, owner 0/0).

    python benchmarks/bundle_jaad.py --source /path/to/JAAD --out stipgraph/data/jaad_demo.tar.gz
    python benchmarks/bundle_jaad.py --source /path/to/JAAD --no-appearance --out old.tar.gz   # the bundle before issue 26

The same source gives the same bytes: a GNU tar (folders r-x, files r--, the top folder and the
empty test.txt writable by the owner, every mtime 2026-01-01 00:00 UTC), then `gzip -9 -n` (no
name, mtime 0); with `--no-appearance` that is byte for byte the archive of before issue 26. The folders without `--no-appearance`: annotations, annotations_appearance,
annotations_attributes, annotations_traffic, annotations_vehicle; `split_ids/default/` holds
the source's train.txt and val.txt and an empty test.txt.
"""

from __future__ import annotations

import argparse
import io
import shutil
import subprocess
import tarfile
from pathlib import Path

TOP = "jaad_demo"
MTIME = 1767225600  # 2026-01-01 00:00:00 UTC
FOLDERS = {  # archive folder -> file name template
    "annotations": "{video}.xml",
    "annotations_appearance": "{video}_appearance.xml",
    "annotations_attributes": "{video}_attributes.xml",
    "annotations_traffic": "{video}_traffic.xml",
    "annotations_vehicle": "{video}_vehicle.xml",
}


def _member(name: str, mode: int, data: bytes | None = None) -> tuple[tarfile.TarInfo, bytes | None]:
    info = tarfile.TarInfo(name)
    info.mode, info.mtime, info.uid, info.gid, info.uname, info.gname = mode, MTIME, 0, 0, "", ""
    if data is None:
        info.type = tarfile.DIRTYPE
    else:
        info.size = len(data)
    return info, data


def members(source: Path, appearance: bool = True) -> list[tuple[tarfile.TarInfo, bytes | None]]:
    """Every member of the archive, sorted by name."""
    splits = source / "split_ids" / "default"
    lists = {split: (splits / f"{split}.txt").read_bytes() for split in ("train", "val")}
    videos = sorted(line.strip() for text in lists.values() for line in text.decode("utf-8").splitlines() if line.strip())
    found = [_member(TOP, 0o755), _member(f"{TOP}/LICENSE", 0o444, (source / "LICENSE").read_bytes()),
             _member(f"{TOP}/split_ids", 0o555), _member(f"{TOP}/split_ids/default", 0o555),
             _member(f"{TOP}/split_ids/default/test.txt", 0o644, b"")]
    found += [_member(f"{TOP}/split_ids/default/{split}.txt", 0o444, data) for split, data in lists.items()]
    for folder, template in FOLDERS.items():
        if folder == "annotations_appearance" and not appearance:
            continue
        found.append(_member(f"{TOP}/{folder}", 0o555))
        for video in videos:
            name = template.format(video=video)
            found.append(_member(f"{TOP}/{folder}/{name}", 0o444, (source / folder / name).read_bytes()))
    return sorted(found, key=lambda item: item[0].name)


def build(source: Path, out: Path, appearance: bool = True) -> int:
    """Write the archive; returns its size in bytes."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.GNU_FORMAT) as archive:
        for info, data in members(source, appearance):
            archive.addfile(info, None if data is None else io.BytesIO(data))
    if shutil.which("gzip") is None:
        raise SystemExit("gzip is needed (the archive is compressed with gzip -9 -n)")
    compressed = subprocess.run(["gzip", "-9", "-n", "-c"], input=buffer.getvalue(), capture_output=True,
                                check=True).stdout
    out.write_bytes(compressed)
    return len(compressed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, required=True, help="a JAAD 2.0 clone (annotation folders, split_ids)")
    parser.add_argument("--out", type=Path, default=Path("stipgraph/data/jaad_demo.tar.gz"))
    parser.add_argument("--no-appearance", action="store_true", help="leave annotations_appearance/ out")
    args = parser.parse_args()
    size = build(args.source, args.out, appearance=not args.no_appearance)
    print(f"wrote {args.out}: {size} bytes")


if __name__ == "__main__":
    main()
