"""``python -m gasmap.synth OUT --seed N`` (same as ``gasmap synth``)."""

from gasmap.cli import entry
from gasmap.synth.generate import main

if __name__ == "__main__":  # pragma: no cover
    entry(main, prog="gasmap synth")
