"""Every `bash` and `python` block of the README and of docs/ runs as written in a clone after `make demo`, and
prints something; the demo names what it wrote and the commands to run next, and each of those commands works.

A folder stands in for the fresh clone: `.venv/bin/stipgraph` and `.venv/bin/python` there call this
interpreter on this checkout, as `make install` makes them call the clone's own. The demo runs once (one
epoch, so the figures differ from the README's; the paths and commands are the same). Blocks marked `text`
(a full dataset, a cluster, an hour of CPU) are not run.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
PAGES = ("README.md", *sorted(str(p.relative_to(REPOSITORY)) for p in (REPOSITORY / "docs").glob("*.md")),
         "benchmarks/README.md")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.MULTILINE | re.DOTALL)

pytestmark = pytest.mark.slow


def blocks(page: str) -> list[tuple[str, int, str]]:
    """(language, line, code) of every fenced `bash` or `python` block of a page, in order."""
    text = (REPOSITORY / page).read_text(encoding="utf-8")
    return [(match[1], text[:match.start()].count("\n") + 1, match[2]) for match in FENCE.finditer(text)
            if match[1] in ("bash", "python")]


def environment() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPOSITORY), "STIPGRAPH_OFFLINE": "1"}


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> tuple[Path, list[str], list[str]]:
    """(the clone stand-in after two demos, the first demo's output lines, the second's)."""
    folder = tmp_path_factory.mktemp("clone")
    bin_dir = folder / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    for name, call in (("python", f"{shlex.quote(sys.executable)}"),
                       ("stipgraph", f"{shlex.quote(sys.executable)} -m stipgraph")):
        (bin_dir / name).write_text(f"#!/bin/sh\nexec {call} \"$@\"\n")
        (bin_dir / name).chmod(0o755)
    outputs = []
    for _ in range(2):
        result = subprocess.run([".venv/bin/stipgraph", "demo", "--out", "out/demo", "--epochs", "1"], cwd=folder,
                                env=environment(), capture_output=True, text=True, check=False)
        assert result.returncode == 0, result.stderr[-3000:]
        outputs.append(result.stdout.splitlines())
    return folder, outputs[0], outputs[1]


def test_the_demo_names_its_outputs_and_what_to_run_next(clone):
    folder, first, second = clone
    text = "\n".join(first)
    for name, path in (("run folder", "out/demo/run_paper_h30"), ("cache", "out/demo/jaad_demo.h5"),
                       ("annotations", "out/demo/jaad_demo"), ("val figures", "out/demo/val_paper_h30.json")):
        assert re.search(rf"^  {name} +{re.escape(path)}\b", text, re.MULTILINE), (name, text)
        assert (folder / path).exists(), path
    assert not any(line.startswith(("reusing", "replacing")) for line in first)
    assert any(line.startswith("reusing the feature cache of an earlier demo, out/demo/jaad_demo.h5") for line in second)
    assert any(line.startswith("replacing the earlier demo run in out/demo/run_paper_h30") for line in second)
    assert any(line.startswith("reusing the JAAD annotations") for line in second)
    start = first.index("Next, paste any of these (they use the paths above):")
    commands = [line.strip() for line in first[start + 1:start + 4]]
    assert [shlex.split(c)[1] if Path(shlex.split(c)[0]).name == "stipgraph" else "python" for c in commands] == [
        "predict", "export", "python"]
    for command in commands:
        result = subprocess.run(command, shell=True, cwd=folder, env=environment(), capture_output=True, text=True,
                                check=False)
        assert result.returncode == 0, (command, result.stderr[-2000:])
        assert result.stdout.strip(), command
    assert (folder / "out/demo/video_0273.mp4").is_file() and (folder / "out/demo/step.onnx").is_file()


@pytest.mark.parametrize("page", PAGES)
def test_the_pages_examples_run_as_written(clone, page):
    folder = clone[0]
    for language, line, code in blocks(page):
        command = ["bash", "-e", "-c", code] if language == "bash" else [".venv/bin/python", "-c", code]
        result = subprocess.run(command, cwd=folder, env=environment(), capture_output=True, text=True, check=False)
        assert result.returncode == 0, f"{page}:{line} failed:\n{result.stderr[-3000:]}"
        assert result.stdout.strip(), f"{page}:{line} printed nothing"


def test_the_readme_has_its_runnable_examples():
    languages = [language for language, _, _ in blocks("README.md")]
    assert languages.count("bash") >= 1 and languages.count("python") >= 2
    readme = (REPOSITORY / "README.md").read_text(encoding="utf-8")
    assert len(readme.encode("utf-8")) <= 15_000
    assert "out/demo/run_paper_h30" in readme and "runs/paper_h30" not in readme.replace("out/demo/run_paper_h30", "")
