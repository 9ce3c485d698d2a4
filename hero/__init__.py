"""Hero: the simulated indoor testbed of tca, after Simmons' 1990 TCA paper.

A Heath/Zenith Hero 2000 in a pybullet lab (always ``DIRECT``, one client per
:class:`hero.world.World`): a wheeled base with a gripper (:mod:`hero.robot`), a
ring of sonars and a tilting fine-scan sonar (:mod:`hero.sonar`), an overhead
camera giving a plan view of the lab (:mod:`hero.camera`), vision on that image
(:mod:`hero.vision`), grid and corridor planning (:mod:`hero.planner`), a battery
(:mod:`hero.battery`), a printer (:mod:`hero.printer`) and the paper's timeline of
events (:mod:`hero.scenario`). It is a library: the task layer drives it.

The task layer is :mod:`hero.modules` (a package, one file per tca module of the
scenario: the sim, vision, door, navigation, manipulation, printer, battery, task), and
:mod:`hero.tca_run` runs them all through central (``tca hero run``); :mod:`hero.audit`
recomputes a run's invariants from its ``trace.jsonl`` alone (``tca hero audit``, and
``tca hero sweep`` over many seeds).
"""
