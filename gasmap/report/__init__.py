"""Benchmark report (stage ``report``, :mod:`gasmap.report.stage`) and the dataset-level summary
(:mod:`gasmap.report.summary`); the ORB baseline's config lives in :mod:`gasmap.report.config`."""
