"""The floorplan stage: a gravity-aligned 2D semantic floorplan of a map, in metres.

Modules, in the order the stage uses them (:func:`gasmap.floorplan.stage.build_floorplan`):

- :mod:`~gasmap.floorplan.gravity`: up from the cameras, floor and ceiling by seeded RANSAC, ``floor_from_world``
- :mod:`~gasmap.floorplan.walls`: vertical planes by iterative RANSAC, reduced to 2D segments split at doors
- :mod:`~gasmap.floorplan.occupancy`: the top-down grid (free / occupied / unknown)
- :mod:`~gasmap.floorplan.visibility`: free space the cameras saw through, at their height
- :mod:`~gasmap.floorplan.rooms`: rooms as free space closed by walls (door gaps closed), polygonised
- :mod:`~gasmap.floorplan.footprints`: object footprints (density, Gaussian smoothing, threshold, hull)
- :mod:`~gasmap.floorplan.plan`: the plan as data and ``floorplan.json``
- :mod:`~gasmap.floorplan.render`: ``floorplan.png`` / ``floorplan.svg``
- :mod:`~gasmap.floorplan.evaluate`: metrics against synthetic ground truth
- :mod:`~gasmap.floorplan.stage`: ``run`` / ``main`` (``python -m gasmap.floorplan``)
- :mod:`~gasmap.floorplan.synth_check`: the stage alone on a synthetic scene with oracle inputs
"""
