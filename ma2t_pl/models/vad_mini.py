"""VAD-mini: a small, pure-torch VAD (vectorized scene representation) for CPU runs.

Agent queries detect, map vector queries regress polylines, motion queries predict six modes per
agent, and one ego query attends to the agents then the map and plans one trajectory per driving
command, as VAD (hustvl/VAD) does. The backbone, BEV lifting and query blocks are the ones
UniAD-mini uses.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from datamodules.spec import (
    AGENT_FUTURE_STEPS,
    COMMAND_NAMES,
    DEFAULT_BEV_GRID,
    DETECTION_CLASSES,
    EGO_STATUS_FIELDS,
    MAP_CLASSES,
    MAP_VECTOR_CLASSES,
    MAP_VECTOR_POINTS,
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
    grid_to_unit,
    kinematic_prior,
    mlp,
    standardise,
    unit_to_grid,
)
from ma2t_pl.models.losses import (
    dice_bce_loss,
    gather_matched,
    has_targets,
    masked_l1_loss,
    plan_collision_loss,
    polyline_l1_loss,
    set_classification_loss,
    wta_trajectory_loss,
)
from ma2t_pl.models.matching import match_detections, match_polylines
from ma2t_pl.models.traffic_rules import TrafficRuleHead, has_rule_labels, traffic_rule_loss

VAD_TARGET_KEYS: tuple[str, ...] = (
    "gt_boxes",
    "gt_labels",
    "agent_mask",
    "agent_fut_traj",
    "agent_fut_yaw",
    "agent_fut_mask",
    "map_masks",
    "map_vectors",
    "map_vector_labels",
    "ego_fut_traj",
    "ego_fut_mask",
)


class VADMini(EndToEndModel):
    """Vectorized detection, map, motion and planning on geometric BEV features.

    * Det: ``num_queries`` agent queries seeded at the peaks of a per-class BEV centre heatmap
      (focal loss), refined against BEV tokens; Hungarian-matched CE + box L1 (centre as an
      offset from the peak, velocity at full weight). VAD learns its queries from scratch
      (DETR); a set detector of learned queries did not converge in the CPU budget (mAP 0.006
      after 10 epochs), heatmap seeding (TransFusion, as in UniAD-mini) does. Reported score
      and class are the peak's.
    * Map: ``num_map_queries`` vector queries, each a polyline of MAP_VECTOR_POINTS points (grid
      units in the loss, metres in the outputs) and a class over MAP_VECTOR_CLASSES +
      no-object; Hungarian on direction-free point L1 + class cost, loss CE + point L1. An
      auxiliary dense BEV head adds ``map_seg`` (dice + BCE over MAP_CLASSES) so the map IoU
      metric applies to VAD-mini too; it is an addition to VAD, reading BEV only.
    * Motion: agent queries attend to each other and to the map queries; 6 modes x 12 steps as
      residuals on the constant-velocity extrapolation of the detected centre and velocity,
      winner-takes-all on GT-matched queries.
    * Plan: an ego query (learned + ego-status embedding) attends to the agents' motion queries
      (max over modes), then to the map queries, and outputs a 6-step trajectory per command
      (``plan_trajs_per_command [B, 3, 6, 2]``) as cumulative offsets on the constant
      acceleration / yaw-rate rollout of ``ego_status`` (the same prior as UniAD-mini's; VAD
      itself regresses the offsets from zero); ``plan_traj`` is the one of ``batch['command']``.
      Loss: L1 on the GT command's trajectory plus the collision term.
    * Traffic rules (``traffic_rules=True``, default; an addition to VAD): one query reads from
      the BEV what the next stop line demands and how far ahead it is, and (``lead_query=True``,
      default) a second one the road user the ego follows or brakes for
      (:mod:`~ma2t_pl.models.traffic_rules`), supervised in the plan loss; they join the map
      queries (``map`` carries them last) that Motion and Plan attend.

    ``ego_status`` says where ``batch['ego_status']`` enters
    (:func:`~ma2t_pl.models.layers.checked_ego_status`): ``"planner"`` (default) as above;
    ``"bev"`` as official VAD does it (``use_can_bus=True``, ``ego_his_encoder=None``,
    ``ego_lcf_feat_idx=None``), an MLP of it added to every cell of this frame's BEV (after the
    BEV encoder, before the temporal fusion and every head; the history frames' BEV gets none,
    the batch has no ego status of theirs), with the ego query the learned one alone and the
    plans the cumulative offsets from zero; ``"none"`` the same without the BEV MLP. Li et al.
    (CVPR 2024) found that ego status in the planner lets it ignore its cameras.

    ``history=T`` fuses the previous ``T`` keyframes' BEV (no gradients, aligned by ego motion;
    needs ``data.history: T``) into this frame's before every head, as UniAD's and VAD's temporal
    BEV does: one frame shows where agents are, several how fast they move. ``image_stride=4``
    gives the image backbone twice the feature resolution (default 8).
    ``dense_velocity=True`` adds CenterPoint's dense velocity map, supervised at every agent's
    centre cell and read at each query's peak (:class:`DenseVelocityHead`); ``dense_offset=True``
    the same for the centre's offset within its BEV cell (:class:`DenseOffsetHead`); both off by
    default.

    Interface tensors are standardised (LayerNorm without affine) right before injection, so a
    feature noise budget means the same at every point.
    """

    module_names = ("det", "map", "motion", "plan")
    injection_points = (
        InjectionPoint("img", "camera images [B, N, 3, H, W]", "det", "image", (0.0, 1.0)),
        InjectionPoint("det", "agent queries [B, Q, D] into Motion", "motion"),
        InjectionPoint(
            "map", "map vector queries, then the traffic-rule query, [B, V (+ 1), D]", "motion"
        ),
        InjectionPoint("motion", "motion queries [B, Q, M, D] into Plan", "plan"),
        InjectionPoint("plan", "ego query [B, 1, D] into the planning head", "plan"),
    )

    def __init__(
        self,
        grid: BEVGrid = DEFAULT_BEV_GRID,
        dim: int = 64,
        bev_size: tuple[int, int] = (32, 32),
        num_queries: int = 48,
        num_map_queries: int = 32,
        modes: int = 6,
        heights: tuple[float, ...] = DEFAULT_HEIGHTS,
        history: int = 0,
        image_stride: int = 8,
        dense_velocity: bool = False,
        dense_offset: bool = False,
        ego_status: EgoStatus = "planner",
        traffic_rules: bool = True,
        lead_query: bool = True,
    ) -> None:
        super().__init__()
        self.ego_status = checked_ego_status(ego_status, type(self).__name__)
        self.grid = grid
        self.backbone = ImageBackbone(dim, stride=image_stride)
        self.bev = BEVEncoder(grid, dim, tuple(bev_size), tuple(heights))
        self.history_bev, self.temporal_fusion = temporal_parts(
            grid, dim, history, type(self).__name__
        )
        # the ego status in the BEV (BEVFormer's can_bus MLP), only with ego_status="bev"
        self.bev_ego_status_embed = (
            mlp(len(EGO_STATUS_FIELDS), dim, dim) if ego_status == "bev" else None
        )
        # det
        classes = len(DETECTION_CLASSES)
        self.det_queries = HeatmapQueries(dim, classes, num_queries, grid, tuple(bev_size), 2)
        self.det_head = PeakBoxHead(dim, classes)
        self.velocity_head = (
            DenseVelocityHead(dim, grid, tuple(bev_size)) if dense_velocity else None
        )
        self.offset_head = DenseOffsetHead(dim, grid, tuple(bev_size)) if dense_offset else None
        # map
        self.map_decoder = QueryDecoder(num_map_queries, dim, layers=2)
        self.map_cls = mlp(dim, dim, len(MAP_VECTOR_CLASSES) + 1)
        self.map_pts = mlp(dim, dim, MAP_VECTOR_POINTS * 2)
        self.map_seg_head = DenseHead(dim, len(MAP_CLASSES), grid.shape)
        # the traffic-rule query joins the map queries (the stop line is a map element)
        self.traffic_rules = TrafficRuleHead(dim, grid, lead=lead_query) if traffic_rules else None
        # motion: the context is the map queries
        self.motion = MotionDecoder(dim, modes, AGENT_FUTURE_STEPS, grid, num_contexts=1)
        # plan
        self.ego_query = nn.Parameter(torch.randn(1, 1, dim) * 0.1)
        self.ego_status_embed = (
            mlp(len(EGO_STATUS_FIELDS), dim, dim) if ego_status == "planner" else None
        )
        self.plan_agent = mlp(dim, dim, dim)
        self.plan_agent_attn = CrossAttention(dim)
        self.plan_map_attn = CrossAttention(dim)
        self.plan_head = mlp(dim, dim, len(COMMAND_NAMES) * PLAN_STEPS * 2)

    def run(self, batch: Mapping[str, Any]) -> ModelOutput:
        img = self.inject("img", batch["img"])
        bev = self.bev(self.backbone(img), batch["lidar2img"], tuple(img.shape[-2:]))
        bev = add_ego_status_to_bev(self.bev_ego_status_embed, bev, batch["ego_status"])
        bev = fuse_history(
            bev, self.history_bev, self.temporal_fusion, self.backbone, self.bev, batch
        )
        tokens = bev_tokens(bev)
        b = img.shape[0]
        out: dict[str, Any] = {}

        heat, det_q, peak_xy, scores, labels = self.det_queries(bev, tokens)
        logits, code = self.det_head(det_q, peak_xy)
        code, velocity_map = add_dense_velocity(self.velocity_head, bev, code, peak_xy)
        code, offset_map = add_dense_offset(self.offset_head, bev, code, peak_xy)
        out.update(det_boxes=decode_boxes(code), det_scores=scores, det_labels=labels)

        map_q = self.map_decoder(tokens)
        map_logits = self.map_cls(map_q)
        map_unit = torch.sigmoid(self.map_pts(map_q)).unflatten(-1, (MAP_VECTOR_POINTS, 2))
        map_scores, map_labels = map_logits.softmax(-1)[..., :-1].max(-1)
        out["map_vectors"] = unit_to_grid(map_unit, self.grid)
        out["map_vector_scores"] = map_scores
        out["map_vector_labels"] = map_labels
        out["map_seg"] = self.map_seg_head(bev)

        if self.traffic_rules is not None:
            rule_q, rule_out = self.traffic_rules(tokens)
            out.update(rule_out)
            map_q = torch.cat([map_q, rule_q], dim=1)
        agents = self.inject("det", standardise(det_q))
        map_ctx = self.inject("map", standardise(map_q))
        mode_q, trajs, mode_scores = self.motion(agents, code[..., :2], [map_ctx], code[..., 8:10])
        out["motion_trajs"] = trajs
        out["motion_scores"] = mode_scores

        motion_ctx = self.inject("motion", standardise(mode_q))
        ego = self.ego_query.expand(b, -1, -1)
        if self.ego_status_embed is not None:
            ego = ego + self.ego_status_embed(batch["ego_status"]).unsqueeze(1)
        ego = self.plan_agent_attn(ego, self.plan_agent(motion_ctx).amax(dim=2))
        ego = self.plan_map_attn(ego, map_ctx)
        ego = self.inject("plan", standardise(ego))
        offsets = self.plan_head(ego.squeeze(1)).view(b, len(COMMAND_NAMES), PLAN_STEPS, 2)
        plans = offsets.cumsum(2)
        if self.ego_status == "planner":  # a residual on the ego status's rollout
            plans = kinematic_prior(batch["ego_status"], PLAN_STEPS).unsqueeze(1) + plans
        out["plan_trajs_per_command"] = plans
        out["plan_traj"] = plans[
            torch.arange(b, device=plans.device), checked_command(batch["command"])
        ]

        losses: dict[str, Tensor] = {}
        if has_targets(batch, VAD_TARGET_KEYS, type(self).__name__):
            losses = self.losses(
                batch, out, heat, logits, code, map_logits, map_unit, velocity_map, offset_map
            )
        return ModelOutput(out, losses)

    def losses(
        self,
        batch: Mapping[str, Any],
        out: dict[str, Any],
        heat: Tensor,
        logits: Tensor,
        code: Tensor,
        map_logits: Tensor,
        map_unit: Tensor,
        velocity_map: Tensor | None = None,
        offset_map: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """One unweighted loss per module; Det is the matched set loss plus the heatmap's."""

        matches = match_detections(
            logits, code, batch["gt_boxes"], batch["gt_labels"], batch["agent_mask"]
        )
        det = peak_detection_loss(
            heat, logits, code, batch, matches, self.grid, velocity_map, offset_map
        )

        gt_unit = grid_to_unit(batch["map_vectors"], self.grid)
        map_matches = match_polylines(map_logits, map_unit, gt_unit, batch["map_vector_labels"])
        pts_pred, pts_gt = gather_matched(map_unit, gt_unit, map_matches)
        vectors = 2.0 * set_classification_loss(
            map_logits, map_matches, batch["map_vector_labels"]
        ) + 5.0 * polyline_l1_loss(pts_pred, pts_gt)
        seg = dice_bce_loss(out["map_seg"], batch["map_masks"])

        traj, gt = gather_matched(out["motion_trajs"], batch["agent_fut_traj"], matches)
        scores, mask = gather_matched(out["motion_scores"], batch["agent_fut_mask"], matches)
        motion, _ = wta_trajectory_loss(traj, scores, gt, mask)

        plan = masked_l1_loss(out["plan_traj"], batch["ego_fut_traj"], batch["ego_fut_mask"])
        plan = plan + plan_collision_loss(out["plan_traj"], batch)
        if self.traffic_rules is not None and has_rule_labels(batch):
            plan = plan + traffic_rule_loss(out, batch, self.traffic_rules.reach)
        return {"det": det, "map": vectors + seg, "motion": motion, "plan": plan}
