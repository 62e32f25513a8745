"""Eval results (JSON written by `stipgraph eval`) and a run's metrics.csv -> PNG figures.

- `horizon_curves`: per-frame accuracy and mean top-label confidence over the K future frames
  (the paper's curves), several results overlaid, the onset subset dashed;
- `training_curves`: losses, validation metrics and learning rate per epoch, the kept epoch marked;
- `reliability_diagram`: predicted vs observed crossing frequency, before and after temperature
  scaling, with the number of predictions per bin.

Figures are drawn on matplotlib `Figure` objects with the Agg canvas (no pyplot, no global
backend) and written atomically.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Sequence

from stipgraph.errors import InputError
from stipgraph.io import write_bytes_atomic


def _figure(width: float, height: float, columns: int = 1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.subplots(1, columns, squeeze=False)[0]


def _save(figure, out: Path) -> Path:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return write_bytes_atomic(Path(out), buffer.getvalue())


def load_result(path: Path) -> dict[str, Any]:
    """An eval JSON file as a dict."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"not a readable eval result ({error})", path=path) from None
    if not isinstance(result, dict):
        raise InputError("not an eval result (expected a JSON object)", path=path)
    return result


def _label(result: dict[str, Any]) -> str:
    return f"{result.get('split', '?')} ({result.get('samples', '?')} windows)"


def horizon_curves(results: Sequence[dict[str, Any]], out: Path, labels: Sequence[str] | None = None,
                   title: str | None = None) -> Path:
    """Accuracy and mean confidence at each future frame 1..K of paper-protocol eval results."""
    results = list(results)
    labels = list(labels) if labels is not None else [_label(r) for r in results]
    if not results or len(labels) != len(results):
        raise InputError("horizon curves need one label per eval result and at least one result")
    for result, label in zip(results, labels):
        if not result.get("accuracy_per_frame"):
            raise InputError(f"{label}: no per-frame curves (a paper-protocol eval result has them)")
    figure, (accuracy_axis, confidence_axis) = _figure(10.0, 4.0, columns=2)
    for index, (result, label) in enumerate(zip(results, labels)):
        colour = f"C{index % 10}"
        fps = result.get("fps")
        scale = (1.0 / float(fps)) if fps else 1.0
        for block, style, suffix in ((result, "-", ""), (result.get("onset") or {}, "--", ", onset")):
            accuracy, confidence = block.get("accuracy_per_frame"), block.get("confidence_per_frame")
            if not accuracy or any(v is None for v in accuracy):
                continue
            steps = [(k + 1) * scale for k in range(len(accuracy))]
            accuracy_axis.plot(steps, accuracy, style, color=colour, label=label + suffix)
            if confidence and all(v is not None for v in confidence):
                confidence_axis.plot(steps, confidence, style, color=colour, label=label + suffix)
    unit = "seconds" if all(r.get("fps") for r in results) else "frames"
    for axis, name in ((accuracy_axis, "accuracy"), (confidence_axis, "mean confidence")):
        axis.set_xlabel(f"time into the future ({unit})")
        axis.set_ylabel(name)
        axis.set_ylim(0.0, 1.02)
        axis.grid(alpha=0.3)
        axis.legend(fontsize="small")
    accuracy_axis.set_title("per-frame accuracy")
    confidence_axis.set_title("per-frame mean confidence")
    if title:
        figure.suptitle(title)
    return _save(figure, out)


def read_metrics_csv(path: Path) -> list[dict[str, Any]]:
    """Rows of a run's metrics.csv with numbers parsed (empty cells are None)."""
    path = Path(path)
    try:
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as error:
        raise InputError(f"cannot read ({error.strerror or error})", path=path) from None
    if not rows or "epoch" not in rows[0]:
        raise InputError("no epochs in this metrics file", path=path)

    def number(value: str) -> float | None:
        try:
            return float(value) if value != "" else None
        except ValueError:
            return None

    return [{key: number(value) for key, value in row.items()} for row in rows]


def training_curves(metrics_csv: Path, out: Path, title: str | None = None) -> Path:
    """Train/val loss, val AUC / accuracy / F1 / ECE and learning rate per epoch; the kept epoch marked."""
    rows = read_metrics_csv(metrics_csv)
    epochs = [row["epoch"] for row in rows]
    figure, (loss_axis, metric_axis, lr_axis) = _figure(13.0, 3.8, columns=3)

    def series(axis, key: str, label: str) -> None:
        points = [(e, row.get(key)) for e, row in zip(epochs, rows) if row.get(key) is not None]
        if points:
            axis.plot([p[0] for p in points], [p[1] for p in points], marker=".", label=label)

    series(loss_axis, "train_loss", "train loss")
    series(loss_axis, "val_loss", "val loss")
    for key, label in (("val_auc", "val AUC"), ("val_accuracy_mean", "val accuracy (mean)"),
                       ("val_f1", "val F1"), ("val_ece", "val ECE")):
        series(metric_axis, key, label)
    series(lr_axis, "lr", "learning rate")
    from matplotlib.ticker import MaxNLocator

    kept = [row["epoch"] for row in rows if row.get("best")]
    for axis in (loss_axis, metric_axis, lr_axis):
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
        if kept:
            axis.axvline(kept[-1], color="grey", linestyle=":", label=f"kept epoch {int(kept[-1])}")
        axis.set_xlabel("epoch")
        axis.grid(alpha=0.3)
        if axis.has_data():
            axis.legend(fontsize="small")
    loss_axis.set_title("loss")
    metric_axis.set_title("validation")
    metric_axis.set_ylim(0.0, 1.02)
    lr_axis.set_title("learning rate")
    if title:
        figure.suptitle(title)
    return _save(figure, out)


