import subprocess
import sys


def test_import_swishbench_imports_no_framework():
    code = (
        "import sys, swishbench, swishbench.backends, swishbench.config, swishbench.cli\n"
        "heavy = [m for m in ('torch', 'warp', 'numba', 'triton', 'dask', 'distributed') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_backends_command_lists_numpy_and_numba():
    result = subprocess.run([sys.executable, "-m", "swishbench", "backends"], capture_output=True, text=True,
                            env={"COLUMNS": "200", "PATH": ""})
    assert result.returncode == 0, result.stderr
    assert "numpy" in result.stdout and "numba" in result.stdout
