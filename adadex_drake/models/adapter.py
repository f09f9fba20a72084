"""GraspAdapter g_phi (paper Sec. 3.5): a conditional diffusion model of the grasp correction Δs.

Inputs, object frame O: ``p_vt`` (B, N, 13) the tactile-mapped cloud at the failed grasp P_vt^f (layouts as
in `TactileCloudFeatures`), ``state`` (B, 29) the failed state s^f. Output Δs (B, 28) = [Δp (m), Δω (rotation
vector, rad, in O), Δj (rad)], applied by `apply_correction_torch` (p + Δp, exp(Δω) q, clamp(j + Δj)).

Model. Δs is normalised per dimension by dataset statistics kept in the model (``stat_corr_mean``,
``stat_corr_std``; `set_correction_stats`). A denoiser MLP (residual blocks with FiLM conditioning on
[sinusoidal timestep embedding + condition]) predicts the clean sample x0 (``prediction_type="sample"``,
the default) or the noise ε (``"epsilon"``). x0-prediction is the default because (a) the paper's loss is on
the clean Δs, which is then the network output itself, and (b) with the cosine schedule ᾱ at the last of 100
steps is 2.4e-7, so the first DDIM step's x0 = (x_t - sqrt(1 - ᾱ) ε̂) / sqrt(ᾱ) amplifies ε errors ~2000x:
on a tiny overfit batch x0-prediction reproduces Δs* with ~1e-3 normalised MSE, ε-prediction does not.
The condition is MLP([PointNet++ global feature of P_vt^f, MLP(s^f)]), with ``condition_on_target`` also
MLP(s_g^f) of the failed attempt's commanded grasp, the grasp the correction is applied to (known at run
time): on the seen store, the commanded grasp explains ~30% of the joint-correction variance of the
parent pairs and the measured state alone ~23% (ridge regression), because the command carries the
perturbation that the fingers' contact with the object hides in the measured joints.
Noise schedule: diffusers' DDPMScheduler for training (``num_train_timesteps``, ``beta_schedule``), DDIM
(`diffusers.DDIMScheduler`, "trailing" spacing, ``num_inference_steps`` = 10 by default, eta = 0) for sampling.

Training objective (paper Eq. 8, adapted to diffusion):

    L = || net(x_t, t, c) - target ||^2  +  lambda * mean(1 - f_theta(P_vt^f, s^f (+) Δŝ0))

target = x0 (or ε), x0 = normalised Δs* with Δs* = ``batch["correction"]`` (the correction from s^f to s^s;
computed by `correction_between_torch` when only ``state_s`` is given); Δŝ0 is the clean sample predicted from
x_t (clipped to +-``x0_clip`` std). The classifier term needs a callable ``success_prob(p_vt, state_new) ->
(B,)`` probabilities (frozen classifier, hand cloud recomputed from state_new by the caller: see
`make_success_prob`), passed to `loss` or set once with `set_success_prob`; lambda is ``classifier_weight``.

Sampling: `sample` draws x_T ~ N(0, temperature^2 I) from a seeded ``torch.Generator`` and runs DDIM;
optional classifier guidance shifts the predicted clean sample each step by ``guidance_scale`` *
∇_{x0} log P(success). ``temperature`` < 1 (the deployed default is the config's ``inference_temperature``)
draws from the high-density core of the learned distribution: the correction a failed grasp needs is only
partly explained by what the hand feels (on the seen store, the best linear predictor from touch and state
explains ~25% of the joint and ~15% of the palm-position variance of the parent-pair corrections), and a
full-temperature draw adds the unexplained spread back, so it lands farther from the success than no
correction at all while the low-temperature draw keeps the explained part.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.common import (
    GraspModel,
    StateFeatures,
    TactileCloudFeatures,
    default_joint_limits,
    register_model,
    sa_to_json,
)
from adadex_drake.models.pointnet2 import DEFAULT_GLOBAL, DEFAULT_SA, MLP, PointNet2Encoder
from adadex_drake.models.state_torch import CORRECTION_DIM, apply_correction_torch, correction_between_torch

__all__ = ["GraspAdapter", "apply_correction_torch", "correction_between_torch", "make_success_prob"]

SuccessProb = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of (B,) timesteps -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


class _FiLMBlock(nn.Module):
    def __init__(self, d: int, c: int):
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False)
        self.film = nn.Linear(c, 2 * d)
        self.mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(c).chunk(2, dim=-1)
        return x + self.mlp(self.norm(x) * (1 + scale) + shift)


class _Denoiser(nn.Module):
    """(x_t (B, 28), t (B,), cond (B, C)) -> (B, 28)."""

    def __init__(self, dim: int, cond_dim: int, hidden: int, blocks: int, time_dim: int):
        super().__init__()
        self.time_dim = time_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim))
        self.inp = nn.Linear(dim, hidden)
        self.blocks = nn.ModuleList(_FiLMBlock(hidden, cond_dim) for _ in range(blocks))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, dim))

    def forward(self, x, t, cond):
        c = nn.functional.silu(cond + self.time_mlp(timestep_embedding(t, self.time_dim)))
        h = self.inp(x)
        for blk in self.blocks:
            h = blk(h, c)
        return self.out(h)


@register_model
class GraspAdapter(GraspModel):
    """g_phi(P_vt^f, s^f) -> Δs, a conditional diffusion model.

    Args:
      hand_id, joint_lower, joint_upper: the hand; limits clamp corrected joints.
      num_points: N of P_vt.
      contact_ids, tactile_features, dense_tactile, force_scale: P_vt layout ablations (`TactileCloudFeatures`).
      sa, global_widths, norm, coord_scale: the PointNet++ encoder of P_vt.
      state_widths: MLP embedding of s^f. cond_dim, hidden, num_blocks, time_dim: denoiser sizes.
      prediction_type: "sample" (x0, default) or "epsilon". num_train_timesteps, beta_schedule: the noise schedule.
      num_inference_steps: default DDIM steps. x0_clip: clip of the predicted clean sample, in std units.
      classifier_weight: lambda of the success term. classifier_term_weighting: "uniform" (the paper's
        plain sum) or "alpha_bar" (each sample's term times ᾱ_t, so near-pure-noise steps, whose x̂0 is
        uninformative, count less).
      inference_temperature: the default scale of the initial noise in `sample` (1 = the learned
        distribution; 0 = DDIM's deterministic path from the origin).
      condition_on_target: also condition on the commanded grasp s_g^f (``target`` arguments / batch
        ``target_f``).
    """

    KIND = "adapter"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, joint_lower=None, joint_upper=None,
                 contact_ids: bool = True, tactile_features: bool = True, dense_tactile: bool = False,
                 force_scale: float = 10.0, sa=DEFAULT_SA, global_widths=DEFAULT_GLOBAL, norm: str = "batch",
                 coord_scale: float = 0.1, state_widths=(128, 128), cond_dim: int = 256, hidden: int = 256,
                 num_blocks: int = 4, time_dim: int = 64, prediction_type: str = "sample",
                 num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                 num_inference_steps: int = 10, x0_clip: float = 5.0, classifier_weight: float = 0.1,
                 classifier_term_weighting: str = "uniform", inference_temperature: float = 1.0,
                 condition_on_target: bool = False):
        if prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be epsilon or sample, got {prediction_type!r}")
        if not 0.0 <= inference_temperature <= 1.0:
            raise ValueError(f"inference_temperature must be in [0, 1], got {inference_temperature}")
        if classifier_term_weighting not in ("uniform", "alpha_bar"):
            raise ValueError("classifier_term_weighting must be uniform or alpha_bar, "
                             f"got {classifier_term_weighting!r}")
        lower, upper = default_joint_limits(hand_id, joint_lower, joint_upper)
        config = dict(hand_id=hand_id, num_points=int(num_points), joint_lower=lower, joint_upper=upper,
                      contact_ids=bool(contact_ids), tactile_features=bool(tactile_features),
                      dense_tactile=bool(dense_tactile), force_scale=float(force_scale), sa=sa_to_json(sa),
                      global_widths=list(global_widths), norm=norm, coord_scale=float(coord_scale),
                      state_widths=list(state_widths), cond_dim=int(cond_dim), hidden=int(hidden),
                      num_blocks=int(num_blocks), time_dim=int(time_dim), prediction_type=prediction_type,
                      num_train_timesteps=int(num_train_timesteps), beta_schedule=beta_schedule,
                      num_inference_steps=int(num_inference_steps), x0_clip=float(x0_clip),
                      classifier_weight=float(classifier_weight),
                      classifier_term_weighting=classifier_term_weighting,
                      inference_temperature=float(inference_temperature),
                      condition_on_target=bool(condition_on_target))
        super().__init__(config)
        self.vt = TactileCloudFeatures(contact_ids=contact_ids, tactile_features=tactile_features,
                                       dense_tactile=dense_tactile, force_scale=force_scale)
        self.encoder = PointNet2Encoder(self.vt.out_channels, sa=sa, global_widths=global_widths, norm=norm,
                                        coord_scale=coord_scale)
        self.state_features = StateFeatures(lower, upper, widths=state_widths)
        self.target_features = (StateFeatures(lower, upper, widths=state_widths) if condition_on_target
                                else None)
        cond_in = self.encoder.out_channels + self.state_features.out_channels * (2 if condition_on_target else 1)
        self.cond = MLP(cond_in, [cond_dim, cond_dim], norm="layer", last_act=False)
        self.denoiser = _Denoiser(CORRECTION_DIM, cond_dim, hidden, num_blocks, time_dim)
        self.register_buffer("stat_corr_mean", torch.zeros(CORRECTION_DIM))
        self.register_buffer("stat_corr_std", torch.ones(CORRECTION_DIM))
        self.register_buffer("lower", torch.tensor(lower, dtype=torch.float32))
        self.register_buffer("upper", torch.tensor(upper, dtype=torch.float32))
        sched = dict(num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule,
                     prediction_type=prediction_type)
        self._train_sched = DDPMScheduler(clip_sample=False, **sched)
        self._ddim = DDIMScheduler(clip_sample=True, clip_sample_range=x0_clip, set_alpha_to_one=True,
                                   timestep_spacing="trailing", **sched)
        self._ddpm = DDPMScheduler(clip_sample=True, clip_sample_range=x0_clip, timestep_spacing="trailing",
                                   **sched)
        self.__dict__["_success_prob"] = None  # a plain attribute: never registered as a submodule

    # ---- configuration -----------------------------------------------------------------------------
    def feature_layout(self) -> dict[str, list[str]]:
        return {"p_vt": list(self.vt.columns)}

    def set_position_stats(self, mean, std) -> None:
        """Dataset mean and std (m) of the failed palm position in O (normalises s^f)."""
        self.state_features.set_position_stats(mean, std)
        if self.target_features is not None:
            self.target_features.set_position_stats(mean, std)

    def set_correction_stats(self, mean, std) -> None:
        """Per-dimension mean and std of Δs* over the training pairs (28 each)."""
        self.stat_corr_mean.copy_(torch.as_tensor(mean, dtype=torch.float32).reshape(CORRECTION_DIM))
        self.stat_corr_std.copy_(torch.as_tensor(std, dtype=torch.float32).reshape(CORRECTION_DIM).clamp_min(1e-5))

    def set_success_prob(self, fn: SuccessProb | None) -> None:
        """The callable used by `loss` for the classifier term when none is passed (see `make_success_prob`)."""
        self.__dict__["_success_prob"] = fn

    # ---- network -----------------------------------------------------------------------------------
    def condition(self, p_vt: torch.Tensor, state: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 13), (B, 29) [, (B, 29) commanded grasp] -> condition vector (B, cond_dim)."""
        xyz, feats = self.vt(p_vt)
        g = self.encoder(xyz, feats)
        parts = [g, self.state_features(state.to(g))]
        if self.target_features is not None:
            if target is None:
                raise ValueError("this adapter is conditioned on the commanded grasp: pass target (B, 29)")
            parts.append(self.target_features(target.to(g)))
        return self.cond(torch.cat(parts, dim=-1))

    def normalize(self, delta: torch.Tensor) -> torch.Tensor:
        return (delta - self.stat_corr_mean) / self.stat_corr_std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.stat_corr_std + self.stat_corr_mean

    def _alpha_bar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return self._train_sched.alphas_cumprod.to(like.device, like.dtype)[t.long()][:, None]

    def _x0_from_output(self, out, x_t, ab):
        if self.config["prediction_type"] == "sample":
            return out
        return (x_t - (1 - ab).sqrt() * out) / ab.sqrt()

    def _output_from_x0(self, x0, x_t, ab):
        if self.config["prediction_type"] == "sample":
            return x0
        return (x_t - ab.sqrt() * x0) / (1 - ab).sqrt()

    # ---- training ----------------------------------------------------------------------------------
    def target_correction(self, batch) -> torch.Tensor:
        if "correction" in batch:
            return batch["correction"]
        return correction_between_torch(batch["state_f"], batch["state_s"])

    def loss(self, batch, success_prob: SuccessProb | None = None):
        p_vt, s_f = batch["p_vt_f"], batch["state_f"]
        cond = self.condition(p_vt, s_f, batch.get("target_f"))
        x0 = self.normalize(self.target_correction(batch).to(cond))
        B = x0.shape[0]
        t = torch.randint(0, self.config["num_train_timesteps"], (B,), device=x0.device)
        noise = torch.randn_like(x0)
        x_t = self._train_sched.add_noise(x0, noise, t)
        out = self.denoiser(x_t, t, cond)
        target = noise if self.config["prediction_type"] == "epsilon" else x0
        mse = ((out - target) ** 2).mean()
        loss, logs = mse, {"denoise_mse": float(mse.detach())}
        fn = success_prob or self.__dict__["_success_prob"]
        lam = self.config["classifier_weight"]
        if fn is not None and lam > 0:
            ab = self._alpha_bar(t, x0)
            clip = self.config["x0_clip"]
            x0_hat = self._x0_from_output(out, x_t, ab).clamp(-clip, clip)
            s_new = apply_correction_torch(s_f.to(x0), self.denormalize(x0_hat), self.lower, self.upper)
            fail = 1.0 - fn(p_vt, s_new).reshape(B)
            if self.config["classifier_term_weighting"] == "alpha_bar":
                fail = fail * ab[:, 0]
            cls_term = fail.mean()
            loss = loss + lam * cls_term
            logs["classifier_term"] = float(cls_term.detach())
        logs["loss"] = float(loss.detach())
        return loss, logs

    # ---- inference ---------------------------------------------------------------------------------
    def sample(self, p_vt: torch.Tensor, state: torch.Tensor, *, num_samples: int = 1,
               num_steps: int | None = None, generator: torch.Generator | None = None, eta: float = 0.0,
               sampler: str = "ddim", guidance: SuccessProb | None = None, guidance_scale: float = 0.0,
               temperature: float | None = None, target: torch.Tensor | None = None,
               condition: torch.Tensor | None = None) -> torch.Tensor:
        """Draws corrections Δs.

        Args:
          p_vt: (B, N, 13) P_vt^f; state: (B, 29) s^f.
          num_samples: corrections per input (output (B, num_samples, 28) when > 1, else (B, 28)).
          num_steps: denoising steps (default ``num_inference_steps``).
          generator: seeds the initial noise (and DDIM's noise when eta > 0, DDPM's always): same seed, same Δs.
          sampler: "ddim" (deterministic given x_T for eta = 0) or "ddpm" (ancestral).
          guidance: success_prob(p_vt, state_new) -> (B,) for classifier guidance; ``guidance_scale`` > 0 moves
            each step's predicted clean sample along ∇_{x0} log P(success) (normalised Δs units).
          temperature: scale of the initial noise x_T (default the config's ``inference_temperature``).
          target: (B, 29) the failed commanded grasp s_g^f (required with ``condition_on_target``).
          condition: (B, cond_dim) `condition(p_vt, state, target)` computed already (several draws for
            the same inputs encode P_vt once); p_vt and state are still needed for guidance.

        Returns:
          Δs in physical units (m, rad).
        """
        num_steps = num_steps or self.config["num_inference_steps"]
        if condition is not None:
            cond = condition
        else:
            with torch.no_grad():
                cond = self.condition(p_vt, state, target)
        B = cond.shape[0]
        if num_samples > 1:
            cond = cond.repeat_interleave(num_samples, dim=0)
            state = state.repeat_interleave(num_samples, dim=0)
            p_vt = p_vt.repeat_interleave(num_samples, dim=0)
        sched = {"ddim": self._ddim, "ddpm": self._ddpm}.get(sampler)
        if sched is None:
            raise ValueError(f"sampler must be ddim or ddpm, got {sampler!r}")
        sched.set_timesteps(num_steps, device=cond.device)
        temperature = self.config.get("inference_temperature", 1.0) if temperature is None else float(temperature)
        x = temperature * torch.randn(cond.shape[0], CORRECTION_DIM, generator=generator, device=cond.device,
                                      dtype=cond.dtype)
        guided = guidance is not None and guidance_scale > 0
        for t in sched.timesteps:
            tt = torch.full((x.shape[0],), int(t), device=x.device, dtype=torch.long)
            with torch.no_grad():
                out = self.denoiser(x, tt, cond)
            if guided:
                ab = self._alpha_bar(tt, x)
                with torch.enable_grad():
                    x0 = self._x0_from_output(out, x, ab).detach().requires_grad_(True)
                    s_new = apply_correction_torch(state.to(x), self.denormalize(x0), self.lower, self.upper)
                    logp = torch.log(guidance(p_vt, s_new).clamp_min(1e-6)).sum()
                    grad, = torch.autograd.grad(logp, x0)
                out = self._output_from_x0(x0.detach() + guidance_scale * grad, x, ab)
            kw = {"eta": eta} if sampler == "ddim" else {}
            x = sched.step(out, t, x, generator=generator, **kw).prev_sample
        delta = self.denormalize(x).detach()
        return delta.reshape(B, num_samples, CORRECTION_DIM) if num_samples > 1 else delta

    def refine(self, p_vt: torch.Tensor, state: torch.Tensor, **sample_kw) -> tuple[torch.Tensor, torch.Tensor]:
        """One adaptation step: -> (s^f (+) Δs (B, 29), Δs (B, 28)); keywords go to `sample` (num_samples=1)."""
        delta = self.sample(p_vt, state, **sample_kw)
        return apply_correction_torch(state.to(delta), delta, self.lower, self.upper), delta


def make_success_prob(classifier: nn.Module, hand_cloud_fn: Callable[[torch.Tensor], torch.Tensor]
                      ) -> SuccessProb:
    """Wraps a trained classifier as ``success_prob(p_vt, state) -> (B,)`` for the adapter's loss / guidance.

    The classifier is frozen (eval mode, no parameter gradients) but stays differentiable w.r.t. its inputs;
    ``hand_cloud_fn(state (B, 29)) -> (B, M, 4)`` recomputes the hand cloud at the new state (e.g. with
    `TorchHandKinematics.surface_points`) so gradients reach the state through the hand geometry too.
    """
    classifier.eval()
    for prm in classifier.parameters():
        prm.requires_grad_(False)

    def success_prob(p_vt: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        hand = hand_cloud_fn(state) if getattr(classifier, "use_hand", True) else None
        return torch.sigmoid(classifier(p_vt, hand, state))

    return success_prob
