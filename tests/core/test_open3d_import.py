"""gasmap defers Open3D-ML (scikit-learn) until something uses it; Open3D itself and open3d.ml stay usable."""

import subprocess
import sys

import pytest

pytest.importorskip("open3d")

PROBE = """
import sys
import gasmap, open3d
deferred = 'sklearn' not in sys.modules and 'open3d._ml3d' not in sys.modules
import numpy as np
pc = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(np.zeros((4, 3))))
assert len(pc.points) == 4
{after}
print(deferred)
"""


def _run(after: str = "", env_extra: dict | None = None) -> str:
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("OPEN3D_ML_ROOT", "GASMAP_EAGER_OPEN3D_ML")}
    env.update(env_extra or {})
    res = subprocess.run([sys.executable, "-c", PROBE.format(after=after)], capture_output=True, text=True,
                         env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout.strip().splitlines()[-1]


def test_open3d_ml_is_deferred_and_loads_on_use():
    after = ("import open3d.ml.configs\n"
             "assert open3d.ml.configs.__name__ == 'open3d.ml.configs'\n"
             "assert hasattr(open3d.ml, 'datasets') and 'sklearn' in sys.modules")
    assert _run(after) == "True"


def test_eager_switch():
    assert _run(env_extra={"GASMAP_EAGER_OPEN3D_ML": "1"}) == "False"
