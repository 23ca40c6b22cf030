"""Policy core: pure torch, never imports rclpy or message modules.

The network of the GSDrive paper: ResNet backbone -> lift-splat-shoot BEV, agent encoder,
cross-attention fusion, OT-guided flow-matching trajectory head with CFG, mode classifier,
trajectory-constructed + residual anchor logits, value head (`policy.GSDrivePolicy`).
"""

from gsdrive_policy.core.clusters import (
    TrajectoryClusters,
    assign_modes,
    default_centers,
    kmeans_trajectories,
    load_clusters,
    save_clusters,
)
from gsdrive_policy.core.config import (
    CONFIGS,
    PolicyConfig,
    get_config,
    image_free_config,
    paper_config,
    small_config,
)
from gsdrive_policy.core.losses import ILLoss, ILLossConfig, focal_mode_loss, il_loss
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_policy.core.policy import Candidates, GSDrivePolicy, PolicyOutput, TrainOutput

__all__ = [
    'CONFIGS',
    'Candidates',
    'GSDrivePolicy',
    'ILLoss',
    'ILLossConfig',
    'Observation',
    'PolicyConfig',
    'PolicyOutput',
    'TrainOutput',
    'TrajectoryClusters',
    'assign_modes',
    'default_centers',
    'focal_mode_loss',
    'get_config',
    'il_loss',
    'image_free_config',
    'kmeans_trajectories',
    'load_clusters',
    'observation_from_core',
    'paper_config',
    'save_clusters',
    'small_config',
]
