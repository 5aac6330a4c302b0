"""numba's on-disk cache follows every source of the package, not only the file of the function.

numba keys a cached function on its own file, but ``hil.strapdown.step`` inlines
``hil.rotation.euler_to_dcm_sc`` (and ``hil.kernel.run_block`` inlines the strapdown step, the
estimator and the rotations).  ``hil/__init__.py`` names the cache directory by a digest of all the
package's sources, so an edit of one file alone cannot leave stale compiled code running.
"""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import hil

HIL = Path(hil.__file__).resolve().parent
STEP = """
import numpy as np, os
from hil import strapdown as sd
nav = sd.initial_state(0.9, -0.002, 3000.0, np.array([90.0, -30.0, 0.0]), 0.01, 0.02, -0.3)
sd.step(sd.EULER, nav, np.array([1e-6, 2e-6, 3e-6]), np.array([0.01, 0.0, -0.049]), 0.005)
print(repr(float(nav[sd.VN])), os.environ.get("NUMBA_CACHE_DIR", "-"))
"""


def _copy(tmp_path):
    dst = tmp_path / "hil"
    shutil.copytree(HIL, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _run(tmp_path, extra_env=None, numba_first=False):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(tmp_path), **(extra_env or {}))
    code = ("import numba\n" if numba_first else "") + STEP
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()
    return float(out[0]), out[1]


@pytest.mark.parametrize("numba_first", [False, True], ids=["hil-first", "numba-imported-first"])
def test_an_edit_of_an_inlined_module_alone_is_compiled_again(tmp_path, numba_first):
    """(numba imported before hil has read its configuration already: hil then sets it in numba.)"""
    pkg = _copy(tmp_path)
    before, cache = _run(tmp_path, numba_first=numba_first)
    again, cache_again = _run(tmp_path, numba_first=numba_first)
    assert (again, cache_again) == (before, cache)  # the second run loads what the first compiled
    rot = pkg / "rotation.py"
    text = rot.read_text()
    old = "    return (cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy,"
    assert text.count(old) == 1
    # C_b^n's first row doubled: the north velocity after one step must change (strapdown.py is untouched)
    rot.write_text(text.replace(old, "    return (2 * cp * cy, 2 * (sr * sp * cy - cr * sy), 2 * (cr * sp * cy + sr * sy),"))
    after, cache_after = _run(tmp_path, numba_first=numba_first)
    assert after != before  # the edit is compiled, not the cached step of the old rotation.py
    assert Path(cache).parent == pkg / "__pycache__" and any(Path(cache).rglob("strapdown.step-*.nbi"))
    assert cache_after != cache


def test_a_cache_directory_given_by_the_user_is_kept(tmp_path):
    _copy(tmp_path)
    mine = tmp_path / "my-numba-cache"
    _, cache = _run(tmp_path, {"NUMBA_CACHE_DIR": str(mine)})
    assert cache == str(mine) and any(mine.rglob("strapdown.step-*.nbi"))
