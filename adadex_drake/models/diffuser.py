"""The DexDiffuser baselines' models (paper, Baselines: "DexDiffuser" and "DexDiffuser-VT").

- `BPSGraspDiffuser` (KIND ``diffuser``): a conditional diffusion model of the grasp s in frame C given the
  BPS encoding of the perceived object cloud (`adadex_drake.models.bps`). Trained on the commanded grasps
  (``target``) of the successful attempts.
- `BPSGraspEvaluator` (KIND ``diffuser_evaluator``): an MLP on [BPS, s] (and, with ``tactile=True``, the
  30-D tactile vector `adadex_drake.models.bps.tactile_features`) -> success logit, BCE on every attempt.
  DexDiffuser ranks its samples with it and refines them by gradient ascent of its log-probability.

Grasp representation (both models), 31 numbers from s = [p (3, m, C), q (4, w x y z), j (22, rad)]:
position normalised by the training set's mean and std (``stat_pos_*``), rotation as the continuous 6D
representation (first two columns of R), joints mapped from [lower, upper] onto [-1, 1]
(`adadex_drake.models.common.StateFeatures.raw`). The diffuser's samples go back through Gram-Schmidt to a
rotation matrix and a unit quaternion (w >= 0); joints are clamped to the limits.

BPS inputs are divided by the basis radius (so they are O(1)); the tactile vector's contact points by the
same radius.

Diffusion: diffusers' `DDPMScheduler` noise schedule for training (``num_train_timesteps``,
``beta_schedule``), the denoiser predicts the clean sample (``prediction_type="sample"``) or the noise;
sampling runs `DDIMScheduler` ("trailing" spacing, eta = 0, ``num_inference_steps``) from x_T ~ N(0, I)
drawn from a seeded ``torch.Generator``: the same cloud, seed and number of samples give the same grasps.
The denoiser is the adapter's FiLM residual MLP (`adadex_drake.models.adapter`), conditioned on an MLP
embedding of the BPS vector.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.adapter import _Denoiser
from adadex_drake.models.bps import (
    DEFAULT_BPS_RADIUS,
    DEFAULT_BPS_SEED,
    DEFAULT_NUM_BASIS,
    TACTILE_COLUMNS,
    TACTILE_DIM,
    basis_points,
    bps_encode,
)
from adadex_drake.models.common import GraspModel, StateFeatures, default_joint_limits, register_model
from adadex_drake.models.pointnet2 import MLP
from adadex_drake.models.state_torch import STATE_DIM, matrix_to_quat, rot6d_to_matrix

__all__ = ["GRASP_DIM", "BPSGraspDiffuser", "BPSGraspEvaluator"]

GRASP_DIM = 31  # normalised p (3) + rotation 6D (6) + normalised joints (22)
_STATE_INPUTS = ("target", "state")


class _BPSMixin:
    """Shared by both models: the BPS basis buffer, the grasp normaliser and their checks."""

    def _init_bps(self, lower, upper, num_basis: int, bps_radius: float, bps_seed: int) -> None:
        self.register_buffer("bps_basis", torch.from_numpy(basis_points(num_basis, bps_radius, bps_seed)))
        self.state_norm = StateFeatures(lower, upper, widths=())

    @property
    def num_basis(self) -> int:
        return int(self.config["num_basis"])

    def set_position_stats(self, mean, std) -> None:
        """Training-set mean and std (m) of the palm position in C."""
        self.state_norm.set_position_stats(mean, std)

    def encode_cloud(self, xyz_C: torch.Tensor) -> torch.Tensor:
        """Cloud (B, N, 3) or (B, N, >= 3) in C (m; extra columns such as rgb ignored) -> BPS (B, K), m."""
        if xyz_C.dim() != 3 or xyz_C.shape[-1] < 3:
            raise ValueError(f"the object cloud must be (B, N, 3+) in C, got {tuple(xyz_C.shape)}")
        return bps_encode(xyz_C[..., :3].to(self.bps_basis), self.bps_basis)

    def _bps_input(self, bps: torch.Tensor) -> torch.Tensor:
        if bps.dim() != 2 or bps.shape[-1] != self.num_basis:
            raise ValueError(f"the BPS input must be (B, {self.num_basis}) distances (m), got {tuple(bps.shape)}")
        return bps.to(self.bps_basis) / float(self.config["bps_radius"])

    def grasp_to_x(self, state: torch.Tensor) -> torch.Tensor:
        """s (..., 29) in C -> the normalised 31-D grasp vector."""
        return self.state_norm.raw(state.to(self.bps_basis))

    def x_to_grasp(self, x: torch.Tensor) -> torch.Tensor:
        """The 31-D vector -> s (..., 29): unit quaternion (w >= 0), joints clamped to the limits."""
        sn = self.state_norm
        p = sn.stat_pos_mean + sn.stat_pos_std * x[..., :3]
        q = matrix_to_quat(rot6d_to_matrix(x[..., 3:9]))
        j = sn.lower + (x[..., 9:].clamp(-1.0, 1.0) + 1.0) * 0.5 * (sn.upper - sn.lower)
        return torch.cat([p, q, j], dim=-1)


def _bps_config(hand_id, num_points, joint_lower, joint_upper, num_basis, bps_radius, bps_seed) -> dict:
    lower, upper = default_joint_limits(hand_id, joint_lower, joint_upper)
    if int(num_basis) < 1 or not float(bps_radius) > 0:
        raise ValueError(f"num_basis must be >= 1 and bps_radius > 0 (m), got {num_basis}, {bps_radius}")
    return dict(hand_id=hand_id, num_points=int(num_points), joint_lower=lower, joint_upper=upper,
                num_basis=int(num_basis), bps_radius=float(bps_radius), bps_seed=int(bps_seed))


@register_model
class BPSGraspDiffuser(_BPSMixin, GraspModel):
    """p(s | BPS(P_obj)): DexDiffuser's grasp sampler.

    Args:
      hand_id, joint_lower, joint_upper: the hand and its 22 joint limits (rad; default: the spec's).
      num_points: N of the training clouds (checked when loading; BPS itself takes any N).
      num_basis, bps_radius, bps_seed: the BPS basis (K points in a ball of radius r m, seeded).
      cond_dim, cond_widths: the MLP embedding of the BPS vector (the denoiser's condition).
      hidden, num_blocks, time_dim: denoiser width, FiLM residual blocks, timestep embedding size.
      prediction_type: "sample" (the clean grasp, default) or "epsilon".
      num_train_timesteps, beta_schedule: the noise schedule. num_inference_steps: DDIM steps.
      x0_clip: clip of the predicted clean sample (normalised units) while sampling.
    """

    KIND = "diffuser"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, joint_lower=None, joint_upper=None,
                 num_basis: int = DEFAULT_NUM_BASIS, bps_radius: float = DEFAULT_BPS_RADIUS,
                 bps_seed: int = DEFAULT_BPS_SEED, cond_dim: int = 256, cond_widths=(256,), hidden: int = 256,
                 num_blocks: int = 3, time_dim: int = 64, prediction_type: str = "sample",
                 num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                 num_inference_steps: int = 10, x0_clip: float = 3.0):
        if prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type must be sample or epsilon, got {prediction_type!r}")
        config = _bps_config(hand_id, num_points, joint_lower, joint_upper, num_basis, bps_radius, bps_seed)
        config.update(cond_dim=int(cond_dim), cond_widths=[int(w) for w in cond_widths], hidden=int(hidden),
                      num_blocks=int(num_blocks), time_dim=int(time_dim), prediction_type=prediction_type,
                      num_train_timesteps=int(num_train_timesteps), beta_schedule=beta_schedule,
                      num_inference_steps=int(num_inference_steps), x0_clip=float(x0_clip))
        super().__init__(config)
        self._init_bps(config["joint_lower"], config["joint_upper"], num_basis, bps_radius, bps_seed)
        self.cond = MLP(config["num_basis"], [*config["cond_widths"], config["cond_dim"]], norm="layer",
                        last_act=False)
        self.denoiser = _Denoiser(GRASP_DIM, config["cond_dim"], config["hidden"], config["num_blocks"],
                                  config["time_dim"])
        sched = dict(num_train_timesteps=config["num_train_timesteps"], beta_schedule=beta_schedule,
                     prediction_type=prediction_type)
        self._train_sched = DDPMScheduler(clip_sample=False, **sched)
        self._ddim = DDIMScheduler(clip_sample=True, clip_sample_range=config["x0_clip"], set_alpha_to_one=True,
                                   timestep_spacing="trailing", **sched)

    def feature_layout(self) -> dict[str, list[str]]:
        return {"p_obj": ["x", "y", "z"]}

    def condition(self, bps: torch.Tensor) -> torch.Tensor:
        """BPS (B, K) m -> the denoiser's condition (B, cond_dim)."""
        return self.cond(self._bps_input(bps))

    def loss(self, batch):
        """Denoising loss on ``batch["bps"]`` (B, K) and the grasps ``batch["target"]`` (B, 29) in C."""
        x0 = self.grasp_to_x(batch["target"])
        cond = self.condition(batch["bps"])
        noise = torch.randn_like(x0)
        t = torch.randint(0, self.config["num_train_timesteps"], (x0.shape[0],), device=x0.device)
        xt = self._train_sched.add_noise(x0, noise, t)
        out = self.denoiser(xt, t, cond)
        goal = x0 if self.config["prediction_type"] == "sample" else noise
        loss = ((out - goal) ** 2).mean()
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def sample(self, bps: torch.Tensor, num: int = 16, *, generator: torch.Generator | None = None,
               num_steps: int | None = None) -> torch.Tensor:
        """``num`` grasps per BPS vector (B, K): (B, num, 29) in C, unit quaternions, joints within limits."""
        if int(num) < 1:
            raise ValueError(f"sample: num must be >= 1, got {num}")
        cond = self.condition(bps).repeat_interleave(int(num), dim=0)
        sched = self._ddim
        sched.set_timesteps(int(num_steps or self.config["num_inference_steps"]), device=cond.device)
        x = torch.randn(cond.shape[0], GRASP_DIM, generator=generator, device=cond.device, dtype=cond.dtype)
        for t in sched.timesteps:
            tt = torch.full((x.shape[0],), int(t), device=x.device, dtype=torch.long)
            x = sched.step(self.denoiser(x, tt, cond), t, x, eta=0.0).prev_sample
        return self.x_to_grasp(x).reshape(bps.shape[0], int(num), STATE_DIM)


@register_model
class BPSGraspEvaluator(_BPSMixin, GraspModel):
    """f(BPS, s[, touch]) -> success logit: DexDiffuser's grasp evaluator (and its visuo-tactile variant).

    Args:
      hand_id, joint_lower, joint_upper, num_points, num_basis, bps_radius, bps_seed: as `BPSGraspDiffuser`.
      tactile: also read the 30-D tactile vector (`adadex_drake.models.bps.TACTILE_COLUMNS`): DexDiffuser-VT.
      state_input: which grasp the training fed as s, recorded for the callers: "target" (the commanded grasp:
        scores proposals before they are executed) or "state" (the measured pre-lift state: what a
        closed-loop `Judge` is given).
      widths: hidden widths of the MLP (layer norm, ReLU). pos_weight: BCE weight of the positive class.
    """

    KIND = "diffuser_evaluator"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, joint_lower=None, joint_upper=None,
                 num_basis: int = DEFAULT_NUM_BASIS, bps_radius: float = DEFAULT_BPS_RADIUS,
                 bps_seed: int = DEFAULT_BPS_SEED, tactile: bool = False, state_input: str = "target",
                 widths=(256, 256, 128), pos_weight: float = 1.0):
        if state_input not in _STATE_INPUTS:
            raise ValueError(f"state_input must be one of {_STATE_INPUTS}, got {state_input!r}")
        config = _bps_config(hand_id, num_points, joint_lower, joint_upper, num_basis, bps_radius, bps_seed)
        config.update(tactile=bool(tactile), state_input=state_input, widths=[int(w) for w in widths],
                      pos_weight=float(pos_weight))
        super().__init__(config)
        self._init_bps(config["joint_lower"], config["joint_upper"], num_basis, bps_radius, bps_seed)
        self.tactile = bool(tactile)
        in_dim = config["num_basis"] + GRASP_DIM + (TACTILE_DIM if self.tactile else 0)
        self.mlp = MLP(in_dim, [*config["widths"], 1], norm="layer", last_act=False)

    def feature_layout(self) -> dict[str, list[str]]:
        layout = {"p_obj": ["x", "y", "z"]}
        if self.tactile:
            layout["tactile"] = list(TACTILE_COLUMNS)
        return layout

    def forward(self, bps: torch.Tensor, state: torch.Tensor, tactile: torch.Tensor | None = None) -> torch.Tensor:
        """BPS (B, K) m, s (B, 29) in C[, tactile (B, 30)] -> logits (B,). Differentiable in s."""
        parts = [self._bps_input(bps), self.grasp_to_x(state)]
        if self.tactile:
            if tactile is None or tactile.shape[-1] != TACTILE_DIM or tactile.dim() != 2:
                got = None if tactile is None else tuple(tactile.shape)
                raise ValueError(f"this evaluator reads touch: pass tactile (B, {TACTILE_DIM}), got {got}")
            t = tactile.to(self.bps_basis)
            t = torch.cat([t[:, :12], t[:, 12:] / float(self.config["bps_radius"])], dim=-1)
            parts.append(t)
        return self.mlp(torch.cat(parts, dim=-1)).squeeze(-1)

    def loss(self, batch):
        """BCE of the logits of (``bps``, ``state``[, ``tactile``]) against ``success``."""
        from adadex_drake.models.common import success_bce_loss
        logits = self(batch["bps"], batch["state"], batch.get("tactile"))
        return success_bce_loss(self, logits, batch["success"])
