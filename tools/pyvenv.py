"""Private Python venvs under .deps/ for the scripts and tests that compare against Python tools.

    pyvenv.ensure("gym")    .deps/venv-gym: gymnasium[mujoco]==1.4.0, mujoco==3.17.0, h5py, onnxruntime
    pyvenv.ensure("torch")  .deps/venv-torch: PyTorch 2.15.0 (the libtorch of `tch`), about 3 GB
    pyvenv.create("h5py")   .deps/venv-h5py: h5py and numpy (tools/setup makes it for the tests
                            that read our HDF5 files the way D4RL's users do)

`create` makes the venv from PyPI on first use (or when its package list changed) and returns
its Python; `ensure` does that and re-runs the calling script inside it.
"""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {
    "gym": ["gymnasium[mujoco]==1.4.0", "mujoco==3.17.0", "numpy", "h5py", "onnxruntime==1.31.1"],
    "torch": ["torch==2.15.0", "numpy"],
    "h5py": ["h5py", "numpy"],
}


def is_current(name):
    """Whether .deps/venv-NAME exists with today's package list."""
    stamp = ROOT / ".deps" / f"venv-{name}" / ".packages"
    return stamp.exists() and stamp.read_text() == repr(PACKAGES[name])


def create(name):
    venv = ROOT / ".deps" / f"venv-{name}"
    packages = PACKAGES[name]
    py = venv / "bin" / "python"
    if not py.exists() or not is_current(name):
        print(f"creating {venv} with {', '.join(packages)} ...", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", *packages])
        if r.returncode != 0:
            sys.exit(f"error: pip could not install {' '.join(packages)} into {venv}")
        (venv / ".packages").write_text(repr(packages))
    return py


def ensure(name):
    venv = ROOT / ".deps" / f"venv-{name}"
    if Path(sys.prefix).resolve() == venv.resolve():
        return
    py = create(name)
    os.execv(str(py), [str(py), *sys.argv])
