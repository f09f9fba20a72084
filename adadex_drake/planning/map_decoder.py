"""A grasp read off a contact map: one contact point per labelled pad, then the hand placed on them by IK.

A contact map M labels each cloud point with a pad id (0 = no contact, 1..5 fingers FF MF RF LF TH,
6 palm; `hand.spec`). `ContactMapDecoder.targets` turns M into one target per pad: the cloud point nearest
the centroid of the pad's region (regions of fewer than `min_region_points` points are noise and ignored),
so the target lies on the observed surface. `ContactMapDecoder.decode` then solves `planning.contact_ik`
from a guess (its palm rotation the template, its joints the nominal, with `root_position_weight` its palm
position pulled to), so the map decides *where* the pads touch and the guess *how* the hand is shaped
around them. The result is the pre-squeeze grasp state, as
the heuristic proposer's.

`map_around_grasp` is the map conditioned on a coarse grasp: each pad's region is the points within
`radius` of that pad in the coarse grasp, weighted by a per-point pad probability (a contact-map model's
softmax), so one draw gives one region per pad and the map is unimodal.

All positions in one frame (W or C), metres.
"""

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from adadex_drake.hand.spec import NUM_PADS
from adadex_drake.hand.state import HandState
from adadex_drake.planning.contact_ik import ContactIK, ContactIKConfig

__all__ = ["ContactMapDecoder", "MapDecoderConfig", "map_around_grasp"]


@dataclass
class MapDecoderConfig:
    """Settings of `ContactMapDecoder` (m)."""

    #: fewest points a pad's region needs to count as touched.
    min_region_points: int = 3
    #: the palm (pad 6) is a target too when the map labels it (False: only fingertips and thumb).
    use_palm: bool = False
    #: per m^2: the IK's pull of the palm position towards the guess's (`ContactIK.solve`); 0: the palm is free
    #: (the deployed coarse grasps: the pose generator's palm is no better than the mean pose, docs/first_grasp.md).
    root_position_weight: float = 0.0
    ik: ContactIKConfig = field(default_factory=ContactIKConfig)

    def validate(self) -> "MapDecoderConfig":
        if self.min_region_points < 1:
            raise ValueError(f"MapDecoderConfig.min_region_points must be >= 1, got {self.min_region_points}")
        if not (np.isfinite(self.root_position_weight) and self.root_position_weight >= 0):
            raise ValueError(f"MapDecoderConfig.root_position_weight must be finite and >= 0, got "
                             f"{self.root_position_weight}")
        self.ik.validate()
        return self


class ContactMapDecoder:
    """Contact map + guess -> grasp state; see the module docstring.

    Args:
      config: `MapDecoderConfig` (defaults if None).
    """

    def __init__(self, config: MapDecoderConfig | None = None):
        self.config = (config or MapDecoderConfig()).validate()
        self.ik = ContactIK(config=self.config.ik)

    def targets(self, cloud: np.ndarray, labels: np.ndarray) -> dict[int, np.ndarray]:
        """pad id -> its target point (3,): the cloud point nearest its region's centroid."""
        cloud = np.asarray(cloud, dtype=float)[:, :3]
        labels = np.asarray(labels).reshape(-1)
        if labels.shape[0] != cloud.shape[0]:
            raise ValueError(f"ContactMapDecoder: {labels.shape[0]} labels for {cloud.shape[0]} cloud points")
        tree = cKDTree(cloud)
        last = NUM_PADS if self.config.use_palm else NUM_PADS - 1
        out = {}
        for k in range(1, last + 1):
            sel = labels == k
            if sel.sum() >= self.config.min_region_points:
                out[k] = cloud[tree.query(cloud[sel].mean(axis=0))[1]]
        return out

    def decode(self, cloud: np.ndarray, labels: np.ndarray, guess: HandState) -> HandState:
        """The grasp with each labelled pad on its target, shaped like `guess` (same frame as `cloud`).

        Raises ValueError for a map that labels no pad, `ContactIKError` if no configuration reaches it.
        """
        targets = self.targets(cloud, labels)
        if not targets:
            raise ValueError("ContactMapDecoder: the contact map labels no pad region (every point 'no contact')")
        return self.place(targets, guess)

    def place(self, targets: dict[int, np.ndarray], guess: HandState) -> HandState:
        """The IK grasp with pad k on `targets[k]`, from and shaped like `guess` (its palm rotation the template;
        `ContactIKError` if no configuration reaches them)."""
        return self.ik.solve(targets, guess.X_AP().rotation(), guess,
                             root_position_weight=self.config.root_position_weight)


def map_around_grasp(cloud: np.ndarray, probabilities: np.ndarray, pad_positions: np.ndarray, *,
                     radius: float = 0.03, min_probability: float = 0.2, min_points: int = 3) -> np.ndarray:
    """A contact map (N,) with at most one region per pad, around a coarse grasp's pads.

    cloud: (N, 3); probabilities: (N, 7) per-point pad probabilities (column 0 = no contact);
    pad_positions: (6, 3) the coarse grasp's pad frame origins. Pad k's region: the points within `radius`
    of its pad whose probability of k is at least `min_probability` and the highest among the pads that
    reach the point; a pad with fewer than `min_points` such points is left free.
    """
    cloud = np.asarray(cloud, dtype=float)[:, :3]
    probs = np.asarray(probabilities, dtype=float)
    pads = np.asarray(pad_positions, dtype=float)
    if probs.shape != (len(cloud), NUM_PADS + 1) or pads.shape != (NUM_PADS, 3):
        raise ValueError(f"map_around_grasp: probabilities {probs.shape} and pad positions {pads.shape} for "
                         f"{len(cloud)} points (want (N, {NUM_PADS + 1}) and ({NUM_PADS}, 3))")
    d = np.linalg.norm(cloud[:, None, :] - pads[None, :, :], axis=2)  # (N, 6)
    score = np.where((d <= radius) & (probs[:, 1:] >= min_probability), probs[:, 1:], -1.0)
    best = np.argmax(score, axis=1)
    labels = np.where(score[np.arange(len(cloud)), best] >= 0.0, best + 1, 0)
    for k in range(1, NUM_PADS + 1):
        if 0 < (labels == k).sum() < min_points:
            labels[labels == k] = 0
    return labels.astype(np.int64)
