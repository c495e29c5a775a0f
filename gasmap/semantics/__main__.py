from gasmap.cli import entry
from gasmap.semantics.stage import main

entry(main, prog="gasmap semantics")
