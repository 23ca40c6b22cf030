"""GSDrivePolicy: images + K + E + detections + ego + route -> trajectories, modes, actions.

Pipeline (the paper's Fig. 2): ResNet backbone -> lift-splat-shoot BEV tokens; detections
-> agent tokens; ego state and route -> tokens; cross-attention fusion into Q queries.
The fused queries condition the flow-matching head (M modes integrated from the k-means
centres with CFG), the mode classifier, the residual (or direct) action MLP and the value
head. Action logits: Logits = alpha_L * trajectory logits + (1 - alpha_L) * residual.

Randomness is explicit: `act` samples actions only when given a torch.Generator (greedy
argmax otherwise); `forward_train` draws t and the CFG condition dropout from the
generator it is given; the global RNG is never used. The device is that of the module and
of the observation (`model.to(device)`, `obs.to(device)`).
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from torch import Tensor, nn

from gsdrive_msgs_py.core.anchors_torch import anchor_waypoints
from gsdrive_policy.core.agents import AgentEncoder
from gsdrive_policy.core.backbone import ResNetBackbone
from gsdrive_policy.core.clusters import assign_modes, default_centers
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.flow import (
    VelocityNet,
    drop_condition,
    integrate,
    ot_coupling,
    ot_path_sample,
    uniform_times,
)
from gsdrive_policy.core.fusion import EgoRouteEncoder, QueryFusion
from gsdrive_policy.core.heads import ModeHead, ValueHead, log_mode_weights, pool_queries
from gsdrive_policy.core.logits import ActionMLP, AnchorLogits, AxisLogits, mix_logits
from gsdrive_policy.core.lss import LiftSplatShoot
from gsdrive_policy.core.observation import Observation


class PolicyOutput(NamedTuple):
    """Inference output.

    Attributes:
        trajectories: [B, M, T, 2] mode trajectories (ego frame) [m].
        mode_probs: [B, M] normalised mode weights w_m (sum to 1).
        mode_logits: [B, M] sigmoid logits of the mode classifier.
        logits_x: [B, Nx] final longitudinal anchor logits.
        logits_y: [B, Ny] final lateral anchor logits.
        traj_logits_x: [B, Nx] trajectory-constructed logits (zeros for the direct head).
        traj_logits_y: [B, Ny] likewise.
        value: [B] state value.
        action_x: [B] long anchor index (argmax, or sampled with a generator).
        action_y: [B] long anchor index.
        waypoint: [B, 2] the waypoint those anchors name (ego frame) [m].
    """

    trajectories: Tensor
    mode_probs: Tensor
    mode_logits: Tensor
    logits_x: Tensor
    logits_y: Tensor
    traj_logits_x: Tensor
    traj_logits_y: Tensor
    value: Tensor
    action_x: Tensor
    action_y: Tensor
    waypoint: Tensor


class TrainOutput(NamedTuple):
    """Everything `losses.il_loss` needs.

    Attributes:
        velocity_pred: [B, M, T, 2] V_theta at the OT interpolants (condition dropped for
            some samples).
        velocity_target: [B, M, T, 2] OT velocity targets nu^(i).
        ot_weights: [B, M] normalised marginal weights w_i.
        t: [B, M] interpolation times.
        trajectories: [B, M, T, 2] the differentiable conditional roll-out T.
        ground_truth: [B, T, 2] expert trajectory \\hat{T}.
        mode_logits: [B, M] mode classifier logits.
        mode_labels: [B] long target mode.
        logits_x, logits_y: [B, Nx], [B, Ny] final action logits.
        target_logits_x, target_logits_y: [B, Nx], [B, Ny] \\hat{Logits} from \\hat{T}.
        value: [B] value head.
        cond_dropped: [B] bool, samples whose condition was replaced by the null one.
    """

    velocity_pred: Tensor
    velocity_target: Tensor
    ot_weights: Tensor
    t: Tensor
    trajectories: Tensor
    ground_truth: Tensor
    mode_logits: Tensor
    mode_labels: Tensor
    logits_x: Tensor
    logits_y: Tensor
    target_logits_x: Tensor
    target_logits_y: Tensor
    value: Tensor
    cond_dropped: Tensor


# How `sample_candidates` reduces each run's M modes to one candidate.
CandidateModeRule = Literal['top', 'sample', 'spread']


class Candidates(NamedTuple):
    """K sampled candidate futures per observation, for probing.

    Attributes:
        trajectories: [B, K, T, 2] candidate trajectories [m].
        modes: [B, K] long mode each candidate was taken from.
        cfg_scales: [B, K] guidance scale each candidate was integrated with.
        action_x: [B, K] long anchor index of each candidate's action point.
        action_y: [B, K] long anchor index.
    """

    trajectories: Tensor
    modes: Tensor
    cfg_scales: Tensor
    action_x: Tensor
    action_y: Tensor


class _Heads(NamedTuple):
    mode_logits: Tensor
    log_w: Tensor
    logits: AxisLogits
    traj_logits: AxisLogits
    value: Tensor


class GSDrivePolicy(nn.Module):
    """The GSDrive policy network (configs: small, paper, image_free)."""

    def __init__(self, cfg: PolicyConfig, centers: Tensor | None = None, seed: int = 0) -> None:
        """Build the network.

        Args:
            cfg: Policy config.
            centers: [M, T, 2] k-means centres of expert trajectories (M = num_modes), or
                None for `clusters.default_centers` (replace later with `set_clusters`).
            seed: Seed of the parameter initialisation (drawn inside a forked RNG, so the
                caller's global RNG state is left as it was).
        """
        super().__init__()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self._build(cfg)
        self.register_buffer('centers', torch.zeros(cfg.flow.num_modes, cfg.spec.num_points, 2))
        self.set_clusters(
            default_centers(cfg.flow.num_modes, cfg.spec) if centers is None else centers
        )

    def _build(self, cfg: PolicyConfig) -> None:
        self.cfg = cfg
        f, d = cfg.fusion, cfg.fusion.d_model
        if cfg.flow.d_model != d:
            raise ValueError(f'flow d_model {cfg.flow.d_model} must equal fusion d_model {d}')
        self.backbone = ResNetBackbone(cfg.backbone) if cfg.use_images else None
        self.lss = (
            LiftSplatShoot(cfg.lss, cfg.backbone.neck_channels, d) if cfg.use_images else None
        )
        self.agents = AgentEncoder(d, f.agent_range_m)
        self.ego_route = EgoRouteEncoder(f)
        self.fusion = QueryFusion(f)
        m, t = cfg.flow.num_modes, cfg.spec.num_points
        self.flow = VelocityNet(
            m, t, d, cfg.flow.num_layers, f.num_heads, f.num_queries, cfg.flow.traj_scale_m
        )
        self.mode_head = ModeHead(d, m)
        self.value_head = ValueHead(d)
        self.action_mlp = ActionMLP(d, cfg.logits.hidden, cfg.grid.num_x, cfg.grid.num_y)
        self.anchor_logits = AnchorLogits(cfg.grid, cfg.logits)

    def set_clusters(self, centers: Tensor) -> None:
        """Replace the k-means centres (the flow's sources).

        Args:
            centers: [M, T, 2] centres [m].
        """
        if centers.shape != self.centers.shape:
            raise ValueError(
                f'centres must be {list(self.centers.shape)}, got {list(centers.shape)}'
            )
        if not torch.isfinite(centers).all():
            raise ValueError('centres contain NaN/inf')
        with torch.no_grad():
            self.centers.copy_(centers.to(self.centers))

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def image_features(self, obs: Observation) -> Tensor | None:
        """The backbone's camera features, or None for an image-free config.

        Args:
            obs: Observation batch (images required unless the config is image-free).

        Returns:
            [B, C, F, Hf, Wf] stride-16 features of the C cameras, or None.
        """
        if self.backbone is None:
            return None
        if obs.images is None:
            raise ValueError(f'config {self.cfg.name!r} needs images')
        b, c, _, h, w = obs.images.shape
        if (h, w) != (self.cfg.image_height, self.cfg.image_width) or c != self.cfg.num_cameras:
            raise ValueError(
                f'images must be [B, {self.cfg.num_cameras}, 3, '
                f'{self.cfg.image_height}, {self.cfg.image_width}] for '
                f'config {self.cfg.name!r}, got {list(obs.images.shape)}'
            )
        feats = self.backbone(obs.images.flatten(0, 1))  # [B C, F, Hf, Wf]
        return feats.view(b, c, *feats.shape[1:])

    def encode(self, obs: Observation, image_features: Tensor | None = None) -> Tensor:
        """Fused queries from an observation.

        Args:
            obs: Observation batch (images required unless the config is image-free).
            image_features: `image_features(obs)` when the caller already has them (the RL
                trainer keeps a frozen backbone's features from collection to the update).

        Returns:
            [B, Q, d] fused queries.
        """
        bev_tok = None
        if self.backbone is not None:
            feats = self.image_features(obs) if image_features is None else image_features
            h, w = self.cfg.image_height, self.cfg.image_width
            if image_features is not None and tuple(feats.shape[:2]) != (
                obs.batch_size,
                self.cfg.num_cameras,
            ):
                raise ValueError(
                    f'image_features {list(feats.shape)} do not match the '
                    f'batch of {obs.batch_size} observations of '
                    f'{self.cfg.num_cameras} cameras'
                )
            bev_tok = self.lss(feats, obs.K, obs.T_ego_camera, (h, w)).tokens
        agent_tok = self.agents(obs.detections, obs.detection_mask)
        ego_tok, route_tok = self.ego_route(obs.ego, obs.route, obs.road_edges)
        return self.fusion(ego_tok, route_tok, agent_tok, obs.detection_mask, bev_tok)

    def sample_trajectories(
        self, fused: Tensor, cfg_scale: float | Tensor, ode_steps: int
    ) -> Tensor:
        """Integrate the guided velocity field from the cluster centres.

        Args:
            fused: [B, Q, d] fused queries.
            cfg_scale: Guidance scale (float or [B]).
            ode_steps: Fixed ODE steps.

        Returns:
            [B, M, T, 2] trajectories [m].
        """
        x0 = self.centers.unsqueeze(0).expand(fused.shape[0], -1, -1, -1).to(fused.dtype)
        return integrate(
            lambda x, t: self.flow.guided(x, t, fused, cfg_scale),
            x0,
            ode_steps,
            self.cfg.flow.solver,
        )

    def _heads(self, fused: Tensor, trajectories: Tensor) -> _Heads:
        pooled = pool_queries(fused)
        mode_logits = self.mode_head(pooled)
        log_w = log_mode_weights(mode_logits)
        mlp = self.action_mlp(pooled)
        if self.cfg.logits.action_head == 'direct':
            traj = AxisLogits(torch.zeros_like(mlp.x), torch.zeros_like(mlp.y))
            logits = mlp
        else:
            traj = self.anchor_logits(trajectories, log_w)
            logits = mix_logits(traj, mlp, self.cfg.logits.alpha_l)
        return _Heads(mode_logits, log_w, logits, traj, self.value_head(pooled))

    def forward(
        self,
        obs: Observation,
        generator: torch.Generator | None = None,
        cfg_scale: float | None = None,
        ode_steps: int | None = None,
        fused: Tensor | None = None,
    ) -> PolicyOutput:
        """Differentiable inference pass (see `act` for the no-grad API).

        Args:
            obs: Observation batch.
            generator: If given, actions are sampled from the logits with it; else argmax.
            cfg_scale: Guidance scale (default cfg.flow.cfg_scale; NOTES: 1.0 in rollouts).
            ode_steps: ODE steps (default cfg.flow.ode_steps).
            fused: `encode(obs)` when the caller already has it (not recomputed then).

        Returns:
            PolicyOutput.
        """
        scale = self.cfg.flow.cfg_scale if cfg_scale is None else cfg_scale
        steps = self.cfg.flow.ode_steps if ode_steps is None else ode_steps
        if fused is None:
            fused = self.encode(obs)
        traj = self.sample_trajectories(fused, scale, steps)
        h = self._heads(fused, traj)
        if generator is None:
            ax, ay = h.logits.x.argmax(-1), h.logits.y.argmax(-1)
        else:
            ax = _sample(h.logits.x, generator)
            ay = _sample(h.logits.y, generator)
        wp = anchor_waypoints(
            self.anchor_logits.anchors_x,
            self.anchor_logits.anchors_y,
            torch.stack([ax, ay], dim=-1),
        )
        return PolicyOutput(
            traj,
            h.log_w.exp(),
            h.mode_logits,
            h.logits.x,
            h.logits.y,
            h.traj_logits.x,
            h.traj_logits.y,
            h.value,
            ax,
            ay,
            wp,
        )

    @torch.no_grad()
    def act(
        self,
        obs: Observation,
        generator: torch.Generator | None = None,
        cfg_scale: float | None = None,
        ode_steps: int | None = None,
    ) -> PolicyOutput:
        """Inference API: images in, action out (no autograd; call `eval()` first).

        Args:
            obs: Observation batch.
            generator: If given, actions are sampled from the logits with it; else argmax.
            cfg_scale: Guidance scale (default cfg.flow.cfg_scale; 1.0 in rollouts).
            ode_steps: ODE steps (default cfg.flow.ode_steps).

        Returns:
            PolicyOutput.
        """
        return self.forward(obs, generator, cfg_scale, ode_steps)

    @torch.no_grad()
    def sample_candidates(
        self,
        obs: Observation,
        k: int,
        generator: torch.Generator,
        scale_range: tuple[float, float] | None = None,
        ode_steps: int | None = None,
        mode_rule: CandidateModeRule = 'top',
        fused: Tensor | None = None,
        start_noise_m: float = 0.0,
    ) -> Candidates:
        """K candidate futures per observation (the paper's probing samples).

        The head is run K times with guidance scales drawn uniformly from `scale_range`
        (default [0, cfg_scale]: a lower scale explores more), in one batch of B K; each run
        contributes one trajectory, chosen by `mode_rule`:
        - 'top' (the default): the mode with the highest weight w_m, the trajectory the
          policy would commit to (the K candidates then differ by their guidance scale);
        - 'sample': a mode drawn from w_m (with replacement across the K runs);
        - 'spread': run k takes the mode ranked k by w_m (k mod M), so the K candidates
          come from K different modes, the most likely first.
        With `start_noise_m` > 0 each run starts from the cluster centres plus Gaussian
        noise of that standard deviation [m] per point (drawn from `generator`), the flow's
        source distribution widened, so runs of one mode differ too. The observation is
        encoded once. With the Euler solver and no start noise, the first ODE step starts
        from the same centres at t = 0 in all K runs: its conditional and null velocities
        are evaluated once per observation and combined at the K scales
        (`_candidate_trajectories`).

        Args:
            obs: Observation batch.
            k: Candidates per observation.
            generator: Source of the scale (and, for 'sample', the mode; with start noise,
                the noise) draws.
            scale_range: (low, high) guidance scales.
            ode_steps: ODE steps (default cfg.flow.ode_steps).
            mode_rule: 'top', 'sample' or 'spread', see above.
            fused: `encode(obs)` when the caller already has it (the RL trainer shares it
                with the policy's forward on the same observation).
            start_noise_m: Standard deviation of the start-point noise [m] (0: none).

        Returns:
            Candidates with [B, K] leading dims.
        """
        if k < 1:
            raise ValueError(f'k must be >= 1, got {k}')
        if mode_rule not in ('top', 'sample', 'spread'):
            raise ValueError(f"mode_rule must be 'top', 'sample' or 'spread', got {mode_rule!r}")
        if not (math.isfinite(start_noise_m) and start_noise_m >= 0):
            raise ValueError(f'start_noise_m must be finite and >= 0, got {start_noise_m}')
        lo, hi = (0.0, self.cfg.flow.cfg_scale) if scale_range is None else scale_range
        steps = self.cfg.flow.ode_steps if ode_steps is None else ode_steps
        if fused is None:
            fused = self.encode(obs)
        b = fused.shape[0]
        u = uniform_times((b, k), generator, fused.device)
        scales = lo + (hi - lo) * u  # [B, K]
        noise = None
        if start_noise_m > 0:
            noise = start_noise_m * torch.randn(
                (b, k, *self.centers.shape), generator=generator, device=generator.device
            ).to(fused)  # [B, K, M, T, 2]
        traj = self._candidate_trajectories(fused, scales, steps, noise)  # [B, K, M, T, 2]
        w = log_mode_weights(self.mode_head(pool_queries(fused))).exp()  # [B, M]
        m = w.shape[1]
        if mode_rule == 'top':
            modes = w.argmax(-1, keepdim=True).expand(-1, k).contiguous()  # [B, K]
        elif mode_rule == 'spread':
            ranked = w.argsort(dim=-1, descending=True, stable=True)  # [B, M]
            modes = ranked[:, torch.arange(k, device=w.device) % m]  # [B, K]
        else:
            modes = torch.multinomial(
                w.to(generator.device), k, replacement=True, generator=generator
            ).to(fused.device)  # [B, K]
        idx = modes.view(b, k, 1, 1, 1).expand(-1, -1, 1, *traj.shape[-2:])
        cand = traj.gather(2, idx).squeeze(2)  # [B, K, T, 2]
        tgt = self.anchor_logits.targets(cand.flatten(0, 1))
        return Candidates(
            cand, modes, scales, tgt.x.argmax(-1).view(b, k), tgt.y.argmax(-1).view(b, k)
        )

    def _candidate_trajectories(
        self,
        fused: Tensor,  # [B, Q, d]
        scales: Tensor,  # [B, K] guidance scales
        steps: int,
        noise: Tensor | None,  # [B, K, M, T, 2] start noise [m]
    ) -> Tensor:  # [B, K, M, T, 2]
        """Every mode of K guided runs per observation.

        Without start noise and with the Euler solver, run k's first step is
        x0 + h (v_null + s_k (v_cond - v_null)) with v_cond, v_null evaluated once at the
        centres x0, t = 0 (the same in every run); the later steps run on the B K batch.
        Otherwise every step runs on the B K batch (`sample_trajectories`). Both give the
        same trajectories to float rounding.
        """
        b, k = scales.shape
        cond = fused.repeat_interleave(k, 0)  # [B K, Q, d]
        x0 = self.centers.unsqueeze(0).expand(b * k, -1, -1, -1).to(fused.dtype)
        if noise is not None:
            x0 = x0 + noise.flatten(0, 1)
        flat_scales = scales.flatten()
        if noise is not None or self.cfg.flow.solver != 'euler':
            traj = integrate(
                lambda x, t: self.flow.guided(x, t, cond, flat_scales),
                x0,
                steps,
                self.cfg.flow.solver,
            )
            return traj.view(b, k, *traj.shape[1:])
        h = 1.0 / steps
        c0 = self.centers.unsqueeze(0).expand(b, -1, -1, -1).to(fused.dtype)  # [B, M, T, 2]
        null = self.flow.null_cond.unsqueeze(0).expand_as(fused)
        t0 = c0.new_zeros(b, 1)
        v = self.flow(torch.cat([c0, c0]), torch.cat([t0, t0]), torch.cat([fused, null]))
        v_cond, v_null = v.chunk(2)  # [B, M, T, 2] each
        s = scales.to(fused.dtype).view(b, k, 1, 1, 1)
        x = c0.unsqueeze(1) + h * (v_null.unsqueeze(1) + s * (v_cond - v_null).unsqueeze(1))
        x = x.flatten(0, 1)  # [B K, M, T, 2]
        tshape = (b * k, 1)
        for i in range(1, steps):
            t = x.new_full(tshape, i * h)
            x = x + h * self.flow.guided(x, t, cond, flat_scales)
        return x.view(b, k, *x.shape[1:])

    def forward_train(
        self,
        obs: Observation,
        ground_truth: Tensor,
        generator: torch.Generator,
        mode_labels: Tensor | None = None,
    ) -> TrainOutput:
        """One IL forward pass: OT flow-matching targets, roll-out, heads.

        Args:
            obs: Observation batch.
            ground_truth: [B, T, 2] expert future trajectories (ego frame) [m].
            generator: Source of t ~ U[0, 1] and the CFG condition dropout.
            mode_labels: [B] long target modes, or None (nearest centre).

        Returns:
            TrainOutput.
        """
        fc = self.cfg.flow
        b = obs.batch_size
        if ground_truth.shape != (b, *self.centers.shape[1:]):
            raise ValueError(
                f'ground_truth must be [{b}, {self.centers.shape[1]}, 2], '
                f'got {list(ground_truth.shape)}'
            )
        fused = self.encode(obs)
        gt = ground_truth.to(fused.dtype)
        x0 = self.centers.unsqueeze(0).expand(b, -1, -1, -1).to(fused.dtype)
        with torch.no_grad():
            log_plan = ot_coupling(
                x0, gt.unsqueeze(1), fc.sinkhorn_eps, fc.sinkhorn_iters, fc.sinkhorn_rho
            )
        t = uniform_times(tuple(x0.shape[:2]), generator, fused.device).to(fused.dtype)
        ot = ot_path_sample(x0, gt.unsqueeze(1), log_plan, t)
        cond, dropped = drop_condition(fused, self.flow.null_cond, fc.cond_dropout, generator)
        v_pred = self.flow(ot.x_t, t, cond)
        traj = integrate(lambda x, tt: self.flow(x, tt, fused), x0, fc.train_ode_steps, fc.solver)
        h = self._heads(fused, traj)
        if mode_labels is None:
            mode_labels = assign_modes(gt, self.centers)
        tgt = self.anchor_logits.targets(gt)
        return TrainOutput(
            v_pred,
            ot.velocity,
            ot.weights,
            t,
            traj,
            gt,
            h.mode_logits,
            mode_labels,
            h.logits.x,
            h.logits.y,
            tgt.x,
            tgt.y,
            h.value,
            dropped,
        )


def _sample(logits: Tensor, generator: torch.Generator) -> Tensor:
    """One categorical draw per row of [B, N] logits with `generator` -> [B] long."""
    probs = logits.softmax(-1).to(generator.device)
    return torch.multinomial(probs, 1, generator=generator).squeeze(-1).to(logits.device)
