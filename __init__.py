"""Not part of the package: lets `import stipgraph` work from the folder that holds this clone.

Python run from the parent folder of a clone named `stipgraph/` finds this folder first on `sys.path` (the
working folder), and without this file would import it as an empty namespace package that shadows the
installed package (`from stipgraph import OnlinePredictor` then fails). With it, that import loads the real
package, `stipgraph/` inside this folder, in its place. Anywhere else nothing imports this file.
"""

import importlib.util
import sys
from pathlib import Path

if __name__ == "stipgraph":
    _package = Path(__file__).resolve().parent / "stipgraph"
    _spec = importlib.util.spec_from_file_location(__name__, _package / "__init__.py",
                                                   submodule_search_locations=[str(_package)])
    if _spec is None or _spec.loader is None:
        raise ImportError(f"{_package}: not the stipgraph package; run Python from inside the clone")
    _module = importlib.util.module_from_spec(_spec)
    sys.modules[__name__] = _module  # the import system returns what sys.modules holds once this file ran
    _spec.loader.exec_module(_module)
