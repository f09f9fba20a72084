"""The grasp read off a contact map by fitting the hand to it (test-time optimisation), not by regression.

Given the object cloud (frame C, m), a contact map M (a pad id 0..6 per point, 0 = no contact; pad ids as
in `hand.spec`) and initial guesses of the hand state, `ContactMapFitter.fit` draws particles around each
guess and optimises them all at once with the synthesizer's annealed optimiser (`data.synthesis.anneal`) on

    E = w_map  sum over the map's pads of |p_pad - c_pad|               pad frame to its region's centroid (m)
      + w_free sum over the other pads of relu(free_clearance - gap)   pads the map leaves free stay off (m)
      + the synthesis energy with the map's pads as the contact pads (all in `data.synthesis.GraspEnergy`):
        pad-surface gap, force closure, pads facing the surface, penetration of the object (seen through
        `CloudSDF`) and of the cloud's points, self-penetration, joint limits, the table

and returns every particle ranked by its final energy, the grasp "the hand fitted to M" of GenDexGrasp and
ContactGen. The cloud is all it knows of the object (no mesh), as on a robot.
"""

# No `from __future__ import annotations`: ContactFitConfig is loaded with yaml_load_typed, which reads the
# dataclass field types at run time.
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from adadex_drake.data.synthesis import GraspEnergy, SynthesisConfig, anneal
from adadex_drake.hand.spec import NUM_PADS, HandSpec, shadow_hand_spec
from adadex_drake.hand.torch_kinematics import STATE_DIM, TorchHandKinematics
from adadex_drake.planning.cloud_sdf import CloudSDF, HullSDF

__all__ = ["ContactFitConfig", "ContactFitResult", "ContactMapFitter"]


def _fit_schedule() -> SynthesisConfig:
    """The synthesizer's energy weights with a shorter, cooler schedule: the guesses start near a grasp."""
    return SynthesisConfig(num_steps=120, step_size=0.003, step_size_final=0.0003, temperature=0.3,
                           temperature_final=0.01, noise_scale=0.2)


