"""The model's configurations: ``PTv3Config`` (backbone), its ``PRESETS``, ``DefWAMConfig`` (stdlib only).

Kept apart from the torch modules so that a command line (``defwam train --help``) can build its flags from
them without importing torch; ``defwam.model.ptv3`` / ``defwam.model.defwam`` re-export them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from defwam.config import Config

#: Serialization orders (space-filling curves) of ``defwam.model.serialization``.
ORDERS: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")


def _tuple(v) -> tuple:
    return tuple(v) if isinstance(v, (list, tuple)) else (v,)


@dataclass
class PTv3Config(Config):
    """Backbone hyper-parameters.

    Attributes:
        in_channels: input feature width per point.
        enc_channels: width per encoder stage (stage 0 = full resolution).
        enc_depths: blocks per encoder stage.
        enc_heads: attention heads per encoder stage (channels / heads = head dim).
        patch_size: attention patch size K per stage (decoder stages use their level's K).
        dec_channels: width per decoder stage 0..S-2 (stage s returns to level s); output width = dec_channels[0].
        dec_depths: blocks per decoder stage.
        dec_heads: heads per decoder stage.
        mlp_ratio: MLP hidden width / C.
        drop_path: maximum stochastic-depth rate (linearly increasing over encoder blocks, decreasing in the
            decoder, as the reference).
        qkv_bias: bias in the qkv projection.
        orders: serialization orders cycled through by the blocks of a level.
        shuffle_orders: shuffle the orders at each level during training.
        serialization_depth: bits per axis of the level-0 codes (grid coordinates must be < 2**depth).
        cpe_kernel: kernel size of the xCPE sparse convolution.
    """

    in_channels: int = 3
    enc_channels: tuple = (32, 64, 128, 256)
    enc_depths: tuple = (1, 1, 2, 1)
    enc_heads: tuple = (2, 4, 8, 16)
    patch_size: tuple = (128, 128, 128, 128)
    dec_channels: tuple = (64, 64, 128)
    dec_depths: tuple = (1, 1, 1)
    dec_heads: tuple = (4, 4, 8)
    mlp_ratio: float = 4.0
    drop_path: float = 0.1
    qkv_bias: bool = True
    orders: tuple = ORDERS
    shuffle_orders: bool = True
    serialization_depth: int = 10
    cpe_kernel: int = 3

    def __post_init__(self):
        for name in ("enc_channels", "enc_depths", "enc_heads", "patch_size", "dec_channels", "dec_depths", "dec_heads", "orders"):
            setattr(self, name, _tuple(getattr(self, name)))
        s = len(self.enc_channels)
        if s < 1:
            raise ValueError(f"enc_channels must be non-empty, got {self.enc_channels}")
        if len(self.patch_size) == 1:
            self.patch_size = self.patch_size * s
        for name in ("enc_depths", "enc_heads", "patch_size"):
            if len(getattr(self, name)) != s:
                raise ValueError(f"{name} must have {s} entries (one per encoder stage), got {getattr(self, name)}")
        for name in ("dec_channels", "dec_depths", "dec_heads"):
            if len(getattr(self, name)) != s - 1:
                raise ValueError(f"{name} must have {s - 1} entries (one per decoder stage), got {getattr(self, name)}")
        for c, h, name in list(zip(self.enc_channels, self.enc_heads, ["enc"] * s)) + list(zip(self.dec_channels, self.dec_heads, ["dec"] * (s - 1))):
            if c < 1 or h < 1 or c % h:
                raise ValueError(f"{name}_channels {c} must be a positive multiple of {name}_heads {h}")
        if any(d < 1 for d in self.enc_depths + self.dec_depths):
            raise ValueError(f"depths must be >= 1, got enc {self.enc_depths} dec {self.dec_depths}")
        if any(p < 1 for p in self.patch_size):
            raise ValueError(f"patch_size entries must be >= 1, got {self.patch_size}")
        if self.in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {self.in_channels}")
        if not 0.0 <= self.drop_path < 1.0:
            raise ValueError(f"drop_path must be in [0, 1), got {self.drop_path}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0, got {self.mlp_ratio}")
        if not self.orders or any(o not in ORDERS for o in self.orders):
            raise ValueError(f"orders must be a non-empty subset of {ORDERS}, got {self.orders}")
        if not (s - 1) < self.serialization_depth <= 16:
            raise ValueError(f"serialization_depth must be in [{s}, 16] for {s} stages, got {self.serialization_depth}")
        if self.cpe_kernel % 2 != 1:
            raise ValueError(f"cpe_kernel must be odd, got {self.cpe_kernel}")


PRESETS: dict[str, dict] = {
    # CPU tests: three levels, one block each.
    "tiny": dict(enc_channels=(16, 32, 64), enc_depths=(1, 1, 1), enc_heads=(1, 2, 4), patch_size=(64, 64, 64),
                 dec_channels=(16, 32), dec_depths=(1, 1), dec_heads=(1, 2), drop_path=0.0),
    # CPU inference at rope scale (~1k points).
    "small": dict(enc_channels=(32, 64, 128, 256), enc_depths=(1, 1, 2, 1), enc_heads=(2, 4, 8, 16),
                  patch_size=(128, 128, 128, 128), dec_channels=(64, 64, 128), dec_depths=(1, 1, 1),
                  dec_heads=(4, 4, 8), drop_path=0.1),
    # GPU training: the reference PTv3 widths/depths (head dim 16), patch 256 (PointWorld's).
    "base": dict(enc_channels=(32, 64, 128, 256, 512), enc_depths=(2, 2, 2, 6, 2), enc_heads=(2, 4, 8, 16, 32),
                 patch_size=(256, 256, 256, 256, 256), dec_channels=(64, 64, 128, 256), dec_depths=(2, 2, 2, 2),
                 dec_heads=(4, 4, 8, 16), drop_path=0.3),
}


def preset_config(name: str, **overrides) -> PTv3Config:
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    return PTv3Config(**{**PRESETS[name], **overrides})


@dataclass
class DefWAMConfig(Config):
    """DefWAM model configuration (saved with every checkpoint).

    Attributes:
        preset: backbone size, one of ``tiny`` (tests / CPU), ``small`` (CPU inference), ``base`` (GPU training).
        horizon: H, future steps predicted per point.
        grid_size: voxel edge in metres for serialization, pooling and the xCPE convolution.
        center: workspace centre (x, y, z) in metres subtracted from input coordinates.
        coord_scale: metres per unit of the normalised input coordinates.
        flow_scale: metres per unit of the network's flow output (keeps the loss O(1)).
        huber_delta: Huber threshold in flow units (``huber_delta * flow_scale`` metres).
        robot_only_loss: supervise robot flow only (the paper's DefWAM-grip ablation).
        use_color: add per-point RGB (``robot_color`` / ``scene_color`` / ``goal_color`` batch keys, (B, N, 3) in
            [0, 1], zeros where absent) to the input features.
        velocity_feature: add each robot / scene point's displacement from frame t-1 to t (in flow units) as 3
            more input channels of both its tokens (goal: zeros). Needs point correspondence between the two
            history frames: exact for robot FK points and simulator particles, not for real partial views.
            Not in the paper (which relies on attention across frames); off by default.
        serialization_depth: bits per axis of the serialization codes; one cloud may span at most
            ``grid_size * 2**serialization_depth`` metres along any axis.
        drop_path: override the preset's stochastic-depth rate (None = preset value).
        patch_size: override the preset's attention patch size for every stage (None = preset value).
        shuffle_orders: shuffle serialization orders per level during training.
        head_hidden: hidden width of the flow head (None = 2 x backbone output width).
        backbone_overrides: further ``PTv3Config`` fields overriding the preset (e.g. ``enc_depths``).
        head: ``"regression"`` (the paper's deterministic flow head) or ``"wta"`` (K hypotheses + mode logits,
            winner-takes-all training; see the module docstring).
        num_modes: K, hypotheses of the ``wta`` head (>= 2; ignored by ``regression``).
        wta_epsilon: relaxed WTA: share of the flow loss spread evenly over all K hypotheses (the winner gets
            the rest), in [0, 1).
        mode_loss_weight: weight of the mode-logit cross-entropy (``wta``).
        robot_loss_weight: weight of each robot point against each scene point in the union average of the
            flow loss (1 = the paper's plain union average).
        robot_relative_weight: weight of an extra loss term on the robot flow relative to the robot's mean
            flow (each robot point's flow minus the mean over robot points, predicted vs true): the part of the
            gripper's motion that is not a translation — its turn and, above all, the fingers closing and
            opening (1 cm per finger per step against 10-30 cm approach flows, so the plain union average
            learns it last; grasps come from it). 0 = off (the paper's loss).
        global_context: give the flow head (and the mode head) a per-cloud context vector besides each
            point's own feature: the mean and max of the backbone's output features over each token kind
            (robot, scene t-1, scene t, goal), through an MLP. A point then sees where the goal is relative to
            the gripper even where attention patches do not reach across the cloud (not in the paper).
        coord_fourier: B, octave bands of Fourier features of each point's coordinates added to its input
            features: sin and cos of 2 pi x / lambda_k per axis for lambda_k = ``coord_fourier_max_wavelength``
            / 2^k, k = 0..B-1 (6 B channels). A plain MLP on raw coordinates is smooth in them (spectral bias):
            the gripper's stop height, which must be right to ~5 mm, is a sharp function of its z. 0 = off
            (the paper's raw coordinates).
        coord_fourier_max_wavelength: lambda_0 in metres (the finest band is lambda_0 / 2^(B-1)).
        contact_features: add 6 input channels per token: the offset to the nearest point of its partner kind
            (robot -> valid scene point of the same frame, scene -> robot point of the same frame, goal ->
            valid scene point at t) and, for robot and scene tokens, the offset to the nearest valid goal point
            (goal tokens: zeros). Each offset o is squashed to o / sqrt(s^2 + |o|^2) with s =
            ``contact_scale``: linear (slope 1/s) below s, unit length far away. Contact is a millimetre
            quantity (a grasp holds only if the fingers close within ~5 mm of the right height) that a point
            backbone on a 1 cm grid otherwise has to infer from two absolute coordinates. Permutation
            invariant; not in the paper. Off by default.
        contact_scale: s of ``contact_features``, metres.
        change_features: add 6 input channels per token: the squashed offsets (scale ``change_scale``) from the
            token to (a) the centroid of the current scene points weighted by their squared distance to the
            goal cloud (where the scene differs from the goal: what has to be moved) and (b) the centroid of
            the goal points weighted by their squared distance to the current scene (where it has to go).
            Correspondence-free and permutation invariant. Without it the only path from "which bead differs
            from the goal" to the gripper's tokens, ~20 cm away, is the backbone's local patches and the
            pooled context; at 160 episodes the model did not learn where to go from rest (direction cosine
            0.54 at t = 0 against 0.9 mid-episode, RESULTS.md). Not in the paper. Off by default.
        change_scale: s of ``change_features``, metres.
        history_tokens: 2 = the paper's cloud, a token per robot / scene point at t-1 and at t; 1 = tokens at t
            only, the t-1 frame entering as each point's velocity (needs ``velocity_feature``): 41 % fewer
            tokens at rope-hang scale (96 robot + 80 beads + 80 goal points: 256 instead of 432), so ~1.6x the
            training samples per CPU-second. Not in the paper.
        step_scaled_flow: measure the flow at step h in units of ``flow_scale * h / H`` instead of
            ``flow_scale`` (output and loss), so the first steps' centimetres count as much as the last
            steps' decimetres (the Huber delta then scales with h too).
    """

    preset: str = "small"
    horizon: int = 8
    grid_size: float = 0.01
    center: tuple = (0.5, 0.0, 0.2)
    coord_scale: float = 0.3
    flow_scale: float = 0.05
    huber_delta: float = 1.0
    robot_only_loss: bool = False
    use_color: bool = False
    velocity_feature: bool = False
    serialization_depth: int = 10
    drop_path: float | None = None
    patch_size: int | None = None
    shuffle_orders: bool = True
    head_hidden: int | None = None
    backbone_overrides: dict = field(default_factory=dict)
    head: str = "regression"
    num_modes: int = 6
    wta_epsilon: float = 0.05
    mode_loss_weight: float = 0.1
    robot_loss_weight: float = 1.0
    step_scaled_flow: bool = False
    global_context: bool = False
    robot_relative_weight: float = 0.0
    coord_fourier: int = 0
    coord_fourier_max_wavelength: float = 0.64
    contact_features: bool = False
    contact_scale: float = 0.05
    change_features: bool = False
    change_scale: float = 0.1
    history_tokens: int = 2

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {self.horizon!r}")
        if self.history_tokens not in (1, 2) or isinstance(self.history_tokens, bool):
            raise ValueError(f"history_tokens must be 1 or 2, got {self.history_tokens!r}")
        if self.history_tokens == 1 and not self.velocity_feature:
            raise ValueError("history_tokens=1 drops the t-1 tokens: it needs velocity_feature=True to see the motion")
        if not isinstance(self.coord_fourier, int) or not 0 <= self.coord_fourier <= 16:
            raise ValueError(f"coord_fourier must be an int in [0, 16], got {self.coord_fourier!r}")
        for name in ("grid_size", "coord_scale", "flow_scale", "huber_delta", "coord_fourier_max_wavelength",
                     "contact_scale", "change_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and v == v and v != float("inf")):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        self.center = tuple(float(c) for c in self.center)
        if len(self.center) != 3:
            raise ValueError(f"center must have 3 entries, got {self.center}")
        if not isinstance(self.serialization_depth, int) or not 1 <= self.serialization_depth <= 16:
            raise ValueError(f"serialization_depth must be an int in [1, 16], got {self.serialization_depth!r}")
        if self.drop_path is not None and not 0.0 <= self.drop_path < 1.0:
            raise ValueError(f"drop_path must be in [0, 1) or None, got {self.drop_path}")
        if self.patch_size is not None and self.patch_size < 1:
            raise ValueError(f"patch_size must be >= 1 or None, got {self.patch_size}")
        if self.head_hidden is not None and self.head_hidden < 1:
            raise ValueError(f"head_hidden must be >= 1 or None, got {self.head_hidden}")
        if self.head not in ("regression", "wta"):
            raise ValueError(f"head must be 'regression' or 'wta', got {self.head!r}")
        if not isinstance(self.num_modes, int) or self.num_modes < 1 or (self.head == "wta" and self.num_modes < 2):
            raise ValueError(f"num_modes must be an int >= 2 for head 'wta', got {self.num_modes!r}")
        if not 0.0 <= float(self.wta_epsilon) < 1.0:
            raise ValueError(f"wta_epsilon must be in [0, 1), got {self.wta_epsilon!r}")
        for name in ("mode_loss_weight", "robot_loss_weight", "robot_relative_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and v == v and v != float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        self.backbone_overrides = dict(self.backbone_overrides or {})
        self.backbone()  # validates the resulting backbone config

    def backbone(self) -> PTv3Config:
        """The PTv3 configuration this model uses."""
        over = dict(in_channels=3 + 3 * int(self.use_color) + 3 * int(self.velocity_feature) + 6 * self.coord_fourier
                    + 6 * int(self.contact_features) + 6 * int(self.change_features),
                    serialization_depth=self.serialization_depth,
                    shuffle_orders=self.shuffle_orders)
        if self.drop_path is not None:
            over["drop_path"] = self.drop_path
        if self.patch_size is not None:
            over["patch_size"] = (self.patch_size,) * len(PRESETS[self.preset]["enc_channels"])
        over.update(self.backbone_overrides)
        return preset_config(self.preset, **over)

    @property
    def modes(self) -> int:
        """Hypotheses the head predicts (1 for ``regression``)."""
        return self.num_modes if self.head == "wta" else 1
