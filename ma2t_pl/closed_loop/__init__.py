"""The closed loop (issue 21): a policy drives the synthetic world, scored as Bench2Drive scores.

The building blocks, independent of the simulator:

* :mod:`~ma2t_pl.closed_loop.frames`: the lidar, ego and world frames of a plan and a pose.
* :mod:`~ma2t_pl.closed_loop.controller`: Bench2Drive's PID controller, plan -> steer, throttle,
  brake.
* :mod:`~ma2t_pl.closed_loop.route_planner`: Bench2Drive's target point, the next route node.
* :mod:`~ma2t_pl.closed_loop.vehicle`: a kinematic bicycle that turns controls into motion.
* :mod:`~ma2t_pl.closed_loop.progress`: route completion and the off-route distance, as
  Bench2Drive's criteria measure them.
* :mod:`~ma2t_pl.closed_loop.collisions`: which contacts count as collision infractions.
* :mod:`~ma2t_pl.closed_loop.rules`: red lights run and stop signs not served.
* :mod:`~ma2t_pl.closed_loop.termination`: the time limit, a blocked car.
* :mod:`~ma2t_pl.closed_loop.scoring`: Bench2Drive's route, driving, success and ability scores.

The loop and its use:

* :mod:`~ma2t_pl.closed_loop.route_setup`: routes built from the world's scenes.
* :mod:`~ma2t_pl.closed_loop.sensing`: the policy's observations (cameras, CAN bus, command).
* :mod:`~ma2t_pl.closed_loop.simulator`: the 20 Hz loop and its criteria.
* :mod:`~ma2t_pl.closed_loop.routes`: the default routes.
* :mod:`~ma2t_pl.closed_loop.policies`: the world's expert, constant velocity, the blind planner,
  model checkpoints.
* :mod:`~ma2t_pl.closed_loop.runner`, :mod:`~ma2t_pl.closed_loop.cli`,
  :mod:`~ma2t_pl.closed_loop.animation`: routes in parallel, ``results.json``, the table, the GIF
  (``ma2t closed-loop``).

The building blocks and the simulator are numpy: only the blind and model policies import torch,
so a worker of the expert or a reference planner runs without it, and the scores can be
recomputed from a results file alone. ``docs/closed_loop.md`` gives every formula and where it
follows or departs from Bench2Drive.
"""
