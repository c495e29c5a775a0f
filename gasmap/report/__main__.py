from gasmap.cli import entry
from gasmap.report.stage import main

entry(main, prog="gasmap report")
