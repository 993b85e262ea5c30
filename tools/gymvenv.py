"""A private Python venv with gymnasium[mujoco]==1.4.0 (and h5py) for the scripts and tests that
compare against Python tools.

`ensure()` creates `.deps/venv-gym` on first use (from PyPI) and re-runs the calling script inside it.
"""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".deps" / "venv-gym"
PACKAGES = ["gymnasium[mujoco]==1.4.0", "mujoco==3.17.0", "numpy", "h5py"]


def ensure():
    py = VENV / "bin" / "python"
    if Path(sys.prefix).resolve() == VENV.resolve():
        return
    stamp = VENV / ".packages"
    if not py.exists() or not stamp.exists() or stamp.read_text() != repr(PACKAGES):
        print(f"creating {VENV} with {', '.join(PACKAGES)} ...", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(VENV)], check=True)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", *PACKAGES])
        if r.returncode != 0:
            sys.exit(f"error: pip could not install {' '.join(PACKAGES)} into {VENV}")
        stamp.write_text(repr(PACKAGES))
    os.execv(str(py), [str(py), *sys.argv])
