"""Execute the notebooks in place, so that they are committed with their outputs.

    python notebooks/run.py [NAME.ipynb ...]

Runs each notebook (all of them by default) top to bottom in a fresh kernel with
``UJ_NOTEBOOK_SMALL=1`` (the sizes the test suite uses) and writes it back with its
outputs; figures are inline PNGs. The test suite executes the same function on copies.
"""

from __future__ import annotations

import os
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent


def execute(path, *, timeout=900):
    """Run the notebook at ``path`` in a fresh kernel, in its own folder; return it."""
    import nbclient
    import nbformat

    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    os.environ.setdefault("UJ_NOTEBOOK_SMALL", "1")
    nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(HERE)}}).execute()
    return nb


def main(argv=None):
    import nbformat

    names = (argv if argv is not None else sys.argv[1:]) or sorted(
        p.name for p in HERE.glob("*.ipynb"))
    for name in names:
        path = HERE / name
        print(f"executing {name} ...", flush=True)
        nbformat.write(execute(path), path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
