from gasmap.baselines.stage import main
from gasmap.cli import entry

entry(main, prog="gasmap baseline")
