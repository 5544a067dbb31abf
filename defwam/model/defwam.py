"""DefWAM (paper Sec. III-A, Fig. 1b): PTv3 over robot + scene + goal points -> joint robot and scene flow.

One sample's points form ONE cloud, tokens laid out as
``[robot t-1 (N_r), robot t (N_r), scene t-1 (N_s), scene t (N_s), goal (N_g)]`` (``history_tokens`` = 1:
``[robot t, scene t, goal]``, the t-1 frame entering only as velocity features); scene points marked invalid
by ``scene_valid`` (both frames) and goal points marked invalid by ``goal_valid`` are dropped, so clouds have
variable sizes inside one batch (flat batch with offsets in the backbone; padded tensors + masks here).

Per-point input: normalised coordinates ``(p - center) / coord_scale`` (+ optional RGB in [0, 1]); a learned
type embedding (robot / scene / goal) and a learned frame embedding (t-1 / t / goal) are added after the input
projection. A shared head maps each frame-t robot and scene feature to H x 3 displacements in units of
``flow_scale`` metres; ``forward`` returns metres.

Loss (Eq. 2): per point, the elementwise Huber loss (delta ``huber_delta`` in flow units) divided by delta (=
smooth L1 with beta = delta: the same loss for delta 1; a smaller delta moves it toward L1, which fits the
per-coordinate median instead of the mean, without shrinking its gradients) between predicted and
ground-truth displacements P_{t+h} - P_t, summed over x, y, z and h = 1..H, averaged over the union of robot
and valid scene points; ``robot_only_loss`` (the DefWAM-grip ablation) averages over robot points only.

Heads (``head``): ``"regression"`` is the paper's deterministic shared flow head. ``"wta"`` (not in the paper)
predicts ``num_modes`` = K joint robot + scene flow hypotheses per point plus K mode logits from the pooled
features; training takes, per sample, the hypothesis with the lowest flow loss (winner-takes-all, relaxed by
``wta_epsilon`` so no hypothesis dies) and a cross-entropy on the logits toward the winner. Play data from
one state continues in several ways (which bead, which direction); a regressor averages them and the
gripper hovers between beads, a WTA head keeps each continuation sharp. ``forward`` returns the most likely
mode (or the one asked for); ``forward_modes`` returns all K with their logits.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import DefWAMConfig
from .point import Point
from .ptv3 import PTv3

TYPE_ROBOT, TYPE_SCENE, TYPE_GOAL = 0, 1, 2
FRAME_PREV, FRAME_CUR, FRAME_GOAL = 0, 1, 2


def _check_points(name: str, x, ndim: int, last: int = 3) -> torch.Tensor:
    """Shape / dtype check (finiteness: ``_check_finite``, one host sync for several tensors)."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != ndim or x.shape[-1] != last:
        raise ValueError(f"{name} must have {ndim} dims ending in {last}, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")
    return x


def fourier_features(coord: torch.Tensor, bands: int, max_wavelength: float) -> torch.Tensor:
    """(N, 6 * bands): sin and cos of 2 pi coord / (max_wavelength / 2^k), k = 0..bands-1, per axis."""
    freq = (2.0 ** torch.arange(bands, device=coord.device, dtype=torch.float32)) * (2.0 * torch.pi / max_wavelength)
    ang = (coord.float()[:, :, None] * freq).reshape(coord.shape[0], -1)  # (N, 3 * bands)
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=1).to(coord.dtype)


