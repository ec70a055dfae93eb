"""The horizon loss of the MPC (paper eq. 5–6), as the authors' code normalises it (DESIGN §3b):

L = (1/h) Σ_f (1/N_f) Σ_{i active, y_i < y_goal} ½ (y_goal − y_i,f)²,

N_f counting every particle emitted by step f. Normalisation changes step sizes, not the optimum.
"""

import warp as wp

from .common import MODULE, STATUS_ACTIVE
from .integrate import EmitterData, emitted_count


# computeLoss for one step f of the horizon, added into the loss of each world.
@wp.kernel(module=MODULE)
def accumulate_horizon_loss(
    # Model:
    particles_per_world: int,
    emitters: wp.array(dtype=EmitterData),
    y_goal: float,
    horizon: float,
    # State in:
    sim_step_in: wp.array(dtype=int),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    loss_out: wp.array(dtype=float),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    w = i // particles_per_world
    gap = y_goal - particle_x_in[i][1]
    if gap > 0.0:
        n_f = wp.max(emitted_count(emitters[w], sim_step_in[0]), 1)
        wp.atomic_add(loss_out, w, 0.5 * gap * gap / (horizon * float(n_f)))
