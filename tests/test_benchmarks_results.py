"""`make results` in small: cross-validations on the tiny cache -> docs/results.md, figures and the README
table; a rerun keeps every finished cross-validation."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "results.py"


@pytest.fixture(scope="module")
def results_script():
    spec = importlib.util.spec_from_file_location("results_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_reduced_results_write_the_docs_the_figures_and_the_readme_table(results_script, tiny_cache, tmp_path,
                                                                         monkeypatch):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{results_script.README_START}\nold\n{results_script.README_END}\n\nrest\n")
    args = ["--out", str(tmp_path / "out"), "--docs", str(tmp_path / "docs"), "--readme", str(readme),
            "--cache", str(tiny_cache), "--folds", "2", "--bootstrap", "30", "--reduced", "--jobs", "2"]
    results_script.main(args)
    text = (tmp_path / "docs" / "results.md").read_text()
    assert "| graph |" in text and "| boosted |" in text and "[" in text and "cross-validation" in text
    figures = sorted(p.name for p in (tmp_path / "docs" / "figures").iterdir())
    assert figures == ["horizon_curves.png", "paper_h30_graph.reliability.png", "training_curves.png"]
    assert all((tmp_path / "docs" / "figures" / name).read_bytes().startswith(b"\x89PNG") for name in figures)
    table = readme.read_text()
    assert "\nold\n" not in table and "rest" in table and "accuracy (mean over future frames)" in table and "Best by CV" in table
    assert "graph - model, AUC (paired)" in table and "Paired differences" in text and "| boosted | AUC |" in text
    rows = [line for line in table.splitlines() if line.startswith("| paper, predict 30 | graph |")]
    assert len(rows) == 1  # the orientation table: figures, paired gain, no boosted_switching to lead, hidden
    cells = [part.strip() for part in rows[0].strip("|").split("|")]
    assert len(cells) == 8 and cells[5].startswith(("+", "-", "**")) and cells[6] == "-" and cells[7][0] == "0"
    assert "| graph_orientation | graph | AUC |" in text and "Paired differences with body orientation" in text
    ran = []
    monkeypatch.setattr(results_script, "stipgraph", lambda *a: ran.append(a))
    results_script.main(args)  # resumed: every cross-validation is there already
    assert ran == []
