"""Building blocks of the monocular CPU predictor :mod:`gasmap.geometry.mono_mvs`.

``features`` (learned DISK + LightGlue, or OpenCV ORB/SIFT), ``relpose`` (essential matrix, PnP,
triangulation, degeneracy checks), ``bundle`` (a small window bundle adjustment with SciPy) and
``stereo`` (multi-view plane-sweep depth with a consistency check).
"""
