"""Command line: the `stipgraph` group; each command parses its options into a config, calls the run
function of its stage and prints the result (`stipgraph.commands`). A usage error is one line too."""

from __future__ import annotations

from typing import IO, Any

import click

from stipgraph import __version__
from stipgraph.commands import app, stage_one, stage_two


class OneLineUsageError(click.UsageError):
    """A usage error shown as `error: ...`, the one line every other bad input gets (exit code 2)."""

    def show(self, file: IO[Any] | None = None) -> None:
        click.echo(f"error: {self.format_message()}", file=file, err=True)


def one_line(error: click.UsageError) -> click.UsageError:
    """`error` as a OneLineUsageError naming the command's --help; the help that no arguments ask for
    passes as it is."""
    if isinstance(error, (click.exceptions.NoArgsIsHelpError, OneLineUsageError)):
        return error
    message = " ".join(error.format_message().split()).removesuffix(".")
    param = getattr(error, "param", None)
    if isinstance(getattr(param, "type", None), click.IntRange) and "is not a valid integer range" in message:
        bounds = param.type
        wanted = ("a whole number" + (f" >= {bounds.min}" if bounds.min is not None else "")
                  + (f" and <= {bounds.max}" if bounds.max is not None else ""))
        message = message.replace("is not a valid integer range", f"is not {wanted}")
    where = f" (see '{error.ctx.command_path} --help')" if error.ctx is not None else ""
    return OneLineUsageError(message + where, ctx=error.ctx)


class OneLineGroup(click.Group):
    """The `stipgraph` group: its own and its commands' usage errors (a bad option value, a missing
    argument, an unknown option or command) become one line, as the design asks."""

    def make_context(self, info_name: str | None, args: list[str], parent: click.Context | None = None,
                     **extra: Any) -> click.Context:
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as error:
            raise one_line(error) from None

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except click.UsageError as error:
            raise one_line(error) from None


@click.group(cls=OneLineGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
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
