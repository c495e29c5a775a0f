"""``python -m gasmap.geometry``: the geometry stage (see :mod:`gasmap.geometry.stage`)."""

from gasmap.cli import entry
from gasmap.geometry.stage import main

entry(main, prog="gasmap geometry")
