from gasmap.cli import entry
from gasmap.floorplan.stage import main

entry(main, prog="gasmap floorplan")
