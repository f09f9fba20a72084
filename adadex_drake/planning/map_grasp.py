"""The first grasp from a contact map: contact hypotheses, each decoded by IK, ranked by the map.

The contact-map model gives every cloud point a probability of each pad touching it (N, 7; column 0 = no
contact). `MapGraspProposer.propose` turns it into ranked grasps:

1. candidates: the pose generator's coarse grasps, each decoded through the map around it
   (`map_decoder.map_around_grasp`, then `ContactMapDecoder`: its pads moved onto the regions the map
   gives them near where they were), and, with `hypotheses`, the thumb-opposition contact hypotheses on
   the cloud (`HeuristicGraspProposer.hypotheses`: index / middle / ring against the thumb across several
   horizontal directions, the whole object or, with `outer_wall`, the outermost wall of an open object
   with the thumb inside: a bowl's rim, a ring's tube), each placed by the same IK;
2. each decoded grasp is scored by the map: the sum over its contact pads k of log p_k at the cloud point
   nearest the pad (how strongly the model says "pad k touches here");
3. the grasps come out best first (`ranking: map`), in the order they were made (`ranking: order`), or
   the hypotheses first in their order (`ranking: hypotheses first`: the narrowest-direction one leads).

With `refine_hypotheses` each hypothesis's grasp is also decoded through the map around it (the map
conditioned on a geometric proposal: the model moves the contacts it places near the proposal's pads).

All in the world frame W (m). The grasps are pre-squeeze states (the sequencer adds the squeeze).
"""

# No `from __future__ import annotations`: MapGraspConfig is loaded with yaml_load_typed.
from dataclasses import dataclass, field
from typing import List

import numpy as np
from scipy.spatial import cKDTree

from adadex_drake.hand.spec import NUM_PADS
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.planning.contact_ik import ContactIKError
from adadex_drake.planning.heuristic_proposer import (
    GRASP_CENTRES,
    GraspProposalError,
    HeuristicConfig,
    HeuristicGraspProposer,
)
from adadex_drake.planning.map_decoder import ContactMapDecoder, MapDecoderConfig, map_around_grasp

__all__ = ["MapGraspConfig", "MapGraspProposal", "MapGraspProposer"]

RANKINGS = ("map", "order", "hypotheses first")
_LOG_FLOOR = 1e-3  # probabilities below this count as this in the score (log 1e-3 = -6.9 per pad)


def _default_yaws() -> List[float]:
    return [0.0, 45.0, 90.0, 135.0]


@dataclass
class MapGraspConfig:
    """Settings of `MapGraspProposer` (m, degrees)."""

    #: a coarse grasp's pad k claims the points within this distance whose probability of k is at least
    #: `min_probability` (`map_around_grasp`).
    region_radius: float = 0.03
    min_probability: float = 0.2
    #: add the thumb-opposition contact hypotheses on the cloud as candidates.
    hypotheses: bool = True
    #: their horizontal directions, degrees from the cloud's narrowest one; both thumb sides of each.
    yaw_offsets_deg: List[float] = field(default_factory=_default_yaws)
    #: within each direction, the mirrored hypothesis (the thumb on the side away from the cameras, the
    #: fingers on the seen side) before the other one (a development option, docs/closed_loop.md).
    mirrored_first: bool = False
    #: where the hypotheses' grasp lines cross the object: `HeuristicConfig.centre` ("mean" or "column
    #: volume": the height map's centroid where it is 1 cm or more from the mean, a tool's heavy head; on
    #: development scenes +4 -1 of 140 registry trials, every one a tool, and no change on 80 real-mesh
    #: ones, docs/first_grasp.md). The heuristic baseline keeps the mean.
    hypothesis_centre: str = "column volume"
    #: add the outer-wall pinches (`HeuristicGraspProposer.hypotheses(outer_wall=True)`): the thumb inside
    #: an opening (a bowl's rim, a ring's hole), at `wall_height_fraction` below the top.
    outer_wall: bool = True
    wall_height_fraction: float = 0.15
    #: objects wider than this across the narrowest direction (m; the first hypothesis's thumb-to-middle
    #: distance) are pinched at a wall first, where they have one: the hand wraps narrower ones whole.
    max_wrap_width: float = 0.095
    #: each hypothesis's grasp is then a coarse grasp too: decoded through the map around it.
    refine_hypotheses: bool = False
    #: "map": best map score first; "order": as made (coarse grasps first, then the hypotheses);
    #: "hypotheses first": the hypotheses in their order, then the coarse grasps.
    #: The default is "hypotheses first": on development scenes the map's score chose worse grasps than the
    #: hypotheses' fixed order (docs/first_grasp.md), so the ranking by the map is an ablation.
    ranking: str = "hypotheses first"
    decoder: MapDecoderConfig = field(default_factory=MapDecoderConfig)

    def validate(self) -> "MapGraspConfig":
        if not (0 < self.wall_height_fraction < 1 and self.max_wrap_width > 0):
            raise ValueError(f"MapGraspConfig: wall_height_fraction must be in (0, 1) and max_wrap_width > 0, got "
                             f"{self.wall_height_fraction}, {self.max_wrap_width}")
        if not (self.region_radius > 0 and 0 <= self.min_probability <= 1):
            raise ValueError(f"MapGraspConfig: region_radius must be > 0 and min_probability in [0, 1], got "
                             f"{self.region_radius}, {self.min_probability}")
        if self.hypothesis_centre not in GRASP_CENTRES:
            raise ValueError(f"MapGraspConfig.hypothesis_centre must be one of {GRASP_CENTRES}, got "
                             f"{self.hypothesis_centre!r}")
        if self.ranking not in RANKINGS:
            raise ValueError(f"MapGraspConfig.ranking must be one of {RANKINGS}, got {self.ranking!r}")
        self.decoder.validate()
        return self


