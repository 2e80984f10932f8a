"""Query-side building blocks both mini models share: attention blocks, heads, box coding.

Box coding (the detection regression target) is ``[x, y, z, log w, log l, log h, sin yaw,
cos yaw, vx, vy]``; boxes as the contract gives them are ``[x, y, z, w, l, h, yaw, vx, vy]``.
"""

from __future__ import annotations

from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import COMMAND_NAMES, KEYFRAME_HZ, PLAN_DT, BEVGrid

# Where a model reads ``batch["ego_status"]``: see :func:`checked_ego_status`.
EgoStatus = Literal["planner", "bev", "none"]
EGO_STATUS_OPTIONS: tuple[str, ...] = get_args(EgoStatus)


def standardise(x: Tensor) -> Tensor:
    """Zero mean, unit variance over the feature axis (LayerNorm without affine).

    Applied to every interface tensor right before it is injected, so one feature-noise budget
    (e.g. linf 0.1) means the same relative perturbation at every point.
    """

    return F.layer_norm(x, x.shape[-1:])


def mlp(dim_in: int, dim_hidden: int, dim_out: int) -> nn.Sequential:
    # Not an in-place ReLU: a Linear on [B, L, D] returns a view of its 2-D product, and an
    # in-place op on a view makes autograd copy the whole activation back (CopySlices), three
    # full copies per layer per backward on the occupancy attention's [B * 5, 1024, 2D] FFN.
    return nn.Sequential(nn.Linear(dim_in, dim_hidden), nn.ReLU(), nn.Linear(dim_hidden, dim_out))


