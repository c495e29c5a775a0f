"""Config of the report stage."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class ReportConfig:
    """Benchmark report: gasmap vs the ORB-style sparse baseline (and pycolmap)."""

    baseline: bool = field(default=True, metadata={"help": "run the ORB-style sparse baseline"})
