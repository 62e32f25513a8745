"""Packaging beyond pyproject.toml: the top-level `data_manifest/` folder installs as `stipgraph.data_manifest`."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["stipgraph", "stipgraph.*"]), "stipgraph.data_manifest"],
    package_dir={"stipgraph.data_manifest": "data_manifest"},
    package_data={"stipgraph.data": ["*.tar.gz", "*.txt", "*.md"], "stipgraph.data_manifest": ["*.json"]},
)