class MultiHeadAttention(nn.Module):
    """``nn.MultiheadAttention`` (batch first, no masks, no dropout) without its layout copies.

    ``nn.MultiheadAttention`` turns batch-first inputs sequence-first and back, and copies the
    heads into place around the attention kernel; on CPU memory copies were 17 % of a PGD
    iteration, much of them there (the occupancy attention runs on ``[B * 5, 1024, D]``; the
    change made the iteration 6-8 % faster, ``python -m benchmarks.attention_layout``). Here
    the projections stay in
    ``[B, L, H, head_dim]`` order, which is the layout the fused attention kernel reads and
    writes, so the heads are strided views. Parameter names, shapes, initialisation and the
    order it draws random numbers in are ``nn.MultiheadAttention``'s, so checkpoints of either
    load into the other and a seed gives the same initial weights.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention dim {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query: Tensor, context: Tensor) -> Tensor:
        """``query [B, L, D]`` attends to ``context [B, S, D]`` (keys = values) -> ``[B, L, D]``."""

        b, length, dim = query.shape

        def heads(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
            # [B, n, D] -> [B, H, n, head_dim] as a strided view; separate q, k and v products
            # (not one fused k/v product) keep their gradients free of a stacking copy
            return F.linear(x, weight, bias).unflatten(-1, (self.heads, -1)).transpose(1, 2)

        (w_q, w_k, w_v), (b_q, b_k, b_v) = self.in_proj_weight.chunk(3), self.in_proj_bias.chunk(3)
        out = F.scaled_dot_product_attention(
            heads(query, w_q, b_q), heads(context, w_k, b_k), heads(context, w_v, b_v)
        )  # [B, H, L, head_dim]
        return self.out_proj(out.transpose(1, 2).reshape(b, length, dim))


class CrossAttention(nn.Module):
    """Pre-norm residual attention of ``x`` to ``context`` followed by a residual FFN."""

    def __init__(self, dim: int, heads: int = 4) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn = mlp(dim, 2 * dim, dim)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = x + self.attn(self.norm(x), context)
        return x + self.ffn(self.ffn_norm(x))


class SelfAttention(nn.Module):
    """Pre-norm residual self-attention among queries."""

    def __init__(self, dim: int, heads: int = 4) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)

    def forward(self, x: Tensor) -> Tensor:
        h = self.norm(x)
        return x + self.attn(h, h)


class QueryDecoder(nn.Module):
    """Learned queries refined by ``layers`` rounds of self-attention and attention to BEV tokens."""

    def __init__(self, num_queries: int, dim: int, layers: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.1)
        self.self_attn = nn.ModuleList(SelfAttention(dim, heads) for _ in range(layers))
        self.cross_attn = nn.ModuleList(CrossAttention(dim, heads) for _ in range(layers))

    def forward(self, bev_tokens: Tensor, extra: Tensor | None = None) -> Tensor:
        """``[B, Q (+ E), D]``; ``extra [B, E, D]`` queries (e.g. the ego query) ride along."""

        x = self.queries.unsqueeze(0).expand(bev_tokens.shape[0], -1, -1)
        if extra is not None:
            x = torch.cat([x, extra], dim=1)
        for sa, ca in zip(self.self_attn, self.cross_attn, strict=True):
            x = ca(sa(x), bev_tokens)
        return x


def bev_tokens(bev: Tensor) -> Tensor:
    """``[B, D, R, C]`` -> ``[B, R*C, D]``."""

    return bev.flatten(2).transpose(1, 2)


def grid_to_unit(xy: Tensor, grid: BEVGrid) -> Tensor:
    """Lidar-frame (x, y) -> [0, 1]^2 over the grid."""

    lo = xy.new_tensor([grid.x_min, grid.y_min])
    span = xy.new_tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min])
    return (xy - lo) / span


def unit_to_grid(u: Tensor, grid: BEVGrid) -> Tensor:
    lo = u.new_tensor([grid.x_min, grid.y_min])
    span = u.new_tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min])
    return lo + u * span


def encode_boxes(boxes: Tensor) -> Tensor:
    """Contract boxes ``[..., 9]`` -> regression code ``[..., 10]`` (see the module docstring)."""

    size = boxes[..., 3:6].clamp(min=1e-2).log()
    yaw = boxes[..., 6:7]
    return torch.cat([boxes[..., :3], size, yaw.sin(), yaw.cos(), boxes[..., 7:9]], dim=-1)


def decode_boxes(code: Tensor) -> Tensor:
    """Regression code ``[..., 10]`` -> contract boxes ``[..., 9]``."""

    yaw = torch.atan2(code[..., 6], code[..., 7]).unsqueeze(-1)
    size = code[..., 3:6].clamp(max=4.0).exp()
    return torch.cat([code[..., :3], size, yaw, code[..., 8:10]], dim=-1)


class DenseHead(nn.Module):
    """BEV features ``[B, D, r, c]`` -> logits ``[B, K, R, C]`` at the target grid's size."""

    def __init__(self, dim: int, out_channels: int, out_size: tuple[int, int]) -> None:
        super().__init__()
        self.out_size = out_size
        self.reduce = nn.Sequential(nn.Conv2d(dim, dim // 2, 3, padding=1), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(dim // 2, out_channels, 3, padding=1)

    def forward(self, bev: Tensor) -> Tensor:
        # channels_last: oneDNN convs and the bilinear upsample (and their backward) run about
        # twice as fast on CPU in this layout, with the same values up to float round-off.
        x = self.reduce(bev.contiguous(memory_format=torch.channels_last))
        x = F.interpolate(x, size=self.out_size, mode="bilinear", align_corners=False)
        return self.out(x).contiguous()


class TrajectoryHead(nn.Module):
    """Mode queries for each agent query: ``modes`` trajectories of ``steps`` (x, y) offsets.

    Offsets are predicted per step and accumulated (cumsum), so the output is the displacement
    from the agent's current centre; mode scores are logits.
    """

    def __init__(self, dim: int, modes: int, steps: int) -> None:
        super().__init__()
        self.steps = steps
        self.mode_embed = nn.Parameter(torch.randn(modes, dim) * 0.1)
        self.mode_mlp = mlp(dim, 2 * dim, dim)
        self.traj = mlp(dim, dim, steps * 2)
        self.score = mlp(dim, dim, 1)

    def forward(self, agents: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``agents [B, A, D]`` -> ``(mode queries [B, A, M, D], offsets [B, A, M, T, 2], scores [B, A, M])``."""

        x = agents.unsqueeze(2) + self.mode_embed
        x = x + self.mode_mlp(x)
        steps = self.traj(x).unflatten(-1, (self.steps, 2))
        return x, steps.cumsum(-2), self.score(x).squeeze(-1)


class MotionDecoder(nn.Module):
    """Agent queries -> multi-modal futures, attending to each other and to given contexts.

    Each agent query gets an embedding of its (detached) current centre, one round of
    agent-agent attention, then one attention block per context (map queries, BEV tokens, ...),
    and a :class:`TrajectoryHead`. Trajectories are returned as absolute positions.
    """

    def __init__(self, dim: int, modes: int, steps: int, grid: BEVGrid, num_contexts: int) -> None:
        super().__init__()
        self.grid = grid
        self.pos = mlp(2, dim, dim)
        self.agent_attn = SelfAttention(dim)
        self.context_attn = nn.ModuleList(CrossAttention(dim) for _ in range(num_contexts))
        self.head = TrajectoryHead(dim, modes, steps)

    def forward(
        self,
        agents: Tensor,
        centres: Tensor,
        contexts: list[Tensor],
        velocities: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(mode queries [B, A, M, D], trajectories [B, A, M, T, 2], scores [B, A, M])``.

        With ``velocities [B, A, 2]`` (m/s, detached) the modes are residuals on the
        constant-velocity extrapolation from the centre instead of on the centre itself.
        """

        if len(contexts) != len(self.context_attn):
            raise ValueError(
                f"MotionDecoder expects {len(self.context_attn)} contexts, got {len(contexts)}"
            )
        centres = centres.detach()
        x = self.agent_attn(agents + self.pos(grid_to_unit(centres, self.grid)))
        for block, context in zip(self.context_attn, contexts, strict=True):
            x = block(x, context)
        modes, offsets, scores = self.head(x)
        base = centres[:, :, None, None]
        if velocities is not None:
            steps = offsets.shape[-2]
            t = torch.arange(1, steps + 1, dtype=offsets.dtype, device=offsets.device) / KEYFRAME_HZ
            base = base + velocities.detach()[:, :, None, None] * t[:, None]
        return modes, base + offsets, scores


def kinematic_prior(ego_status: Tensor, steps: int) -> Tensor:
    """Ego waypoints ``[B, steps, 2]`` at constant acceleration and yaw rate, lidar frame (+y
    ahead); a braking ego stops and stays, it never reverses.

    ``ego_status [B, 4]`` is (speed, accel_long, accel_lat, yaw_rate); each 1/KEYFRAME_HZ step
    moves the distance covered at ``max(speed + accel_long * t, 0)`` along the heading at the
    step's midpoint (positive yaw rate turns left, toward -x). With the CAN bus status this
    rollout alone is 0.14 m off at 1 s on the default val split (constant speed: 0.46 m), so the
    planners learn a residual on it instead of the whole trajectory (with
    ``ego_status="planner"``, :func:`checked_ego_status`).
    """

    dt = PLAN_DT
    speed, accel, yaw_rate = ego_status[:, 0:1], ego_status[:, 1:2], ego_status[:, 3:4]
    ends = (torch.arange(steps + 1, dtype=ego_status.dtype, device=ego_status.device) * dt)[None]
    braking = accel < 0
    stop_time = torch.where(braking, speed / (-accel).clamp(min=1e-6), torch.full_like(speed, 1e9))
    t = torch.minimum(ends, stop_time.clamp(min=0))
    travelled = speed * t + 0.5 * accel * t**2  # [B, steps + 1], non-decreasing
    step_length = (travelled[:, 1:] - travelled[:, :-1]).clamp(min=0)
    heading = torch.pi / 2 + yaw_rate * (ends[:, :-1] + 0.5 * dt)  # [B, T]
    step = torch.stack([heading.cos(), heading.sin()], dim=-1) * step_length.unsqueeze(-1)
    return step.cumsum(dim=1)


def checked_ego_status(value: str, model: str) -> str:
    """A model's ``ego_status`` option, after checking it is one of EGO_STATUS_OPTIONS.

    * ``"planner"``: the planner reads the ego status (an embedding added to its ego query, and
      the :func:`kinematic_prior` its plan is a residual on; UniAD-mini's Motion also
      extrapolates the ego query at the ego's speed).
    * ``"bev"``: an MLP of the ego status is added to every cell of the current frame's BEV
      (:func:`add_ego_status_to_bev`), as BEVFormer adds its CAN bus MLP to every BEV query
      (official UniAD and VAD, ``use_can_bus=True``); no head reads the ego status itself.
    * ``"none"``: the ego status is not read at all.

    Li et al. (Is Ego Status All You Need, CVPR 2024) found that planner-side ego status lets a
    planner ignore its cameras; ``"bev"`` and ``"none"`` close that shortcut.
    """

    if value not in EGO_STATUS_OPTIONS:
        allowed = ", ".join(repr(v) for v in EGO_STATUS_OPTIONS)
        raise ValueError(f"{model}: ego_status must be one of {allowed}, got {value!r}")
    return value


def add_ego_status_to_bev(embed: nn.Module | None, bev: Tensor, ego_status: Tensor) -> Tensor:
    """``bev [B, D, r, c]`` plus ``embed(ego_status) [B, D]`` at every cell; unchanged when
    ``embed`` is None (BEVFormer's ``bev_queries + can_bus_mlp(can_bus)``)."""

    if embed is None:
        return bev
    return bev + embed(ego_status.to(bev.dtype))[:, :, None, None]


def checked_command(command: Tensor) -> Tensor:
    """``batch['command']`` after checking it is ``[B]`` integers in RIGHT / LEFT / FORWARD."""

    if command.dim() != 1 or command.dtype != torch.long:
        raise ValueError(
            f"batch['command'] must be int64 [B], got {command.dtype} {tuple(command.shape)}"
        )
    if command.numel() and (command.min() < 0 or command.max() >= len(COMMAND_NAMES)):
        raise ValueError(
            f"batch['command'] must be in 0..{len(COMMAND_NAMES) - 1}, got {command.tolist()}"
        )
    return command
