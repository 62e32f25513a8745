"""Stage two's settings: the config dataclasses, their checks, recipes, the model registry and `--set` overrides."""
