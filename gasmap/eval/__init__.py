"""Metrics shared by the geometry, baseline and report stages.

- :mod:`gasmap.eval.trajectory`: ATE (SE(3) and Sim(3) aligned) and RPE through evo.
- :mod:`gasmap.eval.recon`: reconstruction accuracy/completion and the reference point sets they are
  measured against (visible part of a GT mesh; GT-pose fusion of GT depth for real RGB-D data).
"""
