"""A grasp read off a contact map: one contact point per labelled pad, then the hand placed on them by IK.

A contact map M labels each cloud point with a pad id (0 = no contact, 1..5 fingers FF MF RF LF TH,
6 palm; `hand.spec`). `ContactMapDecoder.targets` turns M into one target per pad: the cloud point nearest
the centroid of the pad's region (regions of fewer than `min_region_points` points are noise and ignored),
so the target lies on the observed surface. `ContactMapDecoder.decode` then solves `planning.contact_ik`
from a start (its palm rotation the template, its joints the nominal, with `root_position_weight` its palm
position pulled to), so the map decides *where* the pads touch and the start *how* the hand is shaped
around them. The start is the heuristic's top-down thumb-opposition template across the map's thumb and
finger targets when the map has both (`opposition_start`, default "prefer"), else the caller's guess;
optionally the pads face the cloud's surface (`normal_tolerance`) and several starts around the guess are
decoded and ranked by the synthesis energy (`restarts`; both off by default, docs/first_grasp.md). The
result is the pre-squeeze grasp state, as the heuristic proposer's.

`map_around_grasp` is the map conditioned on a coarse grasp: each pad's region is the points within
`radius` of that pad in the coarse grasp, weighted by a per-point pad probability (a contact-map model's
softmax), so one draw gives one region per pad and the map is unimodal.

All positions in one frame (W or C), metres.
"""

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from adadex_drake.hand.spec import NUM_JOINTS, NUM_PADS
from adadex_drake.hand.state import HandState
from adadex_drake.planning.cloud_sdf import CloudSDF
from adadex_drake.planning.contact_ik import ContactIK, ContactIKConfig, ContactIKError
from adadex_drake.planning.heuristic_proposer import opposition_preshape, top_down_start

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
    #: rad: each target pad faces the surface, its outward normal within this angle of the opposite of the
    #: cloud's outward normal at its target (from the `normal_neighbours` nearest points); 0: no normal
    #: constraint (the pads' positions only).
    normal_tolerance: float = 0.0
    normal_neighbours: int = 16
    #: starts drawn around the guess besides the guess itself (0: the guess only). Each is decoded by IK and
    #: the decode of lowest synthesis energy is kept (`data.synthesis.GraspEnergy` on the cloud's
    #: `CloudSDF`, the map's pads the contact pads: pad gaps, force closure, pads facing the surface,
    #: penetration of the surface and of the cloud's points, self-penetration, joint limits, the table).
    restarts: int = 0
    #: spread of the restarts around the guess: palm position (m), palm rotation (rad), joints (rad);
    #: drawn from a generator seeded with `seed`, so a decode is a function of its inputs.
    restart_position_std: float = 0.01
    restart_rotation_std: float = 0.1
    restart_joint_std: float = 0.1
    seed: int = 0
    #: "prefer" (default): when the map has the thumb and a finger (index, middle or ring), the contacts are
    #: placed from the heuristic's top-down thumb-opposition template across them (the palm facing down, the
    #: fingers along the thumb-to-fingers direction, the opposition pre-shape) instead of from the guess,
    #: whenever that IK is reachable (the guess otherwise); "rank": both decodes, the one of lower synthesis
    #: energy kept; "guess": the guess only. The decoder's oracle over seven development runs: 78% of 183 maps of
    #: synthesized grasps and 88% of 88 of the heuristic's lift, against 74% and 76% from the guess and the
    #: heuristic's 76% on the same scenes (docs/first_grasp.md). The frame's +z must be up (W, or the records' C).
    opposition_start: str = "prefer"
    ik: ContactIKConfig = field(default_factory=ContactIKConfig)

    def validate(self) -> "MapDecoderConfig":
        if self.min_region_points < 1:
            raise ValueError(f"MapDecoderConfig.min_region_points must be >= 1, got {self.min_region_points}")
        if not (np.isfinite(self.root_position_weight) and self.root_position_weight >= 0):
            raise ValueError(f"MapDecoderConfig.root_position_weight must be finite and >= 0, got "
                             f"{self.root_position_weight}")
        if not 0.0 <= self.normal_tolerance <= np.pi:
            raise ValueError(f"MapDecoderConfig.normal_tolerance must lie in [0, pi], got {self.normal_tolerance}")
        if self.restarts < 0:
            raise ValueError(f"MapDecoderConfig.restarts must be >= 0, got {self.restarts}")
        for name in ("restart_position_std", "restart_rotation_std", "restart_joint_std"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"MapDecoderConfig.{name} must be finite and >= 0, got {v}")
        if self.opposition_start not in ("prefer", "rank", "guess"):
            raise ValueError(f"MapDecoderConfig.opposition_start must be prefer, rank or guess, got "
                             f"{self.opposition_start!r}")
        if self.normal_neighbours < 3:
            raise ValueError(f"MapDecoderConfig.normal_neighbours must be >= 3, got {self.normal_neighbours}")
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
        self._opposition_j = opposition_preshape(self.ik.spec)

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

    def decode(self, cloud: np.ndarray, labels: np.ndarray, guess: HandState, *,
               table_z: float | None = None) -> HandState:
        """The grasp with each labelled pad on its target, shaped like the start (`place`; same frame as `cloud`).

        table_z: the table plane's height in that frame (m), for the energy ranking of `restarts` and of
        `opposition_start: rank` (None: no table term).
        Raises ValueError for a map that labels no pad, `ContactIKError` if no configuration reaches it.
        """
        targets = self.targets(cloud, labels)
        if not targets:
            raise ValueError("ContactMapDecoder: the contact map labels no pad region (every point 'no contact')")
        return self.place(targets, guess, cloud=cloud, table_z=table_z)

    def place(self, targets: dict[int, np.ndarray], guess: HandState, *, cloud: np.ndarray | None = None,
              table_z: float | None = None) -> HandState:
        """The IK grasp with pad k on `targets[k]`, from and shaped like `guess` (its palm rotation the template;
        `ContactIKError` if no configuration reaches them; with `opposition_start` from the heuristic's
        template instead). With `normal_tolerance` the pads also face the surface of `cloud` (N, 3), and with
        `restarts` or `opposition_start: rank` the decode of lowest energy on it is kept (the cloud is needed
        for these; table_z as in `decode`)."""
        cfg = self.config
        sdf = None
        if cfg.normal_tolerance > 0 or cfg.restarts > 0 or cfg.opposition_start == "rank":
            if cloud is None:
                raise ValueError("ContactMapDecoder.place: normal_tolerance, restarts and the ranked opposition start "
                                 "need the object cloud")
            sdf = CloudSDF(np.asarray(cloud, dtype=float)[:, :3], normal_neighbours=cfg.normal_neighbours)
        normals = self.surface_normals(sdf, targets) if cfg.normal_tolerance > 0 else None
        opposition = self.opposition_start_state(targets) if cfg.opposition_start != "guess" else None
        if opposition is not None and cfg.opposition_start == "prefer":
            try:
                return self._solve(targets, opposition, normals)
            except ContactIKError:
                opposition = None  # the template reaches no configuration: from the guess
        decoded, failure = [], None
        for start in self.restart_states(guess) + ([opposition] if opposition is not None else []):
            try:
                decoded.append(self._solve(targets, start, normals))
            except ContactIKError as e:
                failure = e
        if not decoded:
            raise failure
        if len(decoded) == 1:
            return decoded[0]
        energy, _ = self.energies(sdf, decoded, targets, table_z=table_z)
        return decoded[int(np.argmin(energy))]

    def opposition_start_state(self, targets: dict[int, np.ndarray]) -> HandState | None:
        """The heuristic's top-down thumb-opposition start across the targets (`top_down_start`): the fingers
        along the horizontal direction from the thumb's target to the mean of the index / middle / ring
        targets; None without the thumb, without one of those fingers, or when they are less than 1 cm apart
        horizontally."""
        fingers = [targets[k] for k in (1, 2, 3) if k in targets]
        if 5 not in targets or not fingers:
            return None
        far, near = np.mean(fingers, axis=0), np.asarray(targets[5], dtype=float)
        a = np.array([*(far - near)[:2], 0.0])
        if np.linalg.norm(a) < 0.01:
            return None
        a /= np.linalg.norm(a)
        return top_down_start(a, 0.5 * (far + near), float(0.5 * (far[2] + near[2])), self._opposition_j)[1]

    def restart_states(self, guess: HandState) -> list[HandState]:
        """The guess, then `restarts` draws around it (palm position, rotation and joints; see the config)."""
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        out = [guess]
        for _ in range(cfg.restarts):
            ds = np.concatenate([rng.normal(0.0, cfg.restart_position_std, 3),
                                 rng.normal(0.0, cfg.restart_rotation_std, 3),
                                 rng.normal(0.0, cfg.restart_joint_std, NUM_JOINTS)])
            out.append(guess.apply_correction(ds, self.ik.spec))
        return out

    def energies(self, sdf: CloudSDF, states: list[HandState], targets: dict[int, np.ndarray], *,
                 table_z: float | None = None) -> tuple[np.ndarray, dict]:
        """(energy (K,), unweighted terms name -> (K,)): the synthesis energy of each state on `sdf` (the
        cloud's `CloudSDF`) with the targets' pads as its contact pads (lower is better)."""
        import torch

        from adadex_drake.data.synthesis import GraspEnergy, SynthesisConfig
        from adadex_drake.hand.torch_kinematics import TorchHandKinematics
        kin = TorchHandKinematics(self.ik.spec, dtype=sdf.points.dtype)
        energy = GraspEnergy(kin, sdf, SynthesisConfig(), sdf.points, table_z)
        mask = np.zeros((len(states), NUM_PADS), dtype=bool)
        mask[:, [k - 1 for k in targets]] = True
        x = torch.as_tensor(np.stack([s.to_vector() for s in states]), dtype=sdf.points.dtype)
        with torch.no_grad():
            e, terms, _ = energy(x, torch.as_tensor(mask))
        return e.double().numpy(), {k: v.double().numpy() for k, v in terms.items()}

    @staticmethod
    def surface_normals(sdf: CloudSDF, targets: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """pad id -> the cloud's outward unit normal at its target: the `CloudSDF` normal (consistent over the
        surface, outward on the whole) of the cloud point nearest the target."""
        points = sdf.points.double().numpy()
        normals = sdf.normals.double().numpy()
        tree = cKDTree(points)
        return {k: normals[tree.query(p)[1]] for k, p in targets.items()}

    def _solve(self, targets, guess: HandState, normals) -> HandState:
        cfg = self.config
        return self.ik.solve(targets, guess.X_AP().rotation(), guess, root_position_weight=cfg.root_position_weight,
                             normals_W=normals, normal_tolerance=cfg.normal_tolerance or np.pi / 2)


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
