"""tca rover: an Ambler-like walker that maps terrain from laser scans and picks footfalls.

Perception side (no heavy imports here; import the submodules):

* :mod:`rover.terrain`   -- seeded synthetic terrains (flat, rocky, slope, ditch, steps) with
  an exact triangle mesh shared by the laser and the physics;
* :mod:`rover.laser`     -- a Perceptron-like range scanner ray cast with open3d;
* :mod:`rover.elevation` -- a world-fixed elevation map with per-cell Kalman fusion,
  Mahalanobis gating and traversability layers;
* :mod:`rover.bench`     -- timing and accuracy figures (``python -m tca.rover.bench``).

Locomotion side: :mod:`rover.walker`, :mod:`rover.kinematics`, :mod:`rover.footfall`,
:mod:`rover.clearance`, :mod:`rover.stability`, :mod:`rover.gait` (a package: the step
cycle's stages and the :class:`~rover.gait.Gait` state machine), :mod:`rover.run`, and
:mod:`rover.sweep` (many seeds per terrain, one process per walk: ``tca rover sweep``).

Through central: :mod:`rover.modules` (a package: the sim, mapper and planner modules,
``python -m tca.rover.modules NAME``) and :mod:`rover.tca_run` (``tca rover run``).
"""
