"""ORB-style sparse baseline (stage ``baseline``): see :mod:`gasmap.baselines.orb` and
:mod:`gasmap.baselines.stage`."""
