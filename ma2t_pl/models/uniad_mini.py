"""UniAD-mini: a small, pure-torch UniAD (track -> map -> motion -> occ -> plan) for CPU runs.

The stages and their interfaces follow UniAD (OpenDriveLab/UniAD); sizes are cut down so a
batch of four 128x72 six-camera samples trains in a fraction of a second on two CPU threads.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import (
    AGENT_FUTURE_STEPS,
    DEFAULT_BEV_GRID,
    DETECTION_CLASSES,
    EGO_STATUS_FIELDS,
    MAP_CLASSES,
    OCC_FRAMES,
    PLAN_STEPS,
    BEVGrid,
)
from ma2t_pl.injection import EndToEndModel, InjectionPoint, ModelOutput
from ma2t_pl.models.backbone import ImageBackbone
from ma2t_pl.models.bev import DEFAULT_HEIGHTS, BEVEncoder, fuse_history, temporal_parts
from ma2t_pl.models.heatmap import (
    DenseOffsetHead,
    DenseVelocityHead,
    HeatmapQueries,
    PeakBoxHead,
    add_dense_offset,
    add_dense_velocity,
    peak_detection_loss,
)
from ma2t_pl.models.layers import (
    CrossAttention,
    DenseHead,
    EgoStatus,
    MotionDecoder,
    QueryDecoder,
    add_ego_status_to_bev,
    bev_tokens,
    checked_command,
    checked_ego_status,
    decode_boxes,
    kinematic_prior,
    mlp,
    standardise,
)
from ma2t_pl.models.losses import (
    dice_bce_loss,
    has_targets,
    masked_l2_loss,
    plan_collision_loss,
    wta_trajectory_loss,
)
from ma2t_pl.models.matching import match_detections
from ma2t_pl.models.traffic_rules import TrafficRuleHead, has_rule_labels, traffic_rule_loss

UNIAD_TARGET_KEYS: tuple[str, ...] = (
    "gt_boxes",
    "gt_labels",
    "agent_mask",
    "agent_fut_traj",
    "agent_fut_yaw",
    "agent_fut_mask",
    "map_masks",
    "occ_future",
    "ego_fut_traj",
    "ego_fut_mask",
)


class UniADMini(EndToEndModel):
    """Query-based track, BEV map, motion, occupancy and planning on geometric BEV features.

    * Track: a per-class BEV centre heatmap (Gaussian targets, focal loss) whose top
      ``num_queries`` peaks seed the detection queries (TransFusion); they and one ego ("sdc")
      query are refined against BEV tokens; class logits over DETECTION_CLASSES + no-object and
      boxes (centre as an offset from the peak, with velocity), Hungarian matched CE + L1. The
      reported score and class are the peak's. Identities across frames are left to the tracker.
    * Map: a dense BEV segmentation head (dice + BCE over MAP_CLASSES) and ``num_map_queries``
      lane queries attending to BEV; the lane queries learn through the motion and plan losses.
    * Motion: agent and ego queries attend to each other, the lane queries and BEV; 6 modes x 12
      steps (cumulative offsets on the constant-velocity extrapolation of the detected centre
      and velocity; the ego at its current speed) with mode scores; winner-takes-all on
      GT-matched queries and on the ego query against the ego's future.
    * Occ: BEV cells of each future frame, average-pooled by ``occ_stride`` (default 1; 2 gives
      4 m cells and a 26 % faster training step), attend to the agents' motion queries (max over
      modes), then a dense head upsamples to the target grid, as UniAD's OccHead attends on a
      4x downsampled BEV; dice + BCE against ``occ_future``.
    * Plan: the ego motion queries with the command embedding (max over modes) plus an ego-status
      embedding attend to the agents' motion queries and BEV (``plan_layers`` rounds); 6
      cumulative waypoint offsets on the constant acceleration / yaw-rate rollout of
      ``ego_status`` (:func:`~ma2t_pl.models.layers.kinematic_prior`);
      masked L2 plus UniAD's three-margin collision term.
    * Traffic rules (``traffic_rules=True``, default; an addition to UniAD): one query reads
      from the BEV what the next stop line demands and how far ahead it is, and
      (``lead_query=True``, default) a second one the road user the ego follows or brakes for
      (:mod:`~ma2t_pl.models.traffic_rules`), supervised in the plan loss; they join the BEV
      tokens the planner attends.

    ``ego_status`` says where ``batch['ego_status']`` enters
    (:func:`~ma2t_pl.models.layers.checked_ego_status`):
    ``"planner"`` (default) as above; ``"bev"`` as official UniAD does it, an MLP of it added to
    every cell of this frame's BEV (after the BEV encoder, before the temporal fusion and every
    head; the history frames' BEV gets none, the batch has no ego status of theirs), with no
    ego-status embedding, the plan the cumulative offsets from zero and the ego query of Motion
    at zero velocity; ``"none"`` the same without the BEV MLP. Li et al. (CVPR 2024) found that
    ego status in the planner lets it ignore its cameras.

    ``history=T`` fuses the previous ``T`` keyframes' BEV (no gradients, aligned by ego motion;
    needs ``data.history: T``) into this frame's before every head, as UniAD's and VAD's temporal
    BEV does: one frame shows where agents are, several how fast they move. ``image_stride=4``
    gives the image backbone twice the feature resolution (default 8).
    ``dense_velocity=True`` adds CenterPoint's dense velocity map, supervised at every agent's
    centre cell and read at each query's peak (:class:`DenseVelocityHead`); ``dense_offset=True``
    the same for the centre's offset within its BEV cell (:class:`DenseOffsetHead`); both off by
    default.

    Every interface tensor is standardised (LayerNorm without affine: zero mean, unit variance per
    token) right before its injection point, so a feature noise budget such as linf 0.1 is the
    same relative perturbation at every point. ``motion_plan`` carries all motion queries
    ``[B, Q + 1, M, D]``: rows ``0..Q-1`` the agents, row ``Q`` the ego query.
    """

    module_names = ("track", "map", "motion", "occ", "plan")
    injection_points = (
        InjectionPoint("img", "camera images [B, N, 3, H, W]", "track", "image", (0.0, 1.0)),
        InjectionPoint("track_motion", "track queries (agents + ego) into Motion", "motion"),
        InjectionPoint("map_motion", "lane queries into Motion", "motion"),
        InjectionPoint("motion_occ", "agent motion queries [B, Q, M, D] into Occ", "occ"),
        InjectionPoint("motion_plan", "motion queries (agents + ego) into Plan", "plan"),
    )

    def __init__(
        self,
        grid: BEVGrid = DEFAULT_BEV_GRID,
        dim: int = 64,
        bev_size: tuple[int, int] = (32, 32),
        num_queries: int = 48,
        num_map_queries: int = 16,
        modes: int = 6,
        heights: tuple[float, ...] = DEFAULT_HEIGHTS,
        plan_layers: int = 2,
        history: int = 0,
        image_stride: int = 8,
        occ_stride: int = 1,
        dense_velocity: bool = False,
        dense_offset: bool = False,
        ego_status: EgoStatus = "planner",
        traffic_rules: bool = True,
        lead_query: bool = True,
    ) -> None:
        super().__init__()
        self.ego_status = checked_ego_status(ego_status, type(self).__name__)
        if occ_stride < 1 or bev_size[0] % occ_stride or bev_size[1] % occ_stride:
            raise ValueError(
                f"UniADMini: occ_stride must be >= 1 and divide bev_size {tuple(bev_size)}, "
                f"got {occ_stride}"
            )
        self.occ_stride = occ_stride
        self.grid = grid
        self.num_queries = num_queries
        self.backbone = ImageBackbone(dim, stride=image_stride)
        self.bev = BEVEncoder(grid, dim, tuple(bev_size), tuple(heights))
        self.history_bev, self.temporal_fusion = temporal_parts(
            grid, dim, history, type(self).__name__
        )
        # the ego status in the BEV (BEVFormer's can_bus MLP), only with ego_status="bev"
        self.bev_ego_status_embed = (
            mlp(len(EGO_STATUS_FIELDS), dim, dim) if ego_status == "bev" else None
        )
        # track
        classes = len(DETECTION_CLASSES)
        self.track = HeatmapQueries(dim, classes, num_queries, grid, tuple(bev_size), layers=2)
        self.sdc_query = nn.Parameter(torch.randn(1, 1, dim) * 0.1)
        self.det_head = PeakBoxHead(dim, classes)
        self.velocity_head = (
            DenseVelocityHead(dim, grid, tuple(bev_size)) if dense_velocity else None
        )
        self.offset_head = DenseOffsetHead(dim, grid, tuple(bev_size)) if dense_offset else None
        # map
        self.map_seg_head = DenseHead(dim, len(MAP_CLASSES), grid.shape)
        self.map_decoder = QueryDecoder(num_map_queries, dim, layers=1)
        # motion: contexts are the lane queries and the BEV tokens
        self.motion = MotionDecoder(dim, modes, AGENT_FUTURE_STEPS, grid, num_contexts=2)
        # occ
        self.occ_agent = mlp(dim, dim, dim)
        self.occ_time = nn.Parameter(torch.randn(OCC_FRAMES, 1, dim) * 0.1)
        self.occ_attn = CrossAttention(dim)
        self.occ_head = DenseHead(dim, 1, grid.shape)
        # plan
        self.command_embed = nn.Embedding(3, dim)
        self.ego_status_embed = (
            mlp(len(EGO_STATUS_FIELDS), dim, dim) if ego_status == "planner" else None
        )
        self.plan_ego = mlp(2 * dim, dim, dim)
        self.plan_agent = mlp(dim, dim, dim)
        self.plan_agent_attn = nn.ModuleList(CrossAttention(dim) for _ in range(plan_layers))
        self.plan_bev_attn = nn.ModuleList(CrossAttention(dim) for _ in range(plan_layers))
        self.plan_head = mlp(dim, dim, PLAN_STEPS * 2)
        # the traffic-rule query joins the BEV tokens the planner attends
        self.traffic_rules = TrafficRuleHead(dim, grid, lead=lead_query) if traffic_rules else None

    def run(self, batch: Mapping[str, Any]) -> ModelOutput:
        img = self.inject("img", batch["img"])
        bev = self.bev(self.backbone(img), batch["lidar2img"], tuple(img.shape[-2:]))
        bev = add_ego_status_to_bev(self.bev_ego_status_embed, bev, batch["ego_status"])
        bev = fuse_history(
            bev, self.history_bev, self.temporal_fusion, self.backbone, self.bev, batch
        )
        tokens = bev_tokens(bev)
        b, q = img.shape[0], self.num_queries
        out: dict[str, Any] = {}

        # track: agent queries + the ego query, decoded together
        heat, track_q, peak_xy, scores, labels = self.track(
            bev, tokens, self.sdc_query.expand(b, -1, -1)
        )
        logits, code = self.det_head(track_q[:, :q], peak_xy)
        code, velocity_map = add_dense_velocity(self.velocity_head, bev, code, peak_xy)
        code, offset_map = add_dense_offset(self.offset_head, bev, code, peak_xy)
        out.update(det_boxes=decode_boxes(code), det_scores=scores, det_labels=labels)

        # map
        out["map_seg"] = self.map_seg_head(bev)
        lanes = self.map_decoder(tokens)

        # motion: the ego query sits at the lidar origin
        agents = self.inject("track_motion", standardise(track_q))
        lanes = self.inject("map_motion", standardise(lanes))
        if self.ego_status == "planner":
            speed = batch["ego_status"][:, :1].to(code.dtype)
        else:  # the ego's speed reaches Motion through the BEV only, or not at all
            speed = code.new_zeros(b, 1)
        centres = torch.cat([code[..., :2], code.new_zeros(b, 1, 2)], dim=1)
        ego_vel = torch.cat([torch.zeros_like(speed), speed], dim=-1).unsqueeze(1)
        velocities = torch.cat([code[..., 8:10], ego_vel], dim=1)
        mode_q, trajs, mode_scores = self.motion(agents, centres, [lanes, tokens], velocities)
        out["motion_trajs"] = trajs[:, :q]
        out["motion_scores"] = mode_scores[:, :q]

        # occ: one query set per future frame, all frames in one batched attention, on the BEV
        # pooled by occ_stride (UniAD's OccHead attends on a 4x downsampled BEV, then upsamples)
        occ_in = self.inject("motion_occ", standardise(mode_q[:, :q]))
        agent_tok = self.occ_agent(occ_in).amax(dim=2)  # [B, Q, D]
        frames = OCC_FRAMES
        coarse = F.avg_pool2d(bev, self.occ_stride) if self.occ_stride > 1 else bev
        keys = (agent_tok.unsqueeze(1) + self.occ_time).flatten(0, 1)  # [B*F, Q, D]
        cells = (bev_tokens(coarse).unsqueeze(1) + self.occ_time).flatten(0, 1)  # [B*F, r*c, D]
        occ_feat = self.occ_attn(cells, keys).transpose(1, 2).reshape(b * frames, *coarse.shape[1:])
        out["occ_logits"] = self.occ_head(occ_feat).view(b, frames, *self.grid.shape)

        # plan
        ctx = self.inject("motion_plan", standardise(mode_q))
        ego_modes = ctx[:, q]  # [B, M, D]
        cmd = (
            self.command_embed(checked_command(batch["command"])).unsqueeze(1).expand_as(ego_modes)
        )
        ego = self.plan_ego(torch.cat([ego_modes, cmd], dim=-1)).amax(dim=1)
        if self.ego_status_embed is not None:
            ego = ego + self.ego_status_embed(batch["ego_status"])
        ego = ego.unsqueeze(1)
        agent_ctx = self.plan_agent(ctx[:, :q]).amax(dim=2)
        scene = tokens
        if self.traffic_rules is not None:
            rule_q, rule_out = self.traffic_rules(tokens)
            out.update(rule_out)
            scene = torch.cat([tokens, rule_q], dim=1)
        for agent_attn, bev_attn in zip(self.plan_agent_attn, self.plan_bev_attn, strict=True):
            ego = bev_attn(agent_attn(ego, agent_ctx), scene)
        plan = self.plan_head(ego.squeeze(1)).view(b, PLAN_STEPS, 2).cumsum(dim=1)
        if self.ego_status == "planner":  # a residual on the ego status's rollout
            plan = kinematic_prior(batch["ego_status"], PLAN_STEPS) + plan
        out["plan_traj"] = plan

        losses: dict[str, Tensor] = {}
        if has_targets(batch, UNIAD_TARGET_KEYS, type(self).__name__):
            losses = self.losses(
                batch, out, heat, logits, code, trajs, mode_scores, velocity_map, offset_map
            )
        return ModelOutput(out, losses)

    def losses(
        self,
        batch: Mapping[str, Any],
        out: dict[str, Any],
        heat: Tensor,
        logits: Tensor,
        code: Tensor,
        trajs: Tensor,
        mode_scores: Tensor,
        velocity_map: Tensor | None = None,
        offset_map: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """One unweighted loss per module; ``trajs``/``mode_scores`` include the ego row.

        Track is the matched set loss of the queries plus the focal loss of the heatmap.
        """

        matches = match_detections(
            logits, code, batch["gt_boxes"], batch["gt_labels"], batch["agent_mask"]
        )
        track = peak_detection_loss(
            heat, logits, code, batch, matches, self.grid, velocity_map, offset_map
        )

        # motion rows: matched agents, then the ego query against the ego's (shorter) future
        q = self.num_queries
        pad = AGENT_FUTURE_STEPS - PLAN_STEPS
        ego_gt = nn.functional.pad(batch["ego_fut_traj"], (0, 0, 0, pad))
        ego_mask = nn.functional.pad(batch["ego_fut_mask"], (0, pad))
        rows_pred = [trajs[i, qi] for i, (qi, _) in enumerate(matches)] + [trajs[:, q]]
        rows_score = [mode_scores[i, qi] for i, (qi, _) in enumerate(matches)]
        rows_gt = [batch["agent_fut_traj"][i, g] for i, (_, g) in enumerate(matches)] + [ego_gt]
        rows_mask = [batch["agent_fut_mask"][i, g] for i, (_, g) in enumerate(matches)]
        motion, _ = wta_trajectory_loss(
            torch.cat(rows_pred),
            torch.cat([*rows_score, mode_scores[:, q]]),
            torch.cat(rows_gt),
            torch.cat([*rows_mask, ego_mask]),
        )
        plan = masked_l2_loss(out["plan_traj"], batch["ego_fut_traj"], batch["ego_fut_mask"])
        plan = plan + plan_collision_loss(out["plan_traj"], batch)
        if self.traffic_rules is not None and has_rule_labels(batch):
            plan = plan + traffic_rule_loss(out, batch, self.traffic_rules.reach)
        return {
            "track": track,
            "map": dice_bce_loss(out["map_seg"], batch["map_masks"]),
            "motion": motion,
            "occ": dice_bce_loss(
                out["occ_logits"], batch["occ_future"], mask=batch.get("occ_mask")
            ),
            "plan": plan,
        }
