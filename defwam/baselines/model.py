"""Goal-conditioned diffusion policies over joint-space action sequences: GC-DP3 and SculptDiff.

Both denoise an action sequence ``a (B, H, dof + 1)`` = joint targets (normalised to [-1, 1] by the
training data's per-joint range) and the grasp command (+1 closed, -1 open), conditioned on one vector
(FiLM in every U-Net block) made of:

- the observed point cloud of the two history frames [t-1, t], each encoded separately (DP3's
  ``n_obs_steps = 2``): scene points, for GC-DP3 together with the robot's points (an extra 0/1 channel
  tells them apart; DP3's camera cloud includes the gripper);
- the proprioceptive state of both frames (joint positions normalised like the actions, grasp state),
  through a small MLP (DP3's ``agent_pos`` branch);
- the goal point cloud, through its own encoder (``share_goal_encoder=False``, the default) or the scene
  encoder: the "conditioning latent for the goal point cloud" of the paper's GC-DP3.

``method="gc-dp3"``: point encoders are :class:`~defwam.baselines.nets.DP3Encoder` (per-point MLP +
max-pool). ``method="sculptdiff"``: one :class:`~defwam.baselines.nets.PointBERTEncoder` (shared by scene
and goal, separate linear projections), optionally pretrained by masked point modelling
(:mod:`defwam.baselines.train`).

Noise schedules and samplers are ``diffusers``' ``DDPMScheduler`` (training: ``add_noise``) and
``DDIMScheduler`` (inference, ``num_inference_steps``, eta = 0), with DP3's settings: 100 training steps,
``squaredcos_cap_v2`` betas, ``prediction_type="sample"``, clipped samples.

Coordinates enter as ``(p - center) / coord_scale`` (same defaults as DefWAM). No augmentation is applied
to the baselines: the actions are joint angles, which a rotation of the scene about the workspace centre
does not transform consistently.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .nets import ConditionalUnet1D, DP3Encoder, PointBERTEncoder

from defwam.config import Config

__all__ = ["DIFFUSION_METHODS", "PRESETS", "DiffusionConfig", "GoalDiffusionPolicy", "make_schedulers"]

DIFFUSION_METHODS = ("gc-dp3", "sculptdiff")

PRESETS = {
    # down_dims, encoder MLP, step embedding, PointBERT (groups, group size, dim, depth, heads)
    "tiny": dict(down_dims=(32, 64, 128), encoder_hidden=(32, 64, 128), step_embed_dim=64,
                 pb_num_groups=16, pb_group_size=16, pb_dim=64, pb_depth=2, pb_heads=4, pb_mlp=(32, 64, 128)),
    "small": dict(down_dims=(128, 256, 512), encoder_hidden=(64, 128, 256), step_embed_dim=128,
                  pb_num_groups=32, pb_group_size=16, pb_dim=128, pb_depth=4, pb_heads=4, pb_mlp=(64, 128, 256)),
    # DP3's U-Net widths; PointBERT's published transformer (12 x 384, 6 heads, 64 groups of 32, mini-PointNet
    # 128-256 / 512-384)
    "base": dict(down_dims=(512, 1024, 2048), encoder_hidden=(64, 128, 256), step_embed_dim=128,
                 pb_num_groups=64, pb_group_size=32, pb_dim=384, pb_depth=12, pb_heads=6, pb_mlp=(128, 256, 512)),
}


@dataclass
class DiffusionConfig(Config):
    """Configuration of a goal-conditioned diffusion policy (saved in its checkpoint).

    method: "gc-dp3" (DP3 point encoders) or "sculptdiff" (PointBERT encoder).
    preset: "tiny" | "small" | "base": network sizes (``PRESETS``); fields set to None take the preset's value.
    dof: action joint dimension (gripper Panda 8, paddle 7).
    horizon: H, predicted action steps (DP3: 16); must be divisible by 2 ** (len(down_dims) - 1).
    n_obs_steps: observation frames (2: t-1, t; the only value the data pipeline provides).
    num_train_timesteps: diffusion steps of the training schedule (DP3: 100).
    num_inference_steps: DDIM steps at inference (DP3: 10).
    beta_schedule: diffusers beta schedule name.
    prediction_type: "sample" (DP3) or "epsilon" (Diffusion Policy).
    clip_sample: clip the denoised sample to [-1, 1] in each scheduler step.
    action_frame: "absolute" (DP3: the joint targets themselves, normalised by the data's per-joint range) or
        "relative" (the targets minus the current joints q_t, normalised by the data's range of those offsets:
        a finer resolution for the small per-step motions; the grasp channel is the same in both).
    encoder_dim: size of each point-cloud feature (DP3: 64).
    state_dim: size of each frame's proprioception feature.
    encoder_hidden: DP3 per-point MLP widths (None = preset).
    down_dims: U-Net channel widths (None = preset).
    kernel_size, n_groups: U-Net conv kernel and GroupNorm groups.
    step_embed_dim: diffusion-step embedding size (None = preset).
    robot_points_in_cloud: add the robot's points (label channel 1) to the observed cloud (None = True for
        gc-dp3, False for sculptdiff, whose encoder sees the deformable only).
    robot_cloud_points: at most this many robot points join the cloud (a fixed stride over the robot's
        point order, so the same links keep their points; None = all). DP3 also downsamples its cloud.
    share_goal_encoder: gc-dp3: encode the goal with the scene encoder's weights (SculptDiff always shares
        its PointBERT, with separate projections).
    pb_num_groups, pb_group_size, pb_dim, pb_depth, pb_heads: PointBERT patches / transformer (None = preset).
    pb_mlp: PointBERT mini-PointNet widths (first MLP c1 -> c2, second 2 c2 -> c3 -> pb_dim; None = preset).
    center, coord_scale: input coordinates are (p - center) / coord_scale (metres).
    """

    method: str = "gc-dp3"
    preset: str = "small"
    dof: int = 8
    horizon: int = 16
    n_obs_steps: int = 2
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"
    clip_sample: bool = True
    action_frame: str = "absolute"
    encoder_dim: int = 64
    state_dim: int = 64
    encoder_hidden: tuple | None = None
    down_dims: tuple | None = None
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int | None = None
    robot_points_in_cloud: bool | None = None
    robot_cloud_points: int | None = 64
    share_goal_encoder: bool = False
    pb_num_groups: int | None = None
    pb_group_size: int | None = None
    pb_dim: int | None = None
    pb_depth: int | None = None
    pb_heads: int | None = None
    pb_mlp: tuple | None = None
    center: tuple = (0.5, 0.0, 0.2)
    coord_scale: float = 0.3

    def __post_init__(self):
        if self.method not in DIFFUSION_METHODS:
            raise ValueError(f"DiffusionConfig.method must be one of {DIFFUSION_METHODS}, got {self.method!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"DiffusionConfig.preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        for k, v in PRESETS[self.preset].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        if self.robot_points_in_cloud is None:
            self.robot_points_in_cloud = self.method == "gc-dp3"
        self.encoder_hidden = tuple(int(x) for x in self.encoder_hidden)
        self.down_dims = tuple(int(x) for x in self.down_dims)
        self.pb_mlp = tuple(int(x) for x in self.pb_mlp)
        if len(self.pb_mlp) != 3 or min(self.pb_mlp) < 1:
            raise ValueError(f"DiffusionConfig.pb_mlp must be three widths >= 1, got {self.pb_mlp}")
        if self.robot_cloud_points is not None and (int(self.robot_cloud_points) != self.robot_cloud_points
                                                    or self.robot_cloud_points < 1):
            raise ValueError(f"DiffusionConfig.robot_cloud_points must be None or >= 1, got {self.robot_cloud_points}")
        self.center = tuple(float(x) for x in self.center)
        for name in ("dof", "horizon", "num_train_timesteps", "num_inference_steps", "encoder_dim", "state_dim",
                     "kernel_size", "n_groups", "step_embed_dim", "pb_num_groups", "pb_group_size", "pb_dim",
                     "pb_depth", "pb_heads"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"DiffusionConfig.{name} must be an integer >= 1, got {v!r}")
        if self.n_obs_steps != 2:
            raise ValueError(f"DiffusionConfig.n_obs_steps must be 2 (frames t-1, t), got {self.n_obs_steps}")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(f"DiffusionConfig.num_inference_steps ({self.num_inference_steps}) must be <= "
                             f"num_train_timesteps ({self.num_train_timesteps})")
        f = 2 ** (len(self.down_dims) - 1)
        if self.horizon % f:
            raise ValueError(f"DiffusionConfig.horizon must be divisible by {f} (U-Net downsampling), got {self.horizon}")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"DiffusionConfig.down_dims {self.down_dims} must be divisible by n_groups={self.n_groups}")
        if self.pb_dim % self.pb_heads:
            raise ValueError(f"DiffusionConfig.pb_dim ({self.pb_dim}) must be divisible by pb_heads ({self.pb_heads})")
        if self.action_frame not in ("absolute", "relative"):
            raise ValueError(f"DiffusionConfig.action_frame must be 'absolute' or 'relative', got {self.action_frame!r}")
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"DiffusionConfig.prediction_type must be 'sample' or 'epsilon', got {self.prediction_type!r}")
        if len(self.center) != 3 or not self.coord_scale > 0:
            raise ValueError(f"DiffusionConfig.center must be (x, y, z) and coord_scale > 0, got {self.center}, {self.coord_scale}")


def make_schedulers(cfg: DiffusionConfig):
    """(DDPMScheduler for training, DDIMScheduler for inference) with the same betas (diffusers)."""
    try:
        from diffusers import DDIMScheduler, DDPMScheduler
    except ImportError as e:  # pragma: no cover - diffusers is installed with the baselines
        raise ImportError("the diffusion baselines need `diffusers` (pip install diffusers)") from e

    kw = dict(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule, clip_sample=cfg.clip_sample,
              prediction_type=cfg.prediction_type)
    return DDPMScheduler(variance_type="fixed_small", **kw), DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **kw)


class GoalDiffusionPolicy(nn.Module):
    """The network + schedules. ``loss(batch)`` for training, ``sample(batch, generator)`` for inference.

    Batch keys (leading B): ``robot_hist (B,2,N_r,3)``, ``scene_hist (B,2,S,3)``, ``goal (B,G,3)``,
    ``joints_hist (B,2,dof)``, ``grasp_hist (B,2)`` (0/1); for ``loss`` also ``action_joints (B,H,dof)``
    and ``action_grasp (B,H)`` (0/1). Metres / radians.
    Buffers ``joint_lo`` / ``joint_hi`` (dof,) hold the joint normalisation range, ``delta_lo`` / ``delta_hi``
    (dof,) the range of target - q_t offsets (``action_frame="relative"``); set by :meth:`set_normalizer`.
    """

    def __init__(self, cfg: DiffusionConfig):
        super().__init__()
        self.cfg = cfg
        E = cfg.encoder_dim
        if cfg.method == "gc-dp3":
            cin = 4 if cfg.robot_points_in_cloud else 3
            self.scene_encoder = DP3Encoder(cin, cfg.encoder_hidden, E)
            self.goal_encoder = None if cfg.share_goal_encoder else DP3Encoder(cin, cfg.encoder_hidden, E)
        else:
            self.point_encoder = PointBERTEncoder(cfg.pb_num_groups, cfg.pb_group_size, cfg.pb_dim, cfg.pb_depth, cfg.pb_heads,
                                                  mlp=cfg.pb_mlp)
            self.scene_proj = nn.Sequential(nn.Linear(self.point_encoder.out_dim, E), nn.LayerNorm(E))
            self.goal_proj = nn.Sequential(nn.Linear(self.point_encoder.out_dim, E), nn.LayerNorm(E))
        self.state_mlp = nn.Sequential(nn.Linear(cfg.dof + 1, cfg.state_dim), nn.ReLU(), nn.Linear(cfg.state_dim, cfg.state_dim))
        cond_dim = 2 * E + 2 * cfg.state_dim + E
        self.unet = ConditionalUnet1D(cfg.dof + 1, cond_dim, cfg.step_embed_dim, cfg.down_dims, cfg.kernel_size, cfg.n_groups)
        self.register_buffer("joint_lo", torch.full((cfg.dof,), -3.0))
        self.register_buffer("joint_hi", torch.full((cfg.dof,), 3.0))
        self.register_buffer("delta_lo", torch.full((cfg.dof,), -0.5))
        self.register_buffer("delta_hi", torch.full((cfg.dof,), 0.5))
        self.register_buffer("center", torch.tensor(cfg.center, dtype=torch.float32))
        self.train_scheduler, self.infer_scheduler = make_schedulers(cfg)

    # ------------------------------------------------------------------ normalisation
    def set_normalizer(self, lo: torch.Tensor, hi: torch.Tensor, delta_lo: torch.Tensor | None = None,
                       delta_hi: torch.Tensor | None = None, margin: float = 0.1, min_range: float = 0.05,
                       min_delta_range: float = 0.01) -> None:
        """Per-joint ranges from data (min / max of joints, and of target - q_t offsets), widened by ``margin``
        of the range each side and to at least ``min_range`` / ``min_delta_range`` (radians / metres):
        normalised value -1 at lo, +1 at hi."""
        def fit(a, b, dst_lo, dst_hi, floor):
            a, b = torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b, dtype=torch.float32)
            if a.shape != (self.cfg.dof,) or b.shape != (self.cfg.dof,):
                raise ValueError(f"normaliser ranges must be ({self.cfg.dof},), got {tuple(a.shape)}, {tuple(b.shape)}")
            mid, half = (a + b) / 2, (b - a) / 2
            half = torch.maximum(half * (1 + margin), torch.full_like(half, floor / 2))
            dst_lo.copy_(mid - half)
            dst_hi.copy_(mid + half)

        fit(lo, hi, self.joint_lo, self.joint_hi, min_range)
        if delta_lo is not None and delta_hi is not None:
            fit(delta_lo, delta_hi, self.delta_lo, self.delta_hi, min_delta_range)

    def norm_joints(self, q: torch.Tensor) -> torch.Tensor:
        return 2 * (q - self.joint_lo) / (self.joint_hi - self.joint_lo) - 1

    def unnorm_joints(self, x: torch.Tensor) -> torch.Tensor:
        return (x + 1) / 2 * (self.joint_hi - self.joint_lo) + self.joint_lo

    def _pts(self, p: torch.Tensor) -> torch.Tensor:
        return (p.float() - self.center) / self.cfg.coord_scale

    # ------------------------------------------------------------------ conditioning
    def _cloud_features(self, pts: torch.Tensor, robot: torch.Tensor | None, goal: bool) -> torch.Tensor:
        """pts (M, S, 3) normalised (+ robot (M, N_r, 3)) -> (M, E)."""
        cfg = self.cfg
        if cfg.method == "gc-dp3":
            if cfg.robot_points_in_cloud:
                x = torch.cat([pts, torch.zeros_like(pts[..., :1])], -1)
                if robot is not None:
                    x = torch.cat([x, torch.cat([robot, torch.ones_like(robot[..., :1])], -1)], 1)
            else:
                x = pts
            enc = self.goal_encoder if (goal and self.goal_encoder is not None) else self.scene_encoder
            return enc(x)
        f = self.point_encoder(pts)
        return (self.goal_proj if goal else self.scene_proj)(f)

    def encode(self, batch: dict) -> torch.Tensor:
        """The conditioning vector (B, 2 E + 2 state_dim + E)."""
        sh = self._pts(batch["scene_hist"])
        B = sh.shape[0]
        rh = None
        if self.cfg.robot_points_in_cloud:
            rh = self._pts(batch["robot_hist"])
            n, k = rh.shape[2], self.cfg.robot_cloud_points
            if k is not None and n > k:
                rh = rh[:, :, :: -(-n // k)]
        scene = self._cloud_features(sh.reshape(B * 2, *sh.shape[2:]),
                                     None if rh is None else rh.reshape(B * 2, *rh.shape[2:]), goal=False).reshape(B, -1)
        goal = self._cloud_features(self._pts(batch["goal"]), None, goal=True)
        q = self.norm_joints(batch["joints_hist"].float())
        g = batch["grasp_hist"].float()[..., None] * 2 - 1
        state = self.state_mlp(torch.cat([q, g], -1)).reshape(B, -1)
        return torch.cat([scene, state, goal], -1)

    # ------------------------------------------------------------------ training / inference
    def actions_to_model(self, action_joints: torch.Tensor, action_grasp: torch.Tensor, q_now: torch.Tensor) -> torch.Tensor:
        """(B, H, dof) targets, (B, H) 0/1 grasp, (B, dof) current joints -> (B, H, dof + 1) normalised."""
        q = action_joints.float()
        if self.cfg.action_frame == "relative":
            j = 2 * (q - q_now.float()[:, None] - self.delta_lo) / (self.delta_hi - self.delta_lo) - 1
        else:
            j = self.norm_joints(q)
        return torch.cat([j, action_grasp.float()[..., None] * 2 - 1], -1)

    def model_to_actions(self, x: torch.Tensor, q_now: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H, dof + 1) normalised, (B, dof) current joints -> joint targets (B, H, dof), grasp (B, H) bool."""
        if self.cfg.action_frame == "relative":
            q = (x[..., :-1] + 1) / 2 * (self.delta_hi - self.delta_lo) + self.delta_lo + q_now.float()[:, None]
        else:
            q = self.unnorm_joints(x[..., :-1])
        return q, x[..., -1] > 0

    def loss(self, batch: dict, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        """Denoising MSE (prediction target per ``prediction_type``); parts: ``loss``, ``loss_joints``,
        ``loss_grasp``. ``generator`` (CPU) draws the noise and timesteps (reproducible steps)."""
        x0 = self.actions_to_model(batch["action_joints"], batch["action_grasp"], batch["joints_hist"][:, -1])
        if x0.shape[1] != self.cfg.horizon:
            raise ValueError(f"action sequences have {x0.shape[1]} steps, the model's horizon is {self.cfg.horizon}")
        dev = x0.device
        B = x0.shape[0]
        noise = torch.randn(x0.shape, generator=generator).to(dev)
        t = torch.randint(0, self.cfg.num_train_timesteps, (B,), generator=generator).to(dev)
        noisy = self.train_scheduler.add_noise(x0, noise, t)
        pred = self.unet(noisy, t, self.encode(batch))
        target = x0 if self.cfg.prediction_type == "sample" else noise
        err = (pred - target) ** 2
        loss = err.mean()
        return loss, {"loss_joints": float(err[..., :-1].mean().detach()), "loss_grasp": float(err[..., -1].mean().detach())}

    @torch.no_grad()
    def sample(self, batch: dict, generator: torch.Generator | None = None, num_inference_steps: int | None = None) -> torch.Tensor:
        """DDIM sampling (eta = 0): the initial noise comes from ``generator`` (CPU), so the result is a
        deterministic function of (weights, observation, seed). Returns (B, H, dof + 1) normalised actions."""
        was = self.training
        self.eval()
        try:
            cond = self.encode(batch)
            B = cond.shape[0]
            dev = cond.device
            x = torch.randn((B, self.cfg.horizon, self.cfg.dof + 1), generator=generator).to(dev)
            sch = self.infer_scheduler
            sch.set_timesteps(int(num_inference_steps or self.cfg.num_inference_steps))
            for t in sch.timesteps:
                out = self.unet(x, t.to(dev), cond)
                x = sch.step(out, t, x, eta=0.0).prev_sample
            return x
        finally:
            self.train(was)

    def predict_actions(self, batch: dict, generator: torch.Generator | None = None,
                        num_inference_steps: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint targets (B, H, dof) and grasp (B, H) bool from :meth:`sample`."""
        return self.model_to_actions(self.sample(batch, generator, num_inference_steps), batch["joints_hist"][:, -1])
