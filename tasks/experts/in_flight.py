"""The commands still in flight under an action delay, so an expert acts on the state its command will meet.

With ``action_delay_steps = d`` the command given at step t reaches the
controller at step t + d; the d commands before it are queued in
``env.action_delay``. A proportional servo that closes a fraction g of the
*measured* error then sees each correction d steps late: its discrete loop
e[t+1] = e[t] - g e[t-d] overshoots and, for g d large enough, oscillates.
The experts instead predict where the TCP will be when their command
executes (a Smith predictor): the measured pose plus every queued
translation and yaw step, each clipped as the controller clips it. The
servo then closes g of the *predicted* error, e[t+1+d] = (1 - g) e[t+d],
which converges without overshoot for 0 < g <= 1 whatever d is, and phase
switches (reached, closed, lifted) are decided on the predicted state.

The queue is read from the environment, not remembered by the expert, so
the prediction also holds when someone else's commands are executing (the
perturbed commands of DART-style collection, a learner's under DAgger).
"""

from __future__ import annotations

import torch


class InFlight:
    """The queued commands of ``env`` (a task with an ``action_delay``), as motion still to come."""

    def __init__(self, env, pos_scale: float, rot_scale: float):
        self.env, self.pos_scale, self.rot_scale = env, pos_scale, rot_scale

    @property
    def steps(self) -> int:
        """Control steps between giving a command and its execution."""
        return int(self.env.action_delay.steps)

    def motion(self) -> tuple[torch.Tensor, torch.Tensor]:
        """((N, 3) m of TCP translation, (N,) rad of yaw about world z) the queued commands will add."""
        queue = self.env.action_delay.queue
        n, device = self.env.num_envs, self.env.device
        if not queue:
            return torch.zeros(n, 3, device=device), torch.zeros(n, device=device)
        queued = torch.stack(queue).to(device).clamp(-1, 1)
        # pd_ee_delta_pose turns about the TCP's z axis, which points down: +command is -yaw about world z
        return queued[..., :3].sum(0) * self.pos_scale, -queued[..., 5].sum(0) * self.rot_scale
