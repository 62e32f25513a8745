"""Dataset manifests (layout, fps, splits, vocabularies), installed as the package data `stipgraph.data_manifest`."""
