"""The synthetic world: roads, traffic and its rules, scenarios, the camera rig and the renderer.

It makes driving scenes and writes them as a nuScenes-format dataroot; the reader side of
``datamodules`` reads that dataroot as it reads a real one and never imports this package (only
the DataModule calls :func:`~datamodules.synthetic.generate.generate_dataroot` when it is given no
dataroot).

The world runs step by step, and both of its users drive it through the same calls: the dataroot
writer (:func:`~datamodules.synthetic.recording.generate_scene` records keyframes of the world's
own expert ego) and the closed-loop simulator (``ma2t_pl.closed_loop.simulator``, where a policy
drives the ego):

1. :func:`~datamodules.synthetic.world.build_scene` ``(seed, index, samples)`` gives a
   :class:`~datamodules.synthetic.world.SceneSetup` at its first instant: the road layout, the
   actors (the ego first), the stop lines and lights, and their
   :class:`~datamodules.synthetic.agents.Simulation`.
2. ``Simulation.step(dt, ego_xy)`` moves every road user by its own rules;
   ``Simulation.state()`` reads where they are, ``brake_lights()`` and ``ego_cause`` what they
   show and what bound the expert ego; ``Simulation.set_ego`` puts the ego where an outside
   driver has moved it.
3. :func:`~datamodules.synthetic.world.agent_state` turns an actor's state into its annotation and
   :func:`~datamodules.synthetic.traffic_control.props_at` gives the lights and signs at a time:
   together a :class:`~datamodules.synthetic.scene_types.Frame`.
4. :func:`~datamodules.synthetic.render.scene_renderer` ``(setup.map_geometry(), image_size,
   render_rng(seed, index))`` is the scene's renderer (its ground texture and lighting);
   :meth:`~datamodules.synthetic.render.Renderer.render` draws a frame's six camera images.

:func:`~datamodules.synthetic.generate.generate_dataroot` runs these for many scenes and writes
them with :func:`~datamodules.synthetic.nuscenes_writer.write_dataroot`.
"""
