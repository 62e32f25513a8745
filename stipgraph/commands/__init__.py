"""The commands of `stipgraph`, by stage; `stipgraph.cli` gathers them into one group."""
