"""gasmap: offline semantic mapping of indoor sequences.

Stages (each a module with ``run(...)`` and ``python -m gasmap.<stage>``):
``subsample`` → ``geometry`` → ``semantics`` → ``floorplan`` → ``report``.
Heavy dependencies (torch, open3d, pycolmap, model packages) are imported lazily
inside the functions that need them, so ``import gasmap`` stays fast.
"""

__version__ = "0.1.0"
