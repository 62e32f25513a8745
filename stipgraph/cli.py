"""Command line: the `stipgraph` group; each command parses its options into a config, calls the run
function of its stage and prints the result (`stipgraph.commands`)."""

from __future__ import annotations

import click

from stipgraph import __version__
from stipgraph.commands import app, stage_one, stage_two


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="stipgraph")
@click.option("--debug", is_flag=True, help="Show full tracebacks instead of one-line errors.")
def main(debug: bool) -> None:
    """Predict whether pedestrians are about to cross, with spatiotemporal graphs.

    Stage one (`features`) reads a dataset once and writes a feature cache; stage two
    (`train`, `eval`) works on that cache alone. `demo` runs both on the bundled copy of
    the real JAAD annotations. `predict` renders a run's forecasts over a video; `export`
    writes its online step as TorchScript or ONNX.
    """


for command in (stage_one.features, stage_two.train, stage_two.evaluate, stage_two.ensemble, stage_one.pretrain,
                stage_one.check_cache_command, stage_one.merge_cache_command, stage_one.synth, stage_two.demo,
                stage_two.cv, stage_two.compare, app.predict, app.export_command):
    main.add_command(command)


if __name__ == "__main__":
    main()