@dataclass(frozen=True)
class MapGraspProposal:
    """Ranked grasps, best first. states_W: (K, 29); scores: (K,) map scores; sources: (K,) how each was
    made; labels: (N,) the best grasp's contact map on the cloud (pad ids); failures: why candidates were
    dropped (IK failures), one line each. K = 0 when no candidate could be decoded."""

    states_W: np.ndarray
    scores: np.ndarray
    sources: tuple
    labels: np.ndarray
    failures: tuple = ()


class MapGraspProposer:
    """Contact-map probabilities + coarse grasps -> ranked grasps; see the module docstring.

    Args:
      table_top_z: the table plane's height in W (m), for the hypotheses' grasp height.
      config: `MapGraspConfig` (defaults if None), validated here.
    """

    def __init__(self, *, table_top_z: float, config: MapGraspConfig | None = None):
        self.config = (config or MapGraspConfig()).validate()
        self.decoder = ContactMapDecoder(self.config.decoder)
        self.hypotheses = HeuristicGraspProposer(  # one kinematic plant
            table_top_z=table_top_z, config=HeuristicConfig(centre=self.config.hypothesis_centre), ik=self.decoder.ik)
        self.kin = self.decoder.ik.kin

    def pad_positions(self, s: HandState) -> np.ndarray:
        """(6, 3) pad frame origins in W at s."""
        self.kin.set_state(s)
        return self.kin.pad_positions()

    def conditioned_map(self, xyz_W: np.ndarray, probabilities: np.ndarray, s: HandState) -> np.ndarray:
        """The contact map (N,) around grasp s: one region per pad (`map_around_grasp`)."""
        cfg = self.config
        return map_around_grasp(xyz_W, probabilities, self.pad_positions(s), radius=cfg.region_radius,
                                min_probability=cfg.min_probability)

    def score(self, tree: cKDTree, probabilities: np.ndarray, s: HandState, pads) -> float:
        """Sum over `pads` of log p_k at the cloud point nearest pad k of s."""
        pos = self.pad_positions(s)
        idx = tree.query(pos)[1]
        return float(sum(np.log(max(float(probabilities[idx[k - 1], k]), _LOG_FLOOR)) for k in pads))

    def ordered_hypotheses(self, xyz_W: np.ndarray) -> list:
        """The contact hypotheses in their fixed order (`ContactHypothesis` list; GraspProposalError for a
        cloud they cannot use): the whole-object ones (the config's directions, both thumb sides), and with
        `outer_wall` the pinches of the outermost walls that have an opening behind them (mirrored sides
        first: on development scenes they lifted 29 of 32 times against 15, docs/first_grasp.md). The
        pinches lead when the whole-object grasp is wider than `max_wrap_width`."""
        cfg = self.config
        yaws = tuple(np.deg2rad(cfg.yaw_offsets_deg))
        whole = self.hypotheses.hypotheses(xyz_W, yaw_offsets=yaws, both_sides=True)
        if cfg.mirrored_first:  # the pairs (a direction, its mirror) swapped
            whole = [h for i in range(0, len(whole) - 1, 2) for h in (whole[i + 1], whole[i])]
        if not cfg.outer_wall:
            return whole
        walls = [h for h in self.hypotheses.hypotheses(xyz_W, yaw_offsets=yaws, both_sides=True, outer_wall=True,
                                                       height_fractions=(cfg.wall_height_fraction,))
                 if h.label.endswith("outer wall")]
        walls.sort(key=lambda h: "mirrored" not in h.label)  # stable: the directions' order within each side
        t = whole[0].targets
        too_wide = np.linalg.norm(np.asarray(t[2]) - np.asarray(t[5])) > cfg.max_wrap_width
        return walls + whole if too_wide else whole + walls

    def propose(self, xyz_W: np.ndarray, probabilities: np.ndarray, coarse_W: np.ndarray) -> MapGraspProposal:
        """Ranked grasps for a cloud (N, 3), its pad probabilities (N, 7) and coarse grasps (K, 29), all in W.

        Raises ValueError for inputs of the wrong shapes or non-finite values.
        """
        xyz = np.asarray(xyz_W, dtype=float)
        probs = np.asarray(probabilities, dtype=float)
        coarse = np.asarray(coarse_W, dtype=float).reshape(-1, STATE_DIM)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 16:
            raise ValueError(f"MapGraspProposer: need an (N >= 16, 3) cloud, got {xyz.shape}")
        if probs.shape != (len(xyz), NUM_PADS + 1):
            raise ValueError(f"MapGraspProposer: probabilities {probs.shape} for {len(xyz)} points "
                             f"(want (N, {NUM_PADS + 1}); a 'w/o contact ID' map model has no pad ids)")
        if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(probs)) and np.all(np.isfinite(coarse))):
            raise ValueError("MapGraspProposer: non-finite cloud, probabilities or coarse grasps")
        cfg = self.config
        tree = cKDTree(xyz)
        states, scores, sources, failures, is_hypothesis = [], [], [], [], []

        def add(g, targets, source, hypothesis):
            states.append(g)
            scores.append(self.score(tree, probs, g, targets))
            sources.append(source)
            is_hypothesis.append(hypothesis)

        def decode(s: HandState, name: str):
            """s's grasp through the map around it, or None (the failure recorded)."""
            labels = self.conditioned_map(xyz, probs, s)
            try:
                targets = self.decoder.targets(xyz, labels)
                if not targets:
                    raise ValueError("the map around it labels no pad")
                return self.decoder.place(targets, s, cloud=xyz, table_z=self.hypotheses.table_top_z), targets
            except (ValueError, ContactIKError) as e:
                failures.append(f"{name}: {e}")
                return None

        for i, v in enumerate(coarse):
            out = decode(HandState.from_vector(v), f"coarse grasp {i}")
            if out is not None:
                add(*out, f"coarse grasp {i}, decoded", False)
        if cfg.hypotheses:
            try:
                hyps = self.ordered_hypotheses(xyz)
            except GraspProposalError as e:
                hyps = []
                failures.append(f"hypotheses: {e}")
            for h in hyps:
                try:
                    g = self.hypotheses.solve(h)
                except GraspProposalError as e:
                    failures.append(f"hypothesis {h.label}: {e}")
                    continue
                out = decode(g, f"hypothesis {h.label}") if cfg.refine_hypotheses else None
                if out is not None:
                    add(*out, f"hypothesis {h.label}, decoded", True)
                else:
                    add(g, h.targets, f"hypothesis {h.label}", True)
        if not states:
            return MapGraspProposal(np.zeros((0, STATE_DIM)), np.zeros(0), (), np.zeros(len(xyz), np.int64),
                                    tuple(failures))
        scores = np.asarray(scores)
        if cfg.ranking == "map":
            order = np.argsort(-scores, kind="stable")
        elif cfg.ranking == "order":
            order = np.arange(len(states))
        else:
            order = np.argsort(~np.asarray(is_hypothesis), kind="stable")
        best = states[order[0]]
        return MapGraspProposal(states_W=np.stack([states[i].to_vector() for i in order]), scores=scores[order],
                                sources=tuple(sources[i] for i in order),
                                labels=self.conditioned_map(xyz, probs, best), failures=tuple(failures))
