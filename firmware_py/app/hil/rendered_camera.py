"""The simulated camera of ``tt1d hil --camera rendered`` in the controller process."""

from __future__ import annotations

import numpy as np

from hil_sim.render import make_rendered_source


def build_rendered_source(cfg, sc, clock, receiver):
    """`hil_sim.render.make_rendered_source` with the scenario's ``scene`` / ``render``
    (they take precedence over the controller config's), the controller's ``camera`` and
    ``vision``, taught at the origin from rendered frames, the pose from ``receiver`` (a
    `hil_sim.truth_udp.TruthPoseReceiver`; None while no fresh truth pose: no frame, the
    loop holds on frame age)."""
    return make_rendered_source(cfg, receiver.pose, clock=clock,
                                seed=np.random.SeedSequence([int(sc.seed), 0x7E4D]),
                                scene=sc.scene, render=sc.render)
