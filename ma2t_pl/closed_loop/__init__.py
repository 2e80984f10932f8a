"""Building blocks of the closed loop (issue 21): the parts that do not depend on the simulator.

* :mod:`~ma2t_pl.closed_loop.frames`: the lidar, ego and world frames of a plan and a pose.
* :mod:`~ma2t_pl.closed_loop.controller`: Bench2Drive's PID controller, plan -> steer, throttle,
  brake.
* :mod:`~ma2t_pl.closed_loop.route_planner`: Bench2Drive's target point, the next route node.
* :mod:`~ma2t_pl.closed_loop.vehicle`: a kinematic bicycle that turns controls into motion.
* :mod:`~ma2t_pl.closed_loop.progress`: route completion and the off-route distance, as
  Bench2Drive's criteria measure them.
* :mod:`~ma2t_pl.closed_loop.collisions`: which contacts count as collision infractions.
* :mod:`~ma2t_pl.closed_loop.scoring`: Bench2Drive's route, driving, success and ability scores.

Pure numpy: nothing here imports torch or lightning, so a simulator worker can use it without a
model, and the scores can be recomputed from a results file alone. ``docs/closed_loop.md`` gives
every formula and where it follows or departs from Bench2Drive.
"""
