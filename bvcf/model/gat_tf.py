"""Graph-attention temporal fusion (GAT-TF), eq. 15-17.

The modality nodes (visual, joint state, force, control) form a complete
graph with self-loops, so N(i) is every node. Each of K heads scores a pair
by LeakyReLU(a^T [W h_i || W h_j]) and normalises over j (eq. 15); node i's
update is the concatenation over heads of sigma(sum_j alpha_ij W h_j)
(eq. 16, sigma = ELU). The updated nodes, flattened, step an LSTM over time
(eq. 17). Each half is a switch of its own, so that each ablation removes
only what it names: ``graph=False`` (no graph attention) feeds the nodes,
concatenated, to the LSTM; ``memory=False`` (no temporal memory) feeds the
updated nodes to an MLP of the current step alone; both off (the paper's
w/o GAT-TF, and static attention fusion) is an MLP on the concatenated nodes.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

NODE_NAMES = ("visual", "joint", "force", "control")
"""the graph's nodes, in the order of the attention matrices' rows and columns"""


class GraphAttention(nn.Module):
    """Multi-head graph attention over a complete graph of ``num_nodes`` nodes (eq. 15-16)."""

    def __init__(self, dim: int, heads: int = 4, head_dim: int = 16, negative_slope: float = 0.2):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.W = nn.Linear(dim, heads * head_dim, bias=False)
        self.a_src = nn.Parameter(torch.randn(heads, head_dim) * 0.1)  # a = [a_src || a_dst]
        self.a_dst = nn.Parameter(torch.randn(heads, head_dim) * 0.1)
        self.negative_slope = negative_slope

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h (B, N, dim) -> (h' (B, N, heads * head_dim), alpha (B, heads, N, N), rows i sum to 1 over j)."""
        b, n, _ = h.shape
        wh = self.W(h).view(b, n, self.heads, self.head_dim).transpose(1, 2)  # (B, K, N, d)
        score_i = (wh * self.a_src[None, :, None]).sum(-1)  # a^T part on W h_i
        score_j = (wh * self.a_dst[None, :, None]).sum(-1)  # a^T part on W h_j
        scores = F.leaky_relu(score_i[..., :, None] + score_j[..., None, :], self.negative_slope)
        alpha = torch.softmax(scores, dim=-1)  # eq. 15
        out = F.elu(alpha @ wh)  # eq. 16, per head
        return out.transpose(1, 2).reshape(b, n, self.heads * self.head_dim), alpha


class GATTemporalFusion(nn.Module):
    """Nodes (B, N, dim) per time step -> a fused feature (B, hidden), with an LSTM state across steps."""

    def __init__(self, dim: int, num_nodes: int = 4, heads: int = 4, head_dim: int = 16, hidden: int = 128,
                 graph: bool = True, memory: bool = True):
        super().__init__()
        self.graph, self.memory = graph, memory
        self.num_nodes, self.heads = num_nodes, heads
        self.hidden = hidden
        width = num_nodes * (heads * head_dim if graph else dim)
        if graph:
            self.attention = GraphAttention(dim, heads, head_dim)
        if memory:
            self.lstm = nn.LSTM(width, hidden, batch_first=True)
        else:
            self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())

    def attend(self, nodes: torch.Tensor) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """One time step's graph attention: nodes (B, N, dim) -> (the updated nodes flattened (B, N * heads *
        head_dim), attention (B, heads, N, N)); without graph attention, the nodes flattened and no attention. A
        step's update depends on that step alone, so a rollout computes it once per step (``BVCFPolicy.act``)."""
        if not self.graph:
            return nodes.flatten(1), None
        updated, alpha = self.attention(nodes)
        return updated.flatten(1), alpha

    def recur(self, updated: torch.Tensor, state: Optional[tuple[torch.Tensor, torch.Tensor]] = None):
        """The updated nodes over time (B, T, F) -> (out (B, T, hidden), new LSTM state) (eq. 17); without
        temporal memory, the MLP of each step alone and no state."""
        if not self.memory:
            return self.mlp(updated), None
        return self.lstm(updated, state)

    def step_input(self, updated: torch.Tensor) -> torch.Tensor:
        """What of one step's updated nodes (B, F) a window's recurrence reuses: the LSTM's input gates,
        W_ih x + b_ih + b_hh (B, 4 hidden), computed once per step; without temporal memory, the nodes themselves."""
        if not self.memory:
            return updated
        return F.linear(updated, self.lstm.weight_ih_l0, self.lstm.bias_ih_l0 + self.lstm.bias_hh_l0)

    @property
    def step_input_size(self) -> int:
        """The width of a :meth:`step_input`."""
        return 4 * self.hidden if self.memory else self.mlp[0].in_features

    def window_output(self, inputs: torch.Tensor, counts: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The output at the last step of a window (B, T, .) of :meth:`step_input`s, the LSTM run from a zero
        state over each env's last ``counts`` (B,) steps (all T when None): what ``recur`` gives at the window's
        last step (the same to float precision), with the input half of the LSTM's products done once per step
        instead of once per window (``BVCFPolicy.act`` re-runs the window at every step). The state stays zero
        through a window's steps before its last ``counts``, so every env runs the same T steps: one batch
        whatever the counts, and one graph for ``torch.compile``. Without temporal memory, the MLP on the last
        step."""
        if not self.memory:
            return self.mlp(inputs[:, -1])
        weight = self.lstm.weight_hh_l0
        steps = inputs.shape[1]
        h = c = inputs.new_zeros(inputs.shape[0], self.hidden)
        for k in range(steps):
            gates = torch.addmm(inputs[:, k], h, weight.t())
            i, f, g, o = gates.chunk(4, -1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            if counts is not None:
                started = (counts > steps - 1 - k)[:, None]  # this step is within the env's last counts
                h, c = torch.where(started, h, 0.0), torch.where(started, c, 0.0)
        return h

    def forward(self, nodes: torch.Tensor, state: Optional[tuple[torch.Tensor, torch.Tensor]] = None):
        """nodes (B, T, N, dim) -> (out (B, T, hidden), attention (B, T, heads, N, N) or None, new LSTM state)."""
        b, t, n, d = nodes.shape
        updated, alpha = self.attend(nodes.reshape(b * t, n, d))
        out, state = self.recur(updated.view(b, t, -1), state)
        return out, None if alpha is None else alpha.view(b, t, self.heads, n, n), state