def nearest_offsets(a: torch.Tensor, b: torch.Tensor, b_valid: torch.Tensor | None = None,
                    max_elems: int = 1 << 24) -> torch.Tensor:
    """(B, N_a, 3): for each point of ``a`` (B, N_a, 3), the offset to its nearest point of ``b`` (B, N_b, 3)
    among those marked in ``b_valid`` (B, N_b) bool (all if None); zeros where a cloud has no valid point.
    Chunked over the batch so that no distance matrix exceeds ``max_elems`` entries."""
    bsz, na, nb = a.shape[0], a.shape[1], b.shape[1]
    if na == 0 or nb == 0:
        return a.new_zeros(a.shape)
    step = max(1, max_elems // max(1, na * nb))
    outs = []
    for lo in range(0, bsz, step):
        aa, bb = a[lo:lo + step], b[lo:lo + step]
        d = torch.cdist(aa, bb, compute_mode="donot_use_mm_for_euclid_dist")  # exact: near-ties resolve alike
        if b_valid is not None:
            d = d.masked_fill(~b_valid[lo:lo + step, None, :], float("inf"))
        idx = d.argmin(dim=2)  # (b, N_a)
        near = torch.gather(bb, 1, idx[..., None].expand(-1, -1, 3))
        off = near - aa
        if b_valid is not None:
            off = off * b_valid[lo:lo + step].any(dim=1)[:, None, None]
        outs.append(off)
    return torch.cat(outs, dim=0)


def squash_offsets(o: torch.Tensor, scale: float) -> torch.Tensor:
    """o / sqrt(scale^2 + |o|^2): linear with slope 1 / scale near 0, unit length far away."""
    return o / torch.sqrt(scale * scale + (o * o).sum(dim=-1, keepdim=True))


def _check_finite(named: dict) -> None:
    flags = torch.stack([torch.isfinite(x).all().to(named[next(iter(named))].device) for x in named.values()])
    if not bool(flags.all()):
        bad = [k for k, ok in zip(named, flags.tolist()) if not ok]
        raise ValueError(f"{', '.join(bad)} contains NaN or inf")


class DefWAM(nn.Module):
    """Goal-conditioned joint robot + scene point-flow predictor."""

    def __init__(self, cfg: DefWAMConfig | None = None):
        super().__init__()
        self.cfg = cfg or DefWAMConfig()
        bcfg = self.cfg.backbone()
        self.backbone = PTv3(bcfg)
        c0 = bcfg.enc_channels[0]
        self.type_embedding = nn.Embedding(3, c0)
        self.frame_embedding = nn.Embedding(3, c0)
        nn.init.normal_(self.type_embedding.weight, std=0.5)
        nn.init.normal_(self.frame_embedding.weight, std=0.5)
        c = self.backbone.out_channels
        hid = self.cfg.head_hidden or 2 * c
        k = self.cfg.modes
        cin = c
        if self.cfg.global_context:
            # mean + max over the token kinds (robot, scene t-1, scene t, goal; without t-1 tokens: 3) -> one
            # context vector per cloud, concatenated to each point's feature
            w = 2 * (4 if self.cfg.history_tokens == 2 else 3) * c
            self.context = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, hid), nn.GELU(), nn.Linear(hid, c))
            cin = 2 * c
        self.head = nn.Sequential(nn.LayerNorm(cin), nn.Linear(cin, hid), nn.GELU(), nn.Linear(hid, 3 * self.cfg.horizon * k))
        nn.init.zeros_(self.head[-1].bias)
        nn.init.normal_(self.head[-1].weight, std=0.01)
        if k > 1:
            # mode logits from the mean and max over every token's feature (robot, scene and goal)
            cm = c if self.cfg.global_context else 2 * c
            self.mode_head = nn.Sequential(nn.LayerNorm(cm), nn.Linear(cm, hid), nn.GELU(), nn.Linear(hid, k))
            nn.init.zeros_(self.mode_head[-1].bias)
            nn.init.normal_(self.mode_head[-1].weight, std=0.01)
        self.register_buffer("center", torch.tensor(self.cfg.center, dtype=torch.float32), persistent=False)

    # ------------------------------------------------------------------ inputs
    def _inputs(self, batch: dict):
        rh = _check_points("robot_hist", batch["robot_hist"], 4)
        sh = _check_points("scene_hist", batch["scene_hist"], 4)
        goal = _check_points("goal", batch["goal"], 3)
        b, t_r, nr, _ = rh.shape
        if t_r != 2 or sh.shape[1] != 2:
            raise ValueError(f"robot_hist / scene_hist need 2 frames [t-1, t], got {tuple(rh.shape)} / {tuple(sh.shape)}")
        ns, ng = sh.shape[2], goal.shape[1]
        if sh.shape[0] != b or goal.shape[0] != b:
            raise ValueError(f"batch sizes differ: robot_hist {b}, scene_hist {sh.shape[0]}, goal {goal.shape[0]}")
        if nr < 1:
            raise ValueError("robot_hist needs at least one robot point")
        dev = rh.device
        sv = batch.get("scene_valid")
        gv = batch.get("goal_valid")
        sv = torch.ones(b, ns, dtype=torch.bool, device=dev) if sv is None else sv.to(dev).bool()
        gv = torch.ones(b, ng, dtype=torch.bool, device=dev) if gv is None else gv.to(dev).bool()
        if sv.shape != (b, ns) or gv.shape != (b, ng):
            raise ValueError(f"scene_valid must be ({b}, {ns}) and goal_valid ({b}, {ng}), got {tuple(sv.shape)} / {tuple(gv.shape)}")
        _check_finite({"robot_hist": rh, "scene_hist": sh, "goal": goal})
        return rh.float(), sh.float(), goal.to(dev).float(), sv, gv

    def forward(self, batch: dict, mode: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict flows (of the most likely mode, or of ``mode`` (B,) long, for the ``wta`` head).

        Args:
            batch: ``robot_hist`` (B, 2, N_r, 3), ``scene_hist`` (B, 2, N_s, 3), ``goal`` (B, N_g, 3) metres, frames
                [t-1, t]; optional ``scene_valid`` (B, N_s) bool, ``goal_valid`` (B, N_g) bool; with ``use_color``
                optional ``robot_color`` (B, N_r, 3), ``scene_color`` (B, N_s, 3), ``goal_color`` (B, N_g, 3).
        Returns:
            robot_flow (B, H, N_r, 3), scene_flow (B, H, N_s, 3): displacements from frame t, metres (float32;
            zero at invalid scene points).
        """
        out = self.forward_modes(batch)
        r, sflow, logits = out["robot_flow"], out["scene_flow"], out["mode_logits"]
        if logits is None:
            return r[:, 0].contiguous(), sflow[:, 0].contiguous()
        if mode is None:
            mode = logits.argmax(dim=1)
        mode = torch.as_tensor(mode, device=r.device).long().reshape(-1)
        ar = torch.arange(r.shape[0], device=r.device)
        return r[ar, mode].contiguous(), sflow[ar, mode].contiguous()

    def step_scale(self, device=None) -> torch.Tensor:
        """(H,) metres per flow unit at each horizon step (``flow_scale``, or ``flow_scale * h / H``)."""
        h = self.cfg.horizon
        if self.cfg.step_scaled_flow:
            return self.cfg.flow_scale * torch.arange(1, h + 1, device=device, dtype=torch.float32) / h
        return torch.full((h,), float(self.cfg.flow_scale), device=device)

    def _frames(self) -> tuple:
        """The history frames that get tokens: (0, 1) = t-1 and t (the paper), (1,) = t only."""
        return (0, 1) if self.cfg.history_tokens == 2 else (1,)

    def _contact(self, rh, sh, goal, sv, gv) -> torch.Tensor:
        """(B, T, 6) ``contact_features`` of every token in the cloud layout (see the config)."""
        near = []
        for f in self._frames():
            near.append((nearest_offsets(rh[:, f], sh[:, f], sv), nearest_offsets(rh[:, f], goal, gv)))
        for f in self._frames():
            near.append((nearest_offsets(sh[:, f], rh[:, f]), nearest_offsets(sh[:, f], goal, gv)))
        near.append((nearest_offsets(goal, sh[:, 1], sv), torch.zeros_like(goal)))
        s = float(self.cfg.contact_scale)
        return torch.cat([torch.cat([squash_offsets(p, s), squash_offsets(q, s)], dim=2) for p, q in near], dim=1)

    def _change(self, pts, sh, goal, sv, gv) -> torch.Tensor:
        """(B, T, 6) ``change_features`` of every token ``pts`` (B, T, 3) (see the config)."""
        cur = sh[:, 1]
        d_s = nearest_offsets(cur, goal, gv).square().sum(dim=2) * sv  # (B, N_s) squared distance to the goal cloud
        d_g = nearest_offsets(goal, cur, sv).square().sum(dim=2) * gv  # (B, N_g) squared distance to the scene
        eps = 1e-8

        def centroid(p, w, valid):
            w = w + eps * valid  # scene == goal: the plain centroid
            return (p * w[..., None]).sum(dim=1) / w.sum(dim=1, keepdim=True).clamp(min=eps)

        c_s, c_g = centroid(cur, d_s, sv.float()), centroid(goal, d_g, gv.float())  # (B, 3)
        s = float(self.cfg.change_scale)
        return torch.cat([squash_offsets(c_s[:, None] - pts, s), squash_offsets(c_g[:, None] - pts, s)], dim=2)

    def forward_modes(self, batch: dict) -> dict:
        """Every hypothesis: ``robot_flow`` (B, K, H, N_r, 3), ``scene_flow`` (B, K, H, N_s, 3) metres and
        ``mode_logits`` (B, K) (None for the ``regression`` head, K = 1). Inputs as :meth:`forward`."""
        rh, sh, goal, sv, gv = self._inputs(batch)
        b, _, nr, _ = rh.shape
        ns, ng = sh.shape[2], goal.shape[1]
        dev = rh.device
        frames = self._frames()
        nf = len(frames)
        pts = torch.cat([rh[:, f] for f in frames] + [sh[:, f] for f in frames] + [goal], dim=1)  # (B, T, 3)
        tcount = pts.shape[1]
        valid = torch.cat([torch.ones(b, nf * nr, dtype=torch.bool, device=dev)] + [sv] * nf + [gv], dim=1)  # (B, T)
        fid = {0: FRAME_PREV, 1: FRAME_CUR}
        kinds = torch.tensor([TYPE_ROBOT * 3 + fid[f] for f in frames] + [TYPE_SCENE * 3 + fid[f] for f in frames]
                             + [TYPE_GOAL * 3 + FRAME_GOAL], device=dev)
        token = torch.repeat_interleave(kinds, torch.tensor([nr] * nf + [ns] * nf + [ng], device=dev), output_size=tcount)
        r0, s0 = (nf - 1) * nr, nf * nr + (nf - 1) * ns  # where the frame-t robot / scene tokens start
        if batch.get("scene_valid") is None and batch.get("goal_valid") is None:
            flat = torch.arange(b * tcount, device=dev)  # every token valid: no host sync for nonzero
        else:
            flat = valid.reshape(-1).nonzero().squeeze(1)  # (N,) valid tokens; clouds contiguous and ascending
        coord = pts.reshape(-1, 3)[flat]
        bidx = flat // tcount
        tok = token[flat % tcount]
        tok_type, tok_frame = tok // 3, tok % 3
        feat = (coord - self.center.to(coord.dtype)) / self.cfg.coord_scale
        if self.cfg.use_color:
            zeros = lambda n: torch.zeros(b, n, 3, device=dev)  # noqa: E731
            rc = batch.get("robot_color", zeros(nr)).to(dev).float()
            sc = batch.get("scene_color", zeros(ns)).to(dev).float()
            gc = batch.get("goal_color", zeros(ng)).to(dev).float()
            col = torch.cat([rc] * nf + [sc] * nf + [gc], dim=1).reshape(-1, 3)[flat]
            feat = torch.cat([feat, col], dim=1)
        if self.cfg.velocity_feature:
            vr = (rh[:, 1] - rh[:, 0]) / self.cfg.flow_scale
            vs = (sh[:, 1] - sh[:, 0]) / self.cfg.flow_scale
            vel = torch.cat([vr] * nf + [vs] * nf + [torch.zeros_like(goal)], dim=1).reshape(-1, 3)[flat]
            feat = torch.cat([feat, vel], dim=1)
        if self.cfg.contact_features:
            feat = torch.cat([feat, self._contact(rh, sh, goal, sv, gv).reshape(-1, 6)[flat]], dim=1)
        if self.cfg.change_features:
            feat = torch.cat([feat, self._change(pts, sh, goal, sv, gv).reshape(-1, 6)[flat]], dim=1)
        if self.cfg.coord_fourier:
            feat = torch.cat([feat, fourier_features(coord, self.cfg.coord_fourier, self.cfg.coord_fourier_max_wavelength)], dim=1)
        extra = self.type_embedding(tok_type) + self.frame_embedding(tok_frame)
        # Points sharing a voxel are ordered by (token kind, x, y, z): a permutation-invariant tie-break.
        tie = torch.argsort(coord[:, 2], stable=True)
        for key in (coord[:, 1], coord[:, 0], tok):
            tie = tie[torch.argsort(key[tie], stable=True)]
        bc = self.backbone.cfg
        point = Point.build(coord, bidx, b, feat, self.cfg.grid_size, depth=bc.serialization_depth,
                            orders=bc.orders, tiebreak=tie, shuffle_orders=self.training and bc.shuffle_orders)
        point = self.backbone(point, extra)
        out = point.feat
        padded = out.new_zeros(b * tcount, out.shape[1]).index_copy(0, flat, out).view(b, tcount, -1)
        h, k = self.cfg.horizon, self.cfg.modes
        robot_feat = padded[:, r0: r0 + nr]
        scene_feat = padded[:, s0: s0 + ns]
        point_feat = torch.cat([robot_feat, scene_feat], dim=1)  # (B, N_r + N_s, C)
        ctx = None
        if self.cfg.global_context:
            pools = []
            cuts = [0, nf * nr] + [nf * nr + (i + 1) * ns for i in range(nf)] + [tcount]  # robot, scene per frame, goal
            for lo, hi in zip(cuts[:-1], cuts[1:]):
                f, m = padded[:, lo:hi], valid[:, lo:hi, None]
                pools.append((f * m).sum(dim=1) / m.sum(dim=1).clamp(min=1))
                pools.append(f.masked_fill(~m, -1e4).amax(dim=1))
            ctx = self.context(torch.cat(pools, dim=1))  # (B, C)
            point_feat = torch.cat([point_feat, ctx[:, None].expand(-1, point_feat.shape[1], -1)], dim=2)
        flows = self.head(point_feat).float()  # (B, N_r + N_s, K * 3H)
        scale = self.step_scale(flows.device)  # (H,)
        flows = flows.view(b, nr + ns, k, h, 3).permute(0, 2, 3, 1, 4) * scale[:, None, None]  # (B, K, H, N, 3)
        robot_flow = flows[:, :, :, :nr]
        scene_flow = flows[:, :, :, nr:] * sv[:, None, None, :, None]
        logits = None
        if k > 1:
            if ctx is not None:
                logits = self.mode_head(ctx).float()  # (B, K)
            else:
                vmask = valid[..., None]
                cnt = vmask.sum(dim=1).clamp(min=1)
                mean = (padded * vmask).sum(dim=1) / cnt
                mx = padded.masked_fill(~vmask, float("-inf")).amax(dim=1)
                logits = self.mode_head(torch.cat([mean, mx], dim=1)).float()  # (B, K)
        return {"robot_flow": robot_flow.contiguous(), "scene_flow": scene_flow.contiguous(), "mode_logits": logits}


    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Huber flow loss (Eq. 2), winner-takes-all over the hypotheses of the ``wta`` head.

        Args:
            batch: forward's keys plus ``robot_flow`` (B, H, N_r, 3) and ``scene_flow`` (B, H, N_s, 3) metres.
        Returns:
            (scalar loss, parts) with parts ``loss_robot`` / ``loss_scene`` (mean per-point loss of each kind),
            ``robot_l2`` / ``scene_l2`` (mean displacement error, metres, over h and points) as floats; with
            the ``wta`` head these are of the winning hypothesis, plus ``loss_mode`` (the logit cross-entropy)
            and ``mode_acc`` (share of samples whose most likely mode is the winner).
        """
        out = self.forward_modes(batch)
        pred_r, pred_s, logits = out["robot_flow"], out["scene_flow"], out["mode_logits"]  # (B, K, H, N, 3)
        gt_r = _check_points("robot_flow", batch["robot_flow"], 4).to(pred_r.device).float()
        gt_s = _check_points("scene_flow", batch["scene_flow"], 4).to(pred_r.device).float()
        if gt_r.shape != pred_r[:, 0].shape or gt_s.shape != pred_s[:, 0].shape:
            raise ValueError(f"robot_flow must be {tuple(pred_r[:, 0].shape)} and scene_flow {tuple(pred_s[:, 0].shape)}, "
                             f"got {tuple(gt_r.shape)} / {tuple(gt_s.shape)}")
        _check_finite({"robot_flow": gt_r, "scene_flow": gt_s})
        b, _, ns, _ = gt_s.shape
        sv = batch.get("scene_valid")
        sv = torch.ones(b, ns, dtype=torch.bool, device=pred_r.device) if sv is None else sv.to(pred_r.device).bool()
        d = self.cfg.huber_delta
        fs = self.step_scale(pred_r.device)[None, None, :, None, None]  # (1, 1, H, 1, 1)
        per_r = F.huber_loss(pred_r / fs, (gt_r[:, None] / fs).expand_as(pred_r), reduction="none", delta=d).sum(dim=(2, 4)) / d  # (B, K, N_r)
        per_s = F.huber_loss(pred_s / fs, (gt_s[:, None] / fs).expand_as(pred_s), reduction="none", delta=d).sum(dim=(2, 4)) / d
        per_s = per_s * sv[:, None]  # (B, K, N_s)
        rel = None
        if self.cfg.robot_relative_weight > 0:
            # flow relative to the robot's mean flow: turn + finger opening / closing
            pr_rel = pred_r - pred_r.mean(dim=3, keepdim=True)
            gt_rel = gt_r - gt_r.mean(dim=2, keepdim=True)
            rel = F.huber_loss(pr_rel / fs, (gt_rel[:, None] / fs).expand_as(pr_rel), reduction="none", delta=d) / d
            rel = rel.sum(dim=(2, 4)).mean(dim=2)  # (B, K) mean over robot points
        wr = float(self.cfg.robot_loss_weight)
        nr = per_r.shape[2]
        n_s_b = sv.sum(dim=1).float()  # (B,)
        k = pred_r.shape[1]
        if k == 1:
            per_r1, per_s1 = per_r[:, 0], per_s[:, 0]
            n_r = per_r1.numel()
            n_s = sv.sum()
            loss_r = per_r1.mean()
            loss_s = per_s1.sum() / n_s.clamp(min=1)
            if self.cfg.robot_only_loss:
                loss = loss_r
            elif wr == 1.0:
                loss = (per_r1.sum() + per_s1.sum()) / (n_r + n_s)
            else:
                loss = (wr * per_r1.sum() + per_s1.sum()) / (wr * n_r + n_s)
            win = torch.zeros(b, dtype=torch.long, device=pred_r.device)
            parts = {}
            if rel is not None:
                loss = loss + float(self.cfg.robot_relative_weight) * rel[:, 0].mean()
                parts["loss_robot_rel"] = float(rel.detach().mean())
        else:
            # per-sample, per-hypothesis loss; the winner is the hypothesis with the lowest one
            if self.cfg.robot_only_loss:
                per_k = per_r.mean(dim=2)  # (B, K)
            else:
                per_k = (wr * per_r.sum(dim=2) + per_s.sum(dim=2)) / (wr * nr + n_s_b)[:, None]
            if rel is not None:
                per_k = per_k + float(self.cfg.robot_relative_weight) * rel
            win = per_k.detach().argmin(dim=1)  # (B,)
            ar = torch.arange(b, device=pred_r.device)
            eps = float(self.cfg.wta_epsilon)
            flow_loss = ((1.0 - eps) * per_k[ar, win] + eps * per_k.mean(dim=1)).mean()
            loss_mode = F.cross_entropy(logits, win)
            loss = flow_loss + float(self.cfg.mode_loss_weight) * loss_mode
            loss_r = per_r[ar, win].mean()
            loss_s = per_s[ar, win].sum() / sv.sum().clamp(min=1)
            parts = {"loss_mode": float(loss_mode.detach()),
                     **({"loss_robot_rel": float(rel.detach()[ar, win].mean())} if rel is not None else {}),
                     "mode_acc": float((logits.detach().argmax(dim=1) == win).float().mean())}
        with torch.no_grad():
            ar = torch.arange(b, device=pred_r.device)
            pr, ps = pred_r[ar, win], pred_s[ar, win]
            l2_r = (pr - gt_r).norm(dim=-1).mean()
            l2_s = ((ps - gt_s).norm(dim=-1) * sv[:, None]).sum() / (sv.sum() * gt_s.shape[1]).clamp(min=1)
        parts = {"loss_robot": float(loss_r.detach()), "loss_scene": float(loss_s.detach()),
                 "robot_l2": float(l2_r), "scene_l2": float(l2_s), **parts}
        return loss, parts

    @torch.no_grad()
    def predict(self, robot_hist: torch.Tensor, scene_hist: torch.Tensor, goal: torch.Tensor,
                scene_valid: torch.Tensor | None = None, goal_valid: torch.Tensor | None = None,
                mode: torch.Tensor | None = None, **extra) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference in eval mode without gradients (the module's training flag is restored).

        Args:
            robot_hist: (B, 2, N_r, 3) robot points at [t-1, t], metres (numpy arrays are accepted too).
            scene_hist: (B, 2, N_s, 3) scene points at [t-1, t].
            goal: (B, N_g, 3) goal points.
            scene_valid / goal_valid: optional (B, N_s) / (B, N_g) bool masks.
            mode: optional (B,) long, the hypothesis to return (``wta`` head; default the most likely).
            extra: optional colour keys (see ``forward``).
        Returns:
            robot_flow (B, H, N_r, 3), scene_flow (B, H, N_s, 3), metres, on the model's device.
        """
        return self._run_eval(lambda batch: self(batch, mode=mode), robot_hist, scene_hist, goal,
                              scene_valid, goal_valid, extra)

    @torch.no_grad()
    def predict_modes(self, robot_hist, scene_hist, goal, scene_valid=None, goal_valid=None, **extra) -> dict:
        """:meth:`forward_modes` in eval mode without gradients (inputs as :meth:`predict`): ``robot_flow``
        (B, K, H, N_r, 3), ``scene_flow`` (B, K, H, N_s, 3), ``mode_logits`` (B, K) or None."""
        return self._run_eval(self.forward_modes, robot_hist, scene_hist, goal, scene_valid, goal_valid, extra)

    def _run_eval(self, fn, robot_hist, scene_hist, goal, scene_valid, goal_valid, extra):
        dev = next(self.parameters()).device
        to = lambda x: None if x is None else torch.as_tensor(x, device=dev)  # noqa: E731
        batch = {"robot_hist": to(robot_hist), "scene_hist": to(scene_hist), "goal": to(goal)}
        if scene_valid is not None:
            batch["scene_valid"] = to(scene_valid)
        if goal_valid is not None:
            batch["goal_valid"] = to(goal_valid)
        batch.update({k: to(v) for k, v in extra.items()})
        was = self.training
        self.eval()
        try:
            return fn(batch)
        finally:
            self.train(was)
