"""Fit Gaussians to logged views: the 3DGS optimisation through the project's rasterizer.

Each `Reconstruction.step` renders the six cameras of one training frame (drawn with the
generator), composites the sky model the sim renders with (`render_rig.sky_image`, so a
sim log's sky needs no Gaussians), and minimises

    (1 - lambda_ssim) * L1 + lambda_ssim * (1 - SSIM) + lambda_depth * L_depth

over the static background: pixels inside projected actor boxes take the logged value in
the prediction, so they cost nothing. Actor tracks passed in with enough pixels
(`min_actor_pixels`) are fitted too: their box-frame Gaussians are placed by each frame's
box pose and rendered with the background, and their boxes' pixels count (the other
actors' stay excluded). SSIM is pytorch-msssim's (11 px Gaussian window).
L_depth is the mean relative error |z / z_lidar - 1| of the rendered surface depth
(depth / alpha) at the pixels a LiDAR / depth point projects into.

Densification follows 3DGS: every `densify_every` steps between `densify_from` and
`densify_until`, Gaussians whose mean image-space positional gradient exceeds
`grad_threshold` are cloned (small) or split in two (larger than `percent_dense` of the
scene extent); Gaussians below `min_opacity` are pruned, and opacities are reset every
`opacity_reset_every` steps. Deviation: the compiled rasterizer returns gradients w.r.t.
the 3D means, not the 2D ones, so the image-space gradient is estimated as
|dL/dmean| * distance to the ego / focal length (the projection's Jacobian scale), and it
is multiplied by the frame's pixel count (C * H * W) so that the threshold does not depend
on the image size (the loss is a per-pixel mean).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
from pytorch_msssim import ssim as ms_ssim

from gsdrive_sim.core.gaussians import GaussianSet, quat_to_rotmat
from gsdrive_sim.core.recon.actors import ActorTrack, place
from gsdrive_sim.core.recon.views import ViewSet
from gsdrive_sim.core.render import RasterConfig, RenderOutput, rasterize

_PARAMS = ('means', 'log_scales', 'quats', 'opacity_logits', 'sh_dc', 'sh_rest')


@dataclass(frozen=True)
class ReconConfig:
    """Optimisation settings (3DGS's defaults where they apply).

    Attributes:
        iterations: Optimisation steps (one frame of all cameras each).
        lambda_ssim: Weight of 1 - SSIM against L1.
        lambda_depth: Weight of the LiDAR depth term (0: none).
        lambda_flat: Weight of the flatness term, the mean smallest scale [m] (0: none).
        lr_means: Learning rate of the means, as a fraction of the scene extent, at step 0.
        lr_means_final: The same at the last step (exponential decay in between).
        lr_log_scales, lr_quats, lr_opacity, lr_sh_dc, lr_sh_rest: Learning rates.
        densify_from, densify_until, densify_every: The densification schedule [steps].
        grad_threshold: Mean image-space gradient (x pixel count, see the module docstring)
            above which a Gaussian is densified.
        percent_dense: Clone below, split above this fraction of the extent.
        min_opacity: Prune below this opacity.
        max_scale_fraction: Prune Gaussians larger than this fraction of the extent, once
            the first opacity reset has passed (3DGS; never when opacity_reset_every is 0).
        opacity_reset_every: Steps between opacity resets (0: never).
        max_gaussians: Densification stops adding beyond this count.
        sh_degree: SH degree fitted (0: view-independent colour).
        min_actor_pixels: An actor track is fitted when its boxes cover at least this many
            training pixels (else it keeps its template).
    """

    iterations: int = 3000
    lambda_ssim: float = 0.2
    lambda_depth: float = 0.05
    lambda_flat: float = 0.0
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 1.25e-4
    densify_from: int = 200
    densify_until: int = 2000
    densify_every: int = 100
    grad_threshold: float = 0.05
    percent_dense: float = 0.005
    min_opacity: float = 0.005
    max_scale_fraction: float = 0.2
    opacity_reset_every: int = 0
    max_gaussians: int = 150_000
    sh_degree: int = 0
    min_actor_pixels: int = 200

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f'ReconConfig.{f.name} must be a finite number >= 0, got {value}')
        if self.iterations < 1:
            raise ValueError(f'ReconConfig.iterations must be >= 1, got {self.iterations}')
        if not 0.0 <= self.lambda_ssim <= 1.0:
            raise ValueError(f'ReconConfig.lambda_ssim must be in [0, 1], got {self.lambda_ssim}')
        if self.sh_degree > 3:
            raise ValueError(f'ReconConfig.sh_degree must be in 0..3, got {self.sh_degree}')
        if self.densify_every < 1:
            raise ValueError('ReconConfig.densify_every must be >= 1')


class StepLosses(NamedTuple):
    """One step's losses and the Gaussian count after it."""

    loss: float
    l1: float
    ssim: float
    depth: float
    num_gaussians: int


def psnr(
    pred: torch.Tensor,
    target: torch.Tensor,  # [..., 3] in [0, 1]
    mask: torch.Tensor | None = None,
) -> float:  # [...] bool
    """Peak signal-to-noise ratio [dB] (over the masked pixels when a mask is given)."""
    err = (pred.clamp(0, 1) - target).pow(2)
    mse = err[mask].mean() if mask is not None else err.mean()
    return float(-10.0 * torch.log10(mse.clamp_min(1e-10)))


def ssim(pred: torch.Tensor, target: torch.Tensor) -> float:  # [C, H, W, 3] each
    """Mean SSIM of a batch of images (pytorch-msssim, 11 px Gaussian window)."""
    return float(
        ms_ssim(
            pred.clamp(0, 1).permute(0, 3, 1, 2),
            target.permute(0, 3, 1, 2),
            data_range=1.0,
            size_average=True,
        )
    )


def composite_sky(
    out: RenderOutput,
    sky: torch.Tensor,  # [C, H, W, 3]
    config: RasterConfig,
) -> torch.Tensor:  # [C, H, W, 3]
    """The render's colour with the sky in place of the flat background (as `render_rig`)."""
    bg = config.background_tensor(out.color.device, out.color.dtype)
    return out.color + (1.0 - out.alpha)[..., None] * (sky.to(out.color) - bg)


class Reconstruction:
    """A Gaussian set being fitted to a ViewSet (see the module docstring).

    Args:
        views: The training views (every frame of it is trained on).
        init: The starting Gaussians (world frame).
        config: Optimisation settings.
        generator: Draws the frame of each step and the split samples.
        backend: Rasterizer backend ('auto': the compiled CPU path, or gsplat / torch on
            CUDA).
        raster: Rasterizer options (its background is replaced by the sky).
        actors: Actor tracks of `views` (`actors.actor_tracks`); those with enough pixels
            are fitted.
    """

    def __init__(
        self,
        views: ViewSet,
        init: GaussianSet,
        config: ReconConfig | None = None,
        generator: torch.Generator | None = None,
        backend: str = 'auto',
        raster: RasterConfig | None = None,
        actors: list[ActorTrack] | None = None,
    ) -> None:
        self.config = config = config or ReconConfig()
        self.views = views
        self.device = views.images.device
        self.generator = generator or torch.Generator().manual_seed(0)
        self.backend = backend
        self.raster = raster or RasterConfig()
        centres = torch.linalg.inv(views.viewmats.reshape(-1, 4, 4).double())[:, :3, 3]
        self.extent_m = max(1.0, 1.1 * float((centres - centres.mean(0)).norm(dim=1).max()))
        self.ego_xyz = views.ego_poses[:, :3, 3].to(self.device, torch.float32)  # [F, 3]
        self.focal_px = float(views.Ks[:, :, 0, 0].mean())
        self.pixels = float(views.images[0].numel() / 3)
        self.step_count = 0
        self.params: dict[str, torch.nn.Parameter] = {}
        self._set_params(self._split_sh(init.to(self.device), config.sh_degree))
        self.fitted = [a for a in actors or () if a.pixels >= config.min_actor_pixels]
        self.actor_params: list[dict[str, torch.nn.Parameter]] = []
        groups = [
            {'params': [self.params[name]], 'lr': self._base_lr(name), 'name': name}
            for name in _PARAMS
        ]
        for i, a in enumerate(self.fitted):
            t = self._split_sh(a.template.to(self.device), config.sh_degree)
            ap = {
                k: torch.nn.Parameter(v.detach().float().contiguous().clone())
                for k, v in t.items()
            }
            self.actor_params.append(ap)
            for name in _PARAMS:
                lr = config.lr_means * max(a.size) if name == 'means' else self._base_lr(name)
                groups.append({'params': [ap[name]], 'lr': lr, 'name': f'actor{i}.{name}'})
        self.optimizer = torch.optim.Adam(groups, eps=1e-15)
        self._fit_masks = torch.zeros_like(views.masks)
        for a in self.fitted:
            self._fit_masks |= a.masks.to(self.device)
        self._reset_stats()

    # --- parameters -------------------------------------------------------------------
    @staticmethod
    def _split_sh(g: GaussianSet, degree: int) -> dict[str, torch.Tensor]:
        s = (degree + 1) ** 2
        sh = g.sh
        if sh.shape[1] < s:
            sh = torch.cat([sh, sh.new_zeros(sh.shape[0], s - sh.shape[1], 3)], 1)
        sh = sh[:, :s]
        return {
            'means': g.means,
            'log_scales': g.log_scales,
            'quats': g.quats,
            'opacity_logits': g.opacity_logits,
            'sh_dc': sh[:, :1],
            'sh_rest': sh[:, 1:],
        }

    def _set_params(self, tensors: dict[str, torch.Tensor]) -> None:
        for name in _PARAMS:
            self.params[name] = torch.nn.Parameter(
                tensors[name].detach().float().contiguous().clone()
            )

    def _base_lr(self, name: str) -> float:
        c = self.config
        return {
            'means': c.lr_means * self.extent_m,
            'log_scales': c.lr_log_scales,
            'quats': c.lr_quats,
            'opacity_logits': c.lr_opacity,
            'sh_dc': c.lr_sh_dc,
            'sh_rest': c.lr_sh_rest,
        }[name]

    def gaussians(self) -> GaussianSet:
        """The current Gaussians (detached)."""
        p = self.params
        return GaussianSet(
            p['means'].detach(),
            p['log_scales'].detach(),
            p['quats'].detach(),
            p['opacity_logits'].detach(),
            torch.cat([p['sh_dc'], p['sh_rest']], 1).detach(),
        )

    def _live(self) -> GaussianSet:
        p = self.params
        return GaussianSet(
            p['means'],
            p['log_scales'],
            p['quats'],
            p['opacity_logits'],
            torch.cat([p['sh_dc'], p['sh_rest']], 1),
        )

    @staticmethod
    def _set_of(p: dict[str, torch.Tensor]) -> GaussianSet:
        return GaussianSet(
            p['means'],
            p['log_scales'],
            p['quats'],
            p['opacity_logits'],
            torch.cat([p['sh_dc'], p['sh_rest']], 1),
        )

    def actor_gaussians(self) -> dict[int, GaussianSet]:
        """Track id -> the fitted Gaussians (box frame, detached) of every fitted actor."""
        return {
            a.track_id: self._set_of(p).detach()
            for a, p in zip(self.fitted, self.actor_params, strict=True)
        }

    def _with_actors(
        self,
        background: GaussianSet,
        frame: int,
        detach: bool = False,
    ) -> GaussianSet:
        """The background plus the fitted actors seen in `frame` of the training views."""
        parts = [background]
        for a, p in zip(self.fitted, self.actor_params, strict=True):
            if bool(a.valid[frame]):
                g = self._set_of(p)
                parts.append(place(g.detach() if detach else g, a.T_world_box[frame]))
        return GaussianSet.cat(parts) if len(parts) > 1 else background

    @property
    def num_gaussians(self) -> int:
        return self.params['means'].shape[0]

    # --- rendering ----------------------------------------------------------------------
    def render(
        self,
        views: ViewSet,
        frame: int,
        gaussians: GaussianSet | None = None,
    ) -> tuple[torch.Tensor, RenderOutput]:  # [C, H, W, 3] with sky
        """Colour (with the sky) and the raw render of one frame of `views`."""
        g = self._live() if gaussians is None else gaussians
        return render_frame(g, views, frame, self.raster, self.backend)

    # --- one step -----------------------------------------------------------------------
    def step(self) -> StepLosses:
        """Render one training frame, take a gradient step, densify on schedule."""
        c, views = self.config, self.views
        self.step_count += 1
        t = min(1.0, (self.step_count - 1) / max(1, c.iterations - 1))
        lr0 = c.lr_means * self.extent_m
        lr1 = c.lr_means_final * self.extent_m
        self.optimizer.param_groups[0]['lr'] = math.exp(
            (1 - t) * math.log(lr0) + t * math.log(lr1)
        )
        f = int(torch.randint(views.num_frames, (1,), generator=self.generator))
        color, out = self.render(views, f, self._with_actors(self._live(), f))
        target = views.images[f]
        mask = views.masks[f] | self._fit_masks[f]
        pred = torch.where(mask[..., None], color, target)
        l1 = (pred - target).abs().sum() / (3.0 * mask.sum().clamp_min(1))
        s = ms_ssim(
            pred.permute(0, 3, 1, 2), target.permute(0, 3, 1, 2), data_range=1.0, size_average=True
        )
        loss = (1.0 - c.lambda_ssim) * l1 + c.lambda_ssim * (1.0 - s)
        depth_loss = torch.zeros(())
        if c.lambda_depth > 0:
            lidar = views.depth[f]
            valid = (lidar > 0) & mask
            if bool(valid.any()):
                z = out.depth[valid] / out.alpha[valid].clamp_min(1e-3)
                depth_loss = (z / lidar[valid] - 1.0).abs().mean()
                loss = loss + c.lambda_depth * depth_loss
        if c.lambda_flat > 0:
            loss = loss + c.lambda_flat * self.params['log_scales'].exp().min(1).values.mean()
        loss.backward()
        self._accumulate(f)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        with torch.no_grad():
            for q in [self.params['quats']] + [p['quats'] for p in self.actor_params]:
                q /= q.norm(dim=1, keepdim=True).clamp_min(1e-12)
        n = self.step_count
        if c.densify_from <= n <= c.densify_until and n % c.densify_every == 0:
            self.densify_and_prune(prune_large=n > c.opacity_reset_every > 0)
        if c.opacity_reset_every and n % c.opacity_reset_every == 0 and n <= c.densify_until:
            self.reset_opacity()
        return StepLosses(
            float(loss.detach()),
            float(l1.detach()),
            float(s.detach()),
            float(depth_loss.detach()),
            self.num_gaussians,
        )

    # --- densification ------------------------------------------------------------------
    def _reset_stats(self) -> None:
        n = self.num_gaussians
        self._grad_sum = torch.zeros(n, device=self.device)
        self._grad_count = torch.zeros(n, device=self.device)

    def _accumulate(self, frame: int) -> None:
        g = self.params['means'].grad
        if g is None:
            return
        norm = g.norm(dim=1)
        seen = norm > 0
        dist = (self.params['means'].detach() - self.ego_xyz[frame]).norm(dim=1)
        self._grad_sum += torch.where(seen, norm * dist * (self.pixels / self.focal_px), 0.0)
        self._grad_count += seen.float()

    def _edit(self, keep: torch.Tensor, new: dict[str, torch.Tensor] | None) -> None:
        """Keep rows `keep` [N] bool of every parameter and its Adam state, append `new`."""
        for group in self.optimizer.param_groups:
            name = group['name']
            if name not in _PARAMS:
                continue  # an actor's: not densified
            old = group['params'][0]
            extra = new[name] if new is not None else old[:0].detach()
            param = torch.nn.Parameter(torch.cat([old.detach()[keep], extra], 0).contiguous())
            state = self.optimizer.state.pop(old, None)
            if state:
                for key in ('exp_avg', 'exp_avg_sq'):
                    state[key] = torch.cat([state[key][keep], torch.zeros_like(extra)], 0)
                self.optimizer.state[param] = state
            group['params'][0] = param
            self.params[name] = param

    def densify_and_prune(self, prune_large: bool = True) -> None:
        """Clone / split the Gaussians with large image-space gradients, prune weak ones."""
        c = self.config
        p = {k: v.detach() for k, v in self.params.items()}
        avg = self._grad_sum / self._grad_count.clamp_min(1)
        big = avg >= c.grad_threshold
        max_scale = p['log_scales'].exp().max(dim=1).values
        dense = c.percent_dense * self.extent_m
        room = c.max_gaussians - self.num_gaussians
        clone = big & (max_scale <= dense)
        split = big & (max_scale > dense)
        if room <= 0:
            clone &= False
            split &= False
        elif int(clone.sum()) + int(split.sum()) > room:  # the largest gradients first
            order = torch.argsort(avg, descending=True)
            budget = torch.zeros_like(big)
            budget[order[:room]] = True
            clone &= budget
            split &= budget
        new = {k: torch.cat([v[clone], v[split], v[split]], 0) for k, v in p.items()}
        if bool(split.any()):
            ns = int(split.sum())
            scales = p['log_scales'][split].exp().repeat(2, 1)
            R = quat_to_rotmat(p['quats'][split]).repeat(2, 1, 1)
            noise = torch.randn(2 * ns, 3, generator=self.generator).to(self.device)
            offset = torch.einsum('nij,nj->ni', R, noise * scales)
            nc = int(clone.sum())
            new['means'][nc:] += offset
            new['log_scales'][nc:] = (scales / 1.6).log()
        opacity = torch.sigmoid(p['opacity_logits'])
        prune = (opacity < c.min_opacity) | split
        if prune_large:
            prune |= max_scale > c.max_scale_fraction * self.extent_m
        self._edit(~prune, new)
        self._reset_stats()

    def reset_opacity(self, value: float = 0.01) -> None:
        """Clamp every opacity to at most `value` and zero its Adam moments (3DGS)."""
        logit = math.log(value / (1 - value))
        group = next(g for g in self.optimizer.param_groups if g['name'] == 'opacity_logits')
        param = group['params'][0]
        with torch.no_grad():
            param.clamp_(max=logit)
        state = self.optimizer.state.get(param)
        if state:
            state['exp_avg'].zero_()
            state['exp_avg_sq'].zero_()

    # --- evaluation ---------------------------------------------------------------------
    def evaluate(self, views: ViewSet) -> dict[str, float]:
        """Masked PSNR and SSIM of every frame of `views` against its logged images."""
        return evaluate_views(self.gaussians(), views, self.raster, self.backend)


def render_frame(
    gaussians: GaussianSet, views: ViewSet, frame: int, raster: RasterConfig, backend: str = 'auto'
) -> tuple[torch.Tensor, RenderOutput]:
    """Colour [C, H, W, 3] (with the views' sky) and the raw render of one frame."""
    width, height = views.size
    out = rasterize(
        gaussians, views.viewmats[frame], views.Ks[frame], width, height, raster, backend
    )
    return composite_sky(out, views.sky[frame], raster), out


@torch.no_grad()
def evaluate_views(
    gaussians: GaussianSet,
    views: ViewSet,
    raster: RasterConfig,
    backend: str = 'auto',
    truth: GaussianSet | None = None,
) -> dict[str, float]:
    """Mean PSNR / SSIM of every frame of `views` against its logged images (actor pixels
    excluded) and, with `truth` (the true static Gaussians), against their render."""
    scores: dict[str, list[float]] = {'psnr_db': [], 'ssim': []}
    if truth is not None:
        scores.update(psnr_truth_db=[], ssim_truth=[])
    for f in range(views.num_frames):
        color, _ = render_frame(gaussians, views, f, raster, backend)
        target, mask = views.images[f], views.masks[f]
        scores['psnr_db'].append(psnr(color, target, mask))
        scores['ssim'].append(ssim(torch.where(mask[..., None], color, target), target))
        if truth is not None:
            ref = render_frame(truth, views, f, raster, backend)[0].clamp(0, 1)
            scores['psnr_truth_db'].append(psnr(color, ref))
            scores['ssim_truth'].append(ssim(color, ref))
    return {k: sum(v) / len(v) for k, v in scores.items() if v}