def cv_horizon_curves(results: Sequence[dict[str, Any]], labels: Sequence[str], out: Path,
                      title: str | None = None, fps: float = 30.0) -> Path:
    """Out-of-fold accuracy at each future frame 1..K of cross-validation results (`stipgraph cv --json`,
    paper protocol), with the 95% band of the video bootstrap; the onset windows dashed."""
    figure, (axis,) = _figure(8.0, 4.2)
    for index, (result, label) in enumerate(zip(results, labels)):
        colour = f"C{index % 10}"
        for block, bands, style, suffix in ((result["value"], result["metrics"], "-", ""),
                                            (result["value"].get("onset") or {}, result["metrics"].get("onset") or {},
                                             "--", ", onset")):
            accuracy, intervals = block.get("accuracy_per_frame"), bands.get("accuracy_per_frame")
            if not accuracy or any(v is None for v in accuracy):
                continue
            steps = [(k + 1) / fps for k in range(len(accuracy))]
            axis.plot(steps, accuracy, style, color=colour, label=label + suffix)
            if intervals and all(intervals):
                axis.fill_between(steps, [i["ci95"][0] for i in intervals], [i["ci95"][1] for i in intervals],
                                  color=colour, alpha=0.12 if suffix else 0.2, linewidth=0)
    axis.set_xlabel("time into the future (seconds)")
    axis.set_ylabel("accuracy (out of fold)")
    axis.set_ylim(0.0, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(fontsize="small", loc="lower left")
    axis.set_title(title or "accuracy per future frame, 95% bands of a bootstrap over videos")
    return _save(figure, out)


def fold_loss_curves(metrics_csvs: Sequence[Path], labels: Sequence[str], out: Path, title: str | None = None) -> Path:
    """Training loss per epoch of several runs (the folds of a cross-validation), one line each."""
    figure, (axis,) = _figure(6.5, 3.8)
    from matplotlib.ticker import MaxNLocator

    for index, (path, label) in enumerate(zip(metrics_csvs, labels)):
        rows = read_metrics_csv(path)
        axis.plot([row["epoch"] for row in rows], [row["train_loss"] for row in rows], marker=".",
                  color=f"C{index % 10}", label=label)
    axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axis.set_xlabel("epoch")
    axis.set_ylabel("training loss")
    axis.grid(alpha=0.3)
    axis.legend(fontsize="small")
    axis.set_title(title or "training loss per fold")
    return _save(figure, out)


def reliability_diagram(result: dict[str, Any], out: Path, title: str | None = None) -> Path:
    """Reliability diagram of an eval result's `reliability` bins, before and after temperature scaling."""
    reliability = result.get("reliability")
    if not isinstance(reliability, dict) or not (reliability.get("before") or {}).get("count"):
        raise InputError("this eval result has no reliability bins")
    figure, (curve_axis, count_axis) = _figure(9.0, 4.0, columns=2)
    curve_axis.plot([0, 1], [0, 1], ":", color="grey", label="perfectly calibrated")
    temperature = result.get("temperature")
    variants = [("before", f"uncalibrated (ECE {_fmt(result.get('ece'))})")]
    if reliability.get("after"):
        variants.append(("after", f"T = {_fmt(temperature)} (ECE {_fmt(result.get('ece_calibrated'))})"))
    width = 0.8 / (reliability.get("n_bins") or 10) / len(variants)
    for index, (key, label) in enumerate(variants):
        bins = reliability[key]
        curve_axis.plot(bins["mean_predicted"], bins["fraction_positive"], marker="o", color=f"C{index}", label=label)
        offsets = [p + (index - (len(variants) - 1) / 2) * width for p in bins["mean_predicted"]]
        count_axis.bar(offsets, bins["count"], width=width, color=f"C{index}", label=label)
    curve_axis.set_xlabel("predicted crossing probability")
    curve_axis.set_ylabel("observed crossing frequency")
    curve_axis.set_xlim(0.0, 1.0)
    curve_axis.set_ylim(0.0, 1.0)
    curve_axis.grid(alpha=0.3)
    curve_axis.legend(fontsize="small", loc="upper left")
    count_axis.set_xlabel("predicted crossing probability")
    count_axis.set_ylabel("predictions per bin")
    count_axis.set_yscale("log")
    count_axis.set_xlim(0.0, 1.0)
    count_axis.legend(fontsize="small")
    figure.suptitle(title or "reliability")
    return _save(figure, out)


def _fmt(value: Any) -> str:
    return f"{value:.3f}" if isinstance(value, (int, float)) else "n/a"


def write_report(out_dir: Path, run_dir: Path | None = None, results: Sequence[Path] = ()) -> list[Path]:
    """Every figure the inputs allow, into `out_dir`: training curves of a run, horizon curves and
    reliability diagrams of eval JSON files. Returns the written paths."""
    out_dir = Path(out_dir)
    written = []
    if run_dir is not None:
        written.append(training_curves(Path(run_dir) / "metrics.csv", out_dir / "training_curves.png",
                                       title=Path(run_dir).name))
    loaded = [(Path(path), load_result(path)) for path in results]
    paper = [(path, result) for path, result in loaded if result.get("accuracy_per_frame")]
    if paper:
        written.append(horizon_curves([r for _, r in paper], out_dir / "horizon_curves.png",
                                      labels=[p.stem for p, _ in paper]))
    for path, result in loaded:
        if (result.get("reliability") or {}).get("before"):
            written.append(reliability_diagram(result, out_dir / f"{path.stem}.reliability.png", title=path.stem))
    return written
