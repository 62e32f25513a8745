"""`python -m stipgraph ...`: the command line, as `stipgraph ...` (what torchrun starts with `-m stipgraph`)."""

from stipgraph.cli import main

if __name__ == "__main__":
    main(prog_name="stipgraph")
