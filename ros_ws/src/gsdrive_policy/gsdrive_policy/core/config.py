"""Frozen, validated configuration of the GSDrive policy network.

Nine named configs share one code path (`get_config(name)`):

- `small`: ~4M parameters, six 112x64 images, a 64x64 BEV of +-32 m; fits CPU training.
- `paper`: ResNet-18 width (64-128-256-512, 2-2-2-2 blocks), the paper's 200x112 policy
  input, the BEV of NOTES.md (128x128 cells, 16 channels, +-50 m).
- `image_free`: no backbone and no BEV (detections + route + ego state only); every other
  part (agent encoder, fusion, flow head, logits, heads) is that of `small`.
- `small_map`, `image_free_map`: `small` and `image_free` that also see what they are
  scored on besides agents: the static map obstacles among the detections (48 kept, as a
  street holds up to ~30 within 60 m) and the road edges beside the route
  (`FusionConfig.use_static_detections`, `use_road_edges`). For new trainings on episodes
  that carry both (the sim's in-process inputs; MCAPs once the edge topics are recorded).
- `tiny`, `tiny_state` and their `_map` twins `tiny_map`, `tiny_state_map`: the paper's
  structure at a size a 2-core CPU can train with RL (issue 23): the BEV from the cameras
  (`tiny`) or none (`tiny_state`, state only), the cross-attention fusion, the OT
  flow-matching multi-mode head with CFG, the anchor logits + residual; narrower (d = 64),
  one layer where `small` has two, 8 modes instead of 16, and the fixed-step Euler solver,
  whose first step from the cluster centres is the same for every guidance scale, so the
  probe's K candidates share it (`GSDrivePolicy.sample_candidates`). The map twins are
  where RL starts from a DAgger policy. FLOPs per env-step beside `small`'s:
  reports/rl/tiny.md (measured, so not written here).

Every reported number names the config (`PolicyConfig.name`) that produced it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, TRAJECTORY_SPEC, AnchorGrid, TrajectorySpec


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f'{name} must be positive and finite, got {value}')


def _in_unit(name: str, value: float, closed_right: bool = True) -> None:
    ok = 0.0 <= value <= 1.0 if closed_right else 0.0 <= value < 1.0
    if not (math.isfinite(value) and ok):
        raise ValueError(f'{name} must lie in [0, 1{"]" if closed_right else ")"}, got {value}')


@dataclass(frozen=True)
class BackboneConfig:
    """ResNet-style image encoder (BasicBlocks, written in this project).

    Attributes:
        stem_channels: Channels of the 7x7/2 stem convolution (followed by a 3x3/2 max-pool).
        widths: Channels of each residual stage (stride 4, 8, 16, 32).
        blocks: BasicBlocks per stage.
        neck_channels: Channels of the neck that fuses stage 4 (upsampled) with stage 3, i.e.
            the stride-16 feature map handed to the lift-splat head.
    """

    stem_channels: int = 64
    widths: tuple[int, ...] = (64, 128, 256, 512)
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    neck_channels: int = 256

    def __post_init__(self) -> None:
        if len(self.widths) != 4 or len(self.blocks) != 4:
            raise ValueError(
                f'backbone needs 4 stages, got widths {self.widths} and blocks {self.blocks}'
            )
        for v in (self.stem_channels, self.neck_channels, *self.widths, *self.blocks):
            if int(v) != v or v < 1:
                raise ValueError(f'backbone sizes must be positive integers: {self}')

    @property
    def stride(self) -> int:
        """Stride of the feature map the neck returns [px]."""
        return 16


@dataclass(frozen=True)
class LSSConfig:
    """Lift-splat-shoot: per-pixel depth distribution x features, splatted to a BEV grid.

    The BEV grid is centred on the ego origin (rear axle). Row index = ego x (forward),
    column index = ego y (left); cell (i, j) covers x in [-R + i c, -R + (i + 1) c), with
    c = 2 R / cells.

    Attributes:
        bev_cells: Cells per side of the square BEV grid.
        bev_range_m: Half extent R of the grid [m].
        bev_channels: Feature channels splatted into each BEV cell.
        depth_min_m, depth_max_m: Range of the depth bins [m] (optical z, uniform bins).
        depth_bins: Number of depth bins D.
        z_min_m, z_max_m: Frustum points outside this ego-z band are dropped [m].
        bev_token_cells: Side of the token grid after the BEV encoder (bev_cells divided by a
            power of two); these bev_token_cells**2 tokens enter the fusion.
    """

    bev_cells: int = 128
    bev_range_m: float = 50.0
    bev_channels: int = 16
    depth_min_m: float = 2.0
    depth_max_m: float = 50.0
    depth_bins: int = 48
    z_min_m: float = -3.0
    z_max_m: float = 6.0
    bev_token_cells: int = 16

    def __post_init__(self) -> None:
        for name in ('bev_range_m', 'depth_min_m'):
            _positive(name, getattr(self, name))
        if not self.depth_max_m > self.depth_min_m:
            raise ValueError(
                f'depth_max_m {self.depth_max_m} must exceed depth_min_m {self.depth_min_m}'
            )
        if not self.z_max_m > self.z_min_m:
            raise ValueError(f'z_max_m {self.z_max_m} must exceed z_min_m {self.z_min_m}')
        for name in ('bev_cells', 'bev_channels', 'depth_bins', 'bev_token_cells'):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)}')
        ratio = self.bev_cells // self.bev_token_cells
        if ratio * self.bev_token_cells != self.bev_cells or ratio & (ratio - 1):
            raise ValueError(
                f'bev_cells {self.bev_cells} must be bev_token_cells '
                f'{self.bev_token_cells} times a power of two'
            )

    @property
    def cell_m(self) -> float:
        """Side of one BEV cell [m]."""
        return 2.0 * self.bev_range_m / self.bev_cells


@dataclass(frozen=True)
class FusionConfig:
    """Agent / route / ego encoders and the cross-attention fusion into queries.

    Attributes:
        d_model: Token width of the fusion (and of every head that reads it).
        num_heads: Attention heads (divides d_model).
        num_layers: Decoder layers (query self-attention, cross-attention, FFN).
        num_queries: Learned fused queries Q.
        ffn_mult: FFN hidden width / d_model.
        max_agents: Detections kept per observation (nearest first) when converting.
        route_points: Route points P fed to the network (ego frame, fixed arc spacing).
        route_spacing_m: Arc spacing of those route points [m].
        agent_range_m: Scale that normalises agent positions [m].
        use_static_detections: See the static map obstacles among the detections (the
            sim's parked cars, cones and barriers: track ids from the contract's
            STATIC_TRACK_ID_BASE up, velocity 0, their category in the row's one-hot).
            False drops them, as every policy trained before the sim published them saw
            its inputs (a checkpoint without the key loads as False).
        use_road_edges: Feed the drivable area's edges beside each route point (the
            route's `left_edge_xy` / `right_edge_xy`) into the route tokens. False: the
            route tokens see the route points only, the network of checkpoints without
            the key.
    """

    d_model: int = 256
    num_heads: int = 8
    num_layers: int = 3
    num_queries: int = 16
    ffn_mult: int = 4
    max_agents: int = 32
    route_points: int = 16
    route_spacing_m: float = 4.0
    agent_range_m: float = 50.0
    use_static_detections: bool = False
    use_road_edges: bool = False

    def __post_init__(self) -> None:
        for name in (
            'd_model',
            'num_heads',
            'num_layers',
            'num_queries',
            'ffn_mult',
            'max_agents',
            'route_points',
        ):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)}')
        if self.d_model % self.num_heads:
            raise ValueError(f'num_heads {self.num_heads} must divide d_model {self.d_model}')
        _positive('route_spacing_m', self.route_spacing_m)
        _positive('agent_range_m', self.agent_range_m)


@dataclass(frozen=True)
class FlowConfig:
    """OT-guided flow-matching trajectory head with classifier-free guidance.

    Attributes:
        num_modes: Trajectory modes M = number of k-means clusters (the sources p0).
        d_model: Width of the velocity network V_theta.
        num_layers: Velocity-network layers (mode self-attention, cross-attention to the fused
            queries, FFN).
        ode_steps: Fixed ODE steps at inference (known latency). Equal to train_ode_steps
            by default: L_MSE trains the roll-out with exactly those steps, and the first IL
            run (reports/il_small) scored far better with them (label-mode ADE 0.46 m at 2
            steps vs 1.28 m at 4, CFG 1.0).
        train_ode_steps: ODE steps of the differentiable roll-out whose output T enters
            L_MSE and the action CE in training.
        solver: 'euler' or 'midpoint'.
        cfg_scale: Default guidance scale at inference. NOTES gives 2.0 at inference and 1.0
            in rollouts; we default to 1.0 because 2.0 degraded the first IL run on held-out
            scenes (top-mode ADE 0.56 m -> 1.38 m, reports/il_small). Pass 2.0 to compare.
        cond_dropout: Probability of replacing the condition by the learned null condition in
            training (CFG).
        sinkhorn_eps: Entropic regulariser epsilon_1 [m^2] (cost = mean squared point
            distance [m^2]).
        sinkhorn_rho: KL relaxation of the source (mode) marginal [m^2]; None = balanced
            Sinkhorn (then the weights w_i are constant, see flow.py).
        sinkhorn_iters: Fixed Sinkhorn iterations.
        traj_scale_m: Trajectories are divided by this inside V_theta [m].
    """

    num_modes: int = 16
    d_model: int = 256
    num_layers: int = 2
    ode_steps: int = 2
    train_ode_steps: int = 2
    solver: str = 'midpoint'
    cfg_scale: float = 1.0
    cond_dropout: float = 0.1
    sinkhorn_eps: float = 0.5
    sinkhorn_rho: float | None = 1.5
    sinkhorn_iters: int = 20
    traj_scale_m: float = 10.0

    def __post_init__(self) -> None:
        for name in (
            'num_modes',
            'd_model',
            'num_layers',
            'ode_steps',
            'train_ode_steps',
            'sinkhorn_iters',
        ):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)}')
        if self.solver not in ('euler', 'midpoint'):
            raise ValueError(f"solver must be 'euler' or 'midpoint', got {self.solver!r}")
        if not math.isfinite(self.cfg_scale):
            raise ValueError(f'cfg_scale must be finite, got {self.cfg_scale}')
        _in_unit('cond_dropout', self.cond_dropout, closed_right=False)
        _positive('sinkhorn_eps', self.sinkhorn_eps)
        if self.sinkhorn_rho is not None:
            _positive('sinkhorn_rho', self.sinkhorn_rho)
        _positive('traj_scale_m', self.traj_scale_m)


@dataclass(frozen=True)
class LogitsConfig:
    """Action logits from trajectories, the residual head and their mix.

    Attributes:
        tau_s: Kernel scale of s = exp(-|x - a| / (tau_s * Delta_max)), with Delta_max the
            grid range. 1 / 16 (the first release's value, kept): a kernel length of
            0.75 m on x and 0.375 m on y for the default 121 x 61 grid (7.5 and 3.75 anchor
            spacings), so the CE target credits the anchors around the expert's waypoint
            in proportion to their distance and each residual logit is trained by every
            waypoint within a metre or two of it (a spike on the nearest anchor alone
            would train each of 121 logits only on the rare samples nearest to it).
            None: half an anchor spacing on each axis, 1 / (2 (N - 1)) (the sharpest
            nearest-vs-runner-up margin; equal to 1 / 16 for the paper's 9 anchors).
        temperature: Softmax temperature of the per-mode similarity (the paper: 0.5).
        alpha_l: Weight of the trajectory logits in the mix (NOTES: 0.8 in IL).
        action_point: Index of the trajectory point the action anchors refer to (0 = the
            next waypoint, 0.5 s ahead).
        action_head: 'residual' (trajectory logits + MLP residual, the method) or 'direct'
            (the ablation: one MLP action head, no trajectory logits).
        hidden: Hidden width of the residual / direct MLP.
    """

    tau_s: float | None = 1.0 / 16.0
    temperature: float = 0.5
    alpha_l: float = 0.8
    action_point: int = 0
    action_head: str = 'residual'
    hidden: int = 256

    def __post_init__(self) -> None:
        if self.tau_s is not None:
            _positive('tau_s', self.tau_s)
        _positive('temperature', self.temperature)
        _in_unit('alpha_l', self.alpha_l)
        if self.action_head not in ('residual', 'direct'):
            raise ValueError(
                f"action_head must be 'residual' or 'direct', got {self.action_head!r}"
            )
        if self.hidden < 1 or self.action_point < 0:
            raise ValueError(f'bad hidden {self.hidden} or action_point {self.action_point}')


@dataclass(frozen=True)
class PolicyConfig:
    """The whole policy network.

    Attributes:
        name: Config name, carried into every reported number.
        use_images: False = the image-free variant (no backbone, no BEV).
        image_width, image_height: Policy input size [px] (images are resized to it).
        num_cameras: Cameras C (the nuScenes rig: 6).
        backbone, lss, fusion, flow, logits: Sub-configs.
        grid: The anchor grid of the action space.
        spec: The trajectory spec (6 points, 0.5 s).
    """

    name: str = 'paper'
    use_images: bool = True
    image_width: int = 200
    image_height: int = 112
    num_cameras: int = 6
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    lss: LSSConfig = field(default_factory=LSSConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    logits: LogitsConfig = field(default_factory=LogitsConfig)
    grid: AnchorGrid = DEFAULT_ANCHOR_GRID
    spec: TrajectorySpec = TRAJECTORY_SPEC

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError('a policy config needs a name')
        if self.image_width < 16 or self.image_height < 16:
            raise ValueError(f'image size {self.image_width}x{self.image_height} is below 16x16')
        if self.num_cameras < 1:
            raise ValueError(f'num_cameras must be >= 1, got {self.num_cameras}')
        if self.logits.action_point >= self.spec.num_points:
            raise ValueError(
                f'action_point {self.logits.action_point} outside the '
                f'{self.spec.num_points}-point trajectory'
            )

    @property
    def feature_size(self) -> tuple[int, int]:
        """(height, width) of the stride-16 image feature map [cells]."""
        s = self.backbone.stride
        return -(-self.image_height // s), -(-self.image_width // s)


def small_config() -> PolicyConfig:
    """~4M parameters, 112x64 images, 64x64 BEV of +-32 m: fits CPU training."""
    return PolicyConfig(
        name='small',
        image_width=112,
        image_height=64,
        backbone=BackboneConfig(
            stem_channels=32, widths=(32, 64, 128, 256), blocks=(2, 2, 2, 1), neck_channels=128
        ),
        lss=LSSConfig(
            bev_cells=64,
            bev_range_m=32.0,
            bev_channels=16,
            depth_min_m=2.0,
            depth_max_m=34.0,
            depth_bins=32,
            bev_token_cells=8,
        ),
        fusion=FusionConfig(d_model=128, num_heads=4, num_layers=2, num_queries=8),
        flow=FlowConfig(d_model=128, num_layers=2),
        logits=LogitsConfig(hidden=128),
    )


def paper_config() -> PolicyConfig:
    """ResNet-18 width, 200x112 images, the BEV of NOTES.md (128x128, 16 ch, +-50 m)."""
    return PolicyConfig(name='paper')


def image_free_config() -> PolicyConfig:
    """The `small` config without images: detections + route + ego state only."""
    return replace(small_config(), name='image_free', use_images=False)


def _with_map(cfg: PolicyConfig) -> PolicyConfig:
    return replace(
        cfg,
        name=f'{cfg.name}_map',
        fusion=replace(cfg.fusion, use_static_detections=True, use_road_edges=True, max_agents=48),
    )


def small_map_config() -> PolicyConfig:
    """`small` with static obstacles among its detections and road edges on its route."""
    return _with_map(small_config())


def image_free_map_config() -> PolicyConfig:
    """`image_free` with static obstacles among its detections and road edges."""
    return _with_map(image_free_config())


def tiny_config() -> PolicyConfig:
    """The paper's structure, narrow: a 4-stage ResNet of 16-128 channels (one block a
    stage), a 32x32 BEV of +-32 m with 8 channels and 16 depth bins, a one-layer fusion of
    d = 64 into 4 queries, a one-layer flow head over 8 modes with 2 Euler steps, 112x64
    images as `small` (the same renders)."""
    return PolicyConfig(
        name='tiny',
        image_width=112,
        image_height=64,
        backbone=BackboneConfig(
            stem_channels=16, widths=(16, 32, 64, 128), blocks=(1, 1, 1, 1), neck_channels=64
        ),
        lss=LSSConfig(
            bev_cells=32,
            bev_range_m=32.0,
            bev_channels=8,
            depth_min_m=2.0,
            depth_max_m=34.0,
            depth_bins=16,
            bev_token_cells=8,
        ),
        fusion=FusionConfig(d_model=64, num_heads=4, num_layers=1, num_queries=4, ffn_mult=2),
        flow=FlowConfig(num_modes=8, d_model=64, num_layers=1, solver='euler'),
        logits=LogitsConfig(hidden=64),
    )


def tiny_state_config() -> PolicyConfig:
    """`tiny` without images: detections + route + ego state only."""
    return replace(tiny_config(), name='tiny_state', use_images=False)


def tiny_map_config() -> PolicyConfig:
    """`tiny` with static obstacles among its detections and road edges on its route."""
    return _with_map(tiny_config())


def tiny_state_map_config() -> PolicyConfig:
    """`tiny_state` with static obstacles among its detections and road edges."""
    return _with_map(tiny_state_config())


CONFIGS = {
    'small': small_config,
    'paper': paper_config,
    'image_free': image_free_config,
    'small_map': small_map_config,
    'image_free_map': image_free_map_config,
    'tiny': tiny_config,
    'tiny_state': tiny_state_config,
    'tiny_map': tiny_map_config,
    'tiny_state_map': tiny_state_map_config,
}


def get_config(name: str) -> PolicyConfig:
    """The named config (one of `CONFIGS`: 'small', 'paper', 'image_free', 'small_map',
    'image_free_map', 'tiny', 'tiny_state', 'tiny_map', 'tiny_state_map').

    Args:
        name: Config name.

    Returns:
        The frozen PolicyConfig.
    """
    try:
        return CONFIGS[name]()
    except KeyError:
        raise ValueError(
            f'unknown policy config {name!r}; choose from {sorted(CONFIGS)}'
        ) from None
