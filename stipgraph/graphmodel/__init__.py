"""Stage two: the cache in, trained runs, metrics and experiments out, in rooms by job, lowest first:
`scoring` (metrics, calibration, bootstrap), `settings` (configs, recipes, registry, `--set`), `models`,
`tasks` (sample sets, losses, a task's hooks), `training` (engine, trainer, run folders), `evaluation`
(eval, ensembles, figures) and `experiments` (cross-validation, paired comparison). A room imports only
its own and lower rooms (tests/test_imports.py)."""