@dataclass
class ContactFitConfig:
    """Settings of `ContactMapFitter`. Units: m, rad; energies as in `SynthesisConfig`."""

    #: per metre from a map pad's frame origin to the centroid of the points labelled with its id: 300
    #: (1 cm = 3, as much as the force-closure term at its worst) brings a known grasp's pads back within
    #: 5 mm of their regions from a 3 cm, 0.1 rad start where 100 left one 3 cm off (tests/test_contact_fit).
    w_map: float = 300.0
    #: per metre a pad the map leaves free comes closer to the surface than `free_clearance`.
    w_free: float = 100.0
    free_clearance: float = 0.005
    #: particles drawn around each initial guess (the guess itself is the first).
    particles_per_guess: int = 8
    #: spread of the particles around a guess: palm position (m), palm rotation (rad), joints (rad).
    position_std: float = 0.02
    rotation_std: float = 0.2
    joint_std: float = 0.15
    #: fewest points a pad's region needs to count as touched (smaller regions are noise).
    min_region_points: int = 3
    #: the object's surface for the distance terms: "cloud" (`CloudSDF`, the point-set surface) or "hull"
    #: (`HullSDF`, its convex hull: cavities filled, grasps from outside).
    surface: str = "cloud"
    #: step schedule and the shared energy terms' weights.
    synthesis: SynthesisConfig = field(default_factory=_fit_schedule)

    def validate(self) -> "ContactFitConfig":
        for name in ("w_map", "w_free", "free_clearance", "position_std", "rotation_std", "joint_std"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ContactFitConfig.{name} must be finite and >= 0, got {v}")
        if self.particles_per_guess < 1 or self.min_region_points < 1:
            raise ValueError("ContactFitConfig: particles_per_guess and min_region_points must be >= 1")
        if self.surface not in ("cloud", "hull"):
            raise ValueError(f"ContactFitConfig.surface must be 'cloud' or 'hull', got {self.surface!r}")
        self.synthesis.validate()
        return self


@dataclass
class ContactFitResult:
    """Fitted grasps in the cloud's frame, best first.

    states: (K, 29) hand states; energy: (K,) final energies; terms: name -> (K,) unweighted terms
    (the synthesis terms plus "map" (m, summed over the map's pads) and "free" (m)); pads: (6,) bool, the
    pads the map asks to touch; centroids: (6, 3) their regions' centroids (NaN for free pads);
    guess: (K,) index of the initial guess each particle came from.
    """

    states: np.ndarray
    energy: np.ndarray
    terms: dict
    pads: np.ndarray
    centroids: np.ndarray
    guess: np.ndarray


class ContactMapFitter:
    """Fits hand states to a contact map on an object cloud; see the module docstring.

    Args:
      spec: the hand (default ShadowHand).
      config: `ContactFitConfig` (defaults if None), validated here.
    """

    def __init__(self, spec: Optional[HandSpec] = None, config: Optional[ContactFitConfig] = None):
        self.spec = spec or shadow_hand_spec()
        self.config = (config or ContactFitConfig()).validate()
        self.dtype = torch.float32
        self.kin = TorchHandKinematics(self.spec, dtype=self.dtype)

    def regions(self, cloud: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pads (6,) bool, centroids (6, 3)): the pads with at least `min_region_points` labelled points and
        their centroids (NaN for the others)."""
        labels = np.asarray(labels).reshape(-1)
        pads = np.zeros(NUM_PADS, dtype=bool)
        centroids = np.full((NUM_PADS, 3), np.nan)
        for k in range(1, NUM_PADS + 1):
            sel = labels == k
            if sel.sum() >= self.config.min_region_points:
                pads[k - 1] = True
                centroids[k - 1] = cloud[sel].mean(axis=0)
        return pads, centroids

    def particles(self, guesses: np.ndarray, gen: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(states (G * P, 29), guess index (G * P,)): each guess, then P - 1 draws around it."""
        cfg = self.config
        guesses = np.atleast_2d(np.asarray(guesses, dtype=np.float64))
        P = cfg.particles_per_guess
        out = np.repeat(guesses, P, axis=0)
        idx = np.repeat(np.arange(len(guesses)), P)
        noise = torch.randn(len(out), 3 + 3 + (STATE_DIM - 7), generator=gen, dtype=torch.float64).numpy()
        noise[::P] = 0.0  # the guess itself, unperturbed
        out[:, :3] += cfg.position_std * noise[:, :3]
        q_xyzw = out[:, [4, 5, 6, 3]]
        q = (Rotation.from_rotvec(cfg.rotation_std * noise[:, 3:6]) * Rotation.from_quat(q_xyzw)).as_quat()
        out[:, 3:7] = q[:, [3, 0, 1, 2]]
        out[:, 7:] = np.clip(out[:, 7:] + cfg.joint_std * noise[:, 6:], self.spec.lower_limits(),
                             self.spec.upper_limits())
        return out, idx

    def fit(self, cloud: np.ndarray, labels: np.ndarray, guesses: np.ndarray, *, table_z: Optional[float] = None,
            seed: int = 0) -> ContactFitResult:
        """Fits particles around `guesses` (G, 29) to the map `labels` (N,) on `cloud` (N, 3), frame C.

        table_z: the table plane's height in C (m), or None. Raises ValueError for a bad cloud, a map of
        another size, or a map that asks no pad to touch.
        """
        cloud = np.asarray(cloud, dtype=np.float64)[:, :3]
        labels = np.asarray(labels).reshape(-1)
        if labels.shape[0] != cloud.shape[0]:
            raise ValueError(f"ContactMapFitter: {labels.shape[0]} labels for {cloud.shape[0]} cloud points")
        pads, centroids = self.regions(cloud, labels)
        if not pads.any():
            raise ValueError("ContactMapFitter: the contact map labels no pad region (every point 'no contact')")
        gen = torch.Generator().manual_seed(int(seed))
        sdf = CloudSDF(cloud, dtype=self.dtype) if self.config.surface == "cloud" else HullSDF(cloud, dtype=self.dtype)
        scfg = self.config.synthesis
        cfg = self.config
        target = torch.as_tensor(np.nan_to_num(centroids), dtype=self.dtype)
        energy = GraspEnergy(self.kin, sdf, scfg, sdf.points, table_z, pad_targets=target, w_map=cfg.w_map,
                             w_free=cfg.w_free, free_clearance=cfg.free_clearance)
        start, guess = self.particles(guesses, gen)
        mask = torch.as_tensor(np.broadcast_to(pads, (len(start), NUM_PADS)).copy())
        state = torch.as_tensor(start, dtype=self.dtype)
        state, _ = anneal(state, lambda s: energy(s, mask), scfg, self.spec, gen,
                          keep_above_table=table_z is not None)
        with torch.no_grad():
            e, terms, _ = energy(state, mask)
        order = np.argsort(e.numpy(), kind="stable")
        terms = {k: v.numpy()[order] for k, v in terms.items()}
        states = state.double().numpy()[order]
        states[:, 3:7] /= np.linalg.norm(states[:, 3:7], axis=1, keepdims=True)
        return ContactFitResult(states=states, energy=e.numpy()[order], terms=terms, pads=pads,
                                centroids=centroids, guess=guess[order])
