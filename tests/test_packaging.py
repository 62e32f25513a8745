"""The wheel: built from this checkout, unpacked into an empty folder, it holds every module and every
data file the code opens by path (manifests, the bundled archive, licences), and they load from there."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "setup.py", "README.md", "stipgraph", "data_manifest")
"""What a build reads: copied to a fresh folder, so no stale build/ of the checkout leaks in and nothing is written to it."""
DATA_FILES = ("stipgraph/data/jaad_demo.tar.gz", "stipgraph/data/JAAD_LICENSE.txt", "stipgraph/data/README.md")

CHECK = r"""
import json, sys
from importlib import resources
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import stipgraph
from stipgraph.datasets import jaad
from stipgraph.datasets.manifest import load_manifest
from stipgraph.sample_data import unpack_bundled_jaad
root = unpack_bundled_jaad(Path(sys.argv[2]))
video = jaad.read_video(root, "video_0012")
print(json.dumps({
    "package": stipgraph.__file__,
    "manifests": {name: load_manifest(name)["name"] for name in ("jaad", "stip", "pie")},
    "manifest_folder": str(resources.files("stipgraph.data_manifest")),
    "licence": (resources.files("stipgraph.data") / "JAAD_LICENSE.txt").read_text()[:40],
    "videos": len(jaad.list_videos(root)),
    "tracks": len(video.tracks),
}))
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    source, out = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("wheel")
    for name in SOURCES:
        if (REPOSITORY / name).is_dir():
            shutil.copytree(REPOSITORY / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(REPOSITORY / name, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                    "--quiet", "-w", str(out), str(source)], check=True, cwd=out)
    (found,) = out.glob("stipgraph-*.whl")
    return found


def test_wheel_holds_every_module_and_data_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {str(p.relative_to(REPOSITORY)) for p in (REPOSITORY / "stipgraph").rglob("*.py")}
    manifests = {f"stipgraph/data_manifest/{p.name}" for p in (REPOSITORY / "data_manifest").iterdir()
                 if p.suffix in (".json", ".py")}
    assert manifests >= {"stipgraph/data_manifest/jaad.json", "stipgraph/data_manifest/stip.json",
                         "stipgraph/data_manifest/pie.json"}
    missing = sorted((modules | manifests | set(DATA_FILES)) - names)
    assert not missing, f"not in the wheel: {missing}"


def test_unpacked_wheel_loads_its_data_from_any_folder(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    empty = tmp_path / "elsewhere"
    empty.mkdir()
    result = subprocess.run([sys.executable, "-c", CHECK, str(site), str(tmp_path / "work")], cwd=empty,
                            check=True, capture_output=True, text=True)
    report = json.loads(result.stdout)
    assert Path(report["package"]).is_relative_to(site)
    assert Path(report["manifest_folder"]).is_relative_to(site)
    assert report["manifests"] == {"jaad": "jaad", "stip": "stip", "pie": "pie"}
    assert "MIT" in report["licence"] or "Copyright" in report["licence"]
    assert report["videos"] == 206 and report["tracks"] > 0


def test_the_wheel_carries_the_version_the_package_reports(wheel):
    """pyproject.toml reads the version from stipgraph/version.py, the one place it is written."""
    from stipgraph.version import __version__

    assert wheel.name.startswith(f"stipgraph-{__version__}-")
    (metadata,) = [name for name in zipfile.ZipFile(wheel).namelist() if name.endswith(".dist-info/METADATA")]
    lines = zipfile.ZipFile(wheel).read(metadata).decode("utf-8").splitlines()
    assert f"Version: {__version__}" in lines


IMPORT_CHECK = """
import stipgraph
from stipgraph import OnlinePredictor, __version__
from stipgraph.datasets.manifest import load_manifest
print(stipgraph.__file__, OnlinePredictor.__module__, load_manifest("jaad")["name"])
"""


@pytest.mark.parametrize("where", ["parent", "inside", "elsewhere"])
def test_the_package_imports_from_the_clones_parent_folder_too(tmp_path, where):
    """Run from the folder that holds a clone named stipgraph/, that folder comes first on sys.path and would
    shadow the package as an empty namespace package; the clone's root __init__.py loads the real one."""
    parent = tmp_path / "parent"
    parent.mkdir()
    (parent / "stipgraph").symlink_to(REPOSITORY, target_is_directory=True)
    (tmp_path / "elsewhere").mkdir()
    cwd = {"parent": parent, "inside": parent / "stipgraph", "elsewhere": tmp_path / "elsewhere"}[where]
    result = subprocess.run([sys.executable, "-c", IMPORT_CHECK], cwd=cwd, capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stderr
    package, module, manifest = result.stdout.split()
    assert Path(package).resolve() == REPOSITORY / "stipgraph" / "__init__.py"
    assert (module, manifest) == ("stipgraph.online.predictor", "jaad")
