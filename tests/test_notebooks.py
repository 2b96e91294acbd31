"""Every notebook in ``notebooks/`` runs top to bottom without an error (nbclient, through pytest).

Each notebook is executed in a fresh kernel started from this interpreter (``sys.executable -m
ipykernel_launcher``, whatever kernelspecs are installed), with ``notebooks/`` as its working
directory, so the README's ``pytest`` covers them. A failing cell fails the test with that cell's
source and traceback. The notebooks assert their own figures (recall floors, covariance checks,
error bounds) in their cells, so a wrong number fails here too. They use the default JAX platform,
so on a GPU machine they run on the GPU.
"""

import json
import pathlib
import sys
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
CELL_TIMEOUT_S = 300
KERNEL = "python3"


# the two longest studies (≈ 1–2 min each on 2 cores) run with `pytest -m slow`; the library calls they
# make are tested on their own in the default run
SLOW_NOTEBOOKS = {"02_joint_calibration.ipynb", "03_corridor_model.ipynb"}


def _notebooks():
    return sorted(NOTEBOOKS.glob("*.ipynb"))


def _notebook_params():
    return [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW_NOTEBOOKS else p for p in _notebooks()]


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory):
    """A kernelspec folder whose ``python3`` kernel is this interpreter."""
    d = tmp_path_factory.mktemp("kernels") / KERNEL
    d.mkdir()
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jfusion tests",
        "language": "python",
    }
    (d / "kernel.json").write_text(json.dumps(spec))
    return d.parent


def test_notebooks_are_committed_without_outputs():
    """Outputs stay out of the repository (small, reviewable diffs)."""
    found = _notebooks()
    assert found, f"no notebooks in {NOTEBOOKS}"
    for path in found:
        nb = nbformat.read(path, as_version=4)
        for i, cell in enumerate(nb.cells):
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, f"{path.name}: cell {i} has outputs"


@pytest.mark.parametrize("path", _notebook_params(), ids=lambda p: p.name)
def test_notebook_runs(path, kernel_dir):
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    nb = nbformat.read(path, as_version=4)
    # IPC sockets in the temporary folder: a local kernel needs no TCP port
    km = KernelManager(kernel_name=KERNEL, kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(kernel_dir)]),
                       transport="ipc", ip=str(kernel_dir / f"ipc-{path.stem}"))
    assert km.kernel_spec.argv[0] == sys.executable
    client = nbclient.NotebookClient(
        nb, km=km, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL, resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    t0 = time.perf_counter()
    failure = None
    try:
        client.execute(cleanup_kc=True)  # shut the kernel down and close its channels (the manager is ours)
    except nbclient.exceptions.CellExecutionError as exc:
        failure = f"{path.name}: a cell failed\n{exc}"
    except nbclient.exceptions.CellTimeoutError as exc:
        failure = f"{path.name}: a cell ran past {CELL_TIMEOUT_S} s\n{exc}"
    if failure is not None:
        pytest.fail(failure, pytrace=False)
    elapsed = time.perf_counter() - t0
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    print(f"{path.name}: {elapsed:.1f} s")
