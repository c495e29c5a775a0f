"""gasmap: offline semantic mapping of indoor sequences.

Stages (each a module with ``run(...)`` and ``python -m gasmap.<stage>``):
``subsample`` → ``geometry`` → ``semantics`` → ``floorplan`` → ``report``.
Heavy dependencies (torch, open3d, pycolmap, model packages) are imported lazily
inside the functions that need them, so ``import gasmap`` stays fast.
"""

__version__ = "0.1.0"

from gasmap._open3d import defer_open3d_ml as _defer_open3d_ml

_defer_open3d_ml()   # Open3D-ML (scikit-learn, ~0.75 s per process) loads only if something uses it
