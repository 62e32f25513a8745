"""Evaluation: a run and a cache -> metrics, ensembles of runs, and figures."""
