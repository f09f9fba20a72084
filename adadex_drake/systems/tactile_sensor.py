"""Simulated tactile pads on the hand: per-pad normal force, intensity, contact point and patch.

The hand has six pads (`adadex_drake.hand.spec`, pad ids 1..6 = ff, mf, rf, lf, th, palm); a pad is *all*
collision geometry of one link (the five distal links and the palm). Every output below is indexed by pad
in that order, pad id k at index k - 1, the same order as the paper's intensity vector c.

:func:`read_tactile` is the whole computation as a pure function of a ``ContactResults``; the
:class:`TactileSensor` LeafSystem samples it periodically into discrete state (zero-order hold).

What a pad measures (both contact models):

- Only contact between a pad's link and something *not in the hand* counts. Hand-hand contact (e.g. the
  thumb tip against the index tip) and contact on hand links that are not pads (proximal and middle
  phalanges, the little-finger metacarpal) are ignored, as a fingertip/palm sensor array would.
- The force of one contact is the compressive component of the contact force along the contact normal,
  >= 0 (N). A pad's force is the sum over its contacts: like a pressure-sensing skin it adds the loads
  of two objects pressing on it from different sides, where the normal component of the *net* force
  would let them cancel. With one contact per pad (the usual case) the two definitions coincide.
- The contact point is the force-weighted mean of the contacts' centres of pressure, in world.

Hydroelastic contact (``HydroelasticContactInfo``): ``F_Ac_W`` is the spatial force on the body of
geometry ``id_M`` at the surface centroid; face normals point out of N into M, so ``F_Ac_W.translational()
. n`` is the compressive normal force for either body. ``n`` is the pressure-and-area weighted mean face
normal. The pressure of each face is the field ``e_MN`` at the face centroid (exact for the integral of the
piecewise-linear field); the patch area is the surface's total area and the peak pressure the largest face
pressure.

Point contact (``PointPairContactInfo``): ``contact_force()`` is the force on body B at the contact point
and ``point_pair().nhat_BA_W`` points from B into A, so ``-f_B . nhat_BA_W`` is the compressive normal
force. Point contact has no patch: area and peak pressure read 0.

Deformable-body contacts (``ContactResults.deformable_contact_info``) are not read: the project has no
deformable objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import ContactResults, MultibodyPlant
from pydrake.systems.framework import LeafSystem

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.hand.model import HandModel
from adadex_drake.hand.spec import NUM_PADS

__all__ = [
    "TactileReading",
    "TactileSensor",
    "in_contact_from_force",
    "intensity_from_force",
    "pad_geometry_map",
    "read_tactile",
]

# Geometry -> pad map value for hand geometry that is not a pad (proximal/middle phalanges, metacarpal).
NOT_A_PAD = 0


def pad_geometry_map(plant: MultibodyPlant, hand: HandModel) -> dict:
    """Maps every collision GeometryId of the hand to its pad id (1..6), or 0 for non-pad hand links.

    The map must cover *all* hand geometry, not only the pads: a geometry absent from it is "not in the
    hand", and that is how :func:`read_tactile` tells hand-object contact from hand-hand contact.
    Compute it once (after ``plant.Finalize()``; the plant must be registered with a SceneGraph) and reuse
    it: no SceneGraph inspector lookups are needed per step.
    """
    if not plant.is_finalized():
        raise RuntimeError("pad_geometry_map: finalize the plant first")
    pad_of_body = {hand.pad_body(p.pad_id).index(): p.pad_id for p in hand.spec.pads}
    geometry_to_pad = {}
    for body_index in plant.GetBodyIndices(hand.instance):
        pad_id = pad_of_body.get(body_index, NOT_A_PAD)
        for geometry_id in plant.GetCollisionGeometriesForBody(plant.get_body(body_index)):
            geometry_to_pad[geometry_id] = pad_id
    for pad in hand.spec.pads:
        if not any(v == pad.pad_id for v in geometry_to_pad.values()):
            raise ValueError(f"pad {pad.pad_id} ({pad.name}) on link {pad.link!r} has no collision geometry")
    return geometry_to_pad


def intensity_from_force(force: np.ndarray, config: TactileConfig) -> np.ndarray:
    """The paper's intensity c = clip(force / saturation_force, 0, 1), elementwise (force in N)."""
    return np.clip(np.asarray(force, dtype=float) / config.saturation_force, 0.0, 1.0)


def in_contact_from_force(force: np.ndarray, config: TactileConfig) -> np.ndarray:
    """Boolean activity per pad: force > contact_threshold (strict, as the paper's "exceeds")."""
    return np.asarray(force, dtype=float) > config.contact_threshold


@dataclass(frozen=True)
class TactileReading:
    """One tactile sample of the six pads (pad id k at row k - 1). World frame W, SI units.

    Attributes:
      force: (6,) compressive normal force per pad, N (sum over the pad's contacts, >= 0).
      force_W: (6, 3) net contact force on each pad's link from non-hand bodies, in W, N (normal plus
        friction; not exported as a port, for diagnostics such as slip).
      intensity: (6,) clip(force / saturation_force, 0, 1).
      in_contact: (6,) bool, force > contact_threshold.
      contact_points_W: (6, 3) force-weighted centre of pressure p_WC of each pad's contacts, m; rows of
        pads that are not in contact are zeros (check ``in_contact``, never the point).
      patch_area: (6,) total hydroelastic contact area per pad, m^2 (0 under point contact).
      peak_pressure: (6,) largest face pressure over the pad's hydroelastic surfaces, Pa (0 under point
        contact).
    """

    force: np.ndarray
    force_W: np.ndarray
    intensity: np.ndarray
    in_contact: np.ndarray
    contact_points_W: np.ndarray
    patch_area: np.ndarray
    peak_pressure: np.ndarray

    @property
    def patch(self) -> np.ndarray:
        """(6, 2) [area m^2, peak pressure Pa] per pad, the layout of the ``tactile.patch`` port."""
        return np.stack([self.patch_area, self.peak_pressure], axis=1)

    @classmethod
    def zeros(cls) -> "TactileReading":
        """The reading of a hand that touches nothing."""
        z = np.zeros(NUM_PADS)
        return cls(force=z.copy(), force_W=np.zeros((NUM_PADS, 3)), intensity=z.copy(),
                   in_contact=np.zeros(NUM_PADS, dtype=bool), contact_points_W=np.zeros((NUM_PADS, 3)),
                   patch_area=z.copy(), peak_pressure=z.copy())


def _hydroelastic_surface_summary(surface) -> tuple[np.ndarray, np.ndarray, float]:
    """(mean normal n_W, centre of pressure p_WC, peak pressure Pa) of one contact surface.

    The loop over faces is the sensor's cost (~1 ms per 1.5k faces): it is why the sensor samples at
    `TactileConfig.period` rather than every physics step.
    """
    field = surface.tri_e_MN() if surface.is_triangle() else surface.poly_e_MN()
    n = surface.num_faces()
    pressures = np.empty(n)
    areas = np.empty(n)
    centroids = np.empty((n, 3))
    normals = np.empty((n, 3))
    for f in range(n):
        c = surface.centroid(f)
        centroids[f] = c
        pressures[f] = field.EvaluateCartesian(f, c)
        areas[f] = surface.area(f)
        normals[f] = surface.face_normal(f)
    # Pressure is >= 0 by construction; clip only round-off so it cannot flip a weight's sign.
    weights = np.clip(pressures, 0.0, None) * areas
    total = weights.sum()
    if total > 0.0:
        n_W = weights @ normals
        p_WC = weights @ centroids / total
    else:
        # A zero-pressure surface (touching, no overlap): fall back to plain area weighting.
        n_W = areas @ normals
        p_WC = np.asarray(surface.centroid(), dtype=float)
    norm = np.linalg.norm(n_W)
    if norm < 1e-12:
        # Normals cancel (e.g. a thin object pinched through): no meaningful normal direction; treat the
        # whole force as normal by returning a zero normal, handled by the caller.
        n_W = np.zeros(3)
    else:
        n_W = n_W / norm
    peak = float(pressures.max()) if n else 0.0
    return n_W, p_WC, max(peak, 0.0)


def read_tactile(plant: MultibodyPlant, hand_pads_by_geometry: dict, contact_results: ContactResults,
                 config: TactileConfig) -> TactileReading:
    """The tactile reading of the six pads from one ContactResults.

    Args:
      plant: the plant that produced ``contact_results`` (unused today beyond a sanity check; kept so
        the signature does not change if body-level lookups are ever needed).
      hand_pads_by_geometry: ``pad_geometry_map(plant, hand)``: every hand collision GeometryId -> pad id
        1..6, or 0 for hand geometry that is not a pad. Geometry not in the map is "not in the hand".
      contact_results: from ``plant.get_contact_results_output_port()``.
      config: thresholds and saturation.

    Returns:
      A :class:`TactileReading` (see there for units and frames). Works with hydroelastic, point and
      mixed (``hydroelastic_with_fallback``) contact results.
    """
    if contact_results.plant() is not None and contact_results.plant() is not plant:
        raise ValueError("read_tactile: contact_results come from a different MultibodyPlant than `plant`")
    force = np.zeros(NUM_PADS)
    force_W = np.zeros((NUM_PADS, 3))
    moment = np.zeros((NUM_PADS, 3))  # sum of normal force * contact point, for the weighted centroid
    area = np.zeros(NUM_PADS)
    peak = np.zeros(NUM_PADS)

    def pad_against_outside(id_a, id_b) -> tuple[int, bool] | None:
        """(pad id, pad is geometry a) if exactly one side is a pad and the other is not in the hand."""
        in_a, in_b = id_a in hand_pads_by_geometry, id_b in hand_pads_by_geometry
        if in_a == in_b:  # hand-hand, or no hand at all
            return None
        pad_id = hand_pads_by_geometry[id_a] if in_a else hand_pads_by_geometry[id_b]
        if pad_id == NOT_A_PAD:
            return None
        return pad_id, in_a

    for i in range(contact_results.num_hydroelastic_contacts()):
        info = contact_results.hydroelastic_contact_info(i)
        surface = info.contact_surface()
        hit = pad_against_outside(surface.id_M(), surface.id_N())
        if hit is None:
            continue
        pad_id, pad_is_m = hit
        F_M_W = np.asarray(info.F_Ac_W().translational())  # on the body of id_M
        n_W, p_WC, peak_pressure = _hydroelastic_surface_summary(surface)
        # Face normals point out of N into M: the force on M along n is compressive for both bodies.
        fn = float(F_M_W @ n_W) if n_W.any() else float(np.linalg.norm(F_M_W))
        fn = max(fn, 0.0)
        k = pad_id - 1
        force[k] += fn
        force_W[k] += F_M_W if pad_is_m else -F_M_W
        moment[k] += fn * p_WC
        area[k] += surface.total_area()
        peak[k] = max(peak[k], peak_pressure)

    for i in range(contact_results.num_point_pair_contacts()):
        info = contact_results.point_pair_contact_info(i)
        pair = info.point_pair()
        hit = pad_against_outside(pair.id_A, pair.id_B)
        if hit is None:
            continue
        pad_id, pad_is_a = hit
        f_B_W = np.asarray(info.contact_force())  # on body B
        # nhat_BA_W points from B into A; A pushes B along -nhat: -f_B . nhat is compressive.
        fn = max(float(-f_B_W @ np.asarray(pair.nhat_BA_W)), 0.0)
        k = pad_id - 1
        force[k] += fn
        force_W[k] += -f_B_W if pad_is_a else f_B_W
        moment[k] += fn * np.asarray(info.contact_point())

    in_contact = in_contact_from_force(force, config)
    points = np.zeros((NUM_PADS, 3))
    # in_contact implies force > threshold >= 0, so the division is safe.
    points[in_contact] = moment[in_contact] / force[in_contact, None]
    return TactileReading(force=force, force_W=force_W, intensity=intensity_from_force(force, config),
                          in_contact=in_contact, contact_points_W=points, patch_area=area, peak_pressure=peak)


class TactileSensor(LeafSystem):
    """Six simulated tactile pads (ff, mf, rf, lf, th fingertips and the palm), sampled periodically.

    .. pydrake_system::

        name: TactileSensor
        input_ports:
        - contact_results
        output_ports:
        - tactile.force
        - tactile.intensity
        - tactile.in_contact
        - tactile.contact_points_W
        - tactile.patch

    Ports (every output is in pad order, pad id k at index k - 1; see the module docstring for the
    physics):

    - ``contact_results``: AbstractValue ``ContactResults``; wire from
      ``plant.get_contact_results_output_port()``.
    - ``tactile.force``: (6,) compressive normal force per pad from non-hand bodies, N.
    - ``tactile.intensity``: (6,) clip(force / saturation_force, 0, 1).
    - ``tactile.in_contact``: (6,) 1.0 where force > contact_threshold, else 0.0.
    - ``tactile.contact_points_W``: (18,) = 6 x [x, y, z] force-weighted contact centroid of each pad in
      the world frame, m, pad-major (pad 1 at [0:3]); zeros for pads not in contact.
    - ``tactile.patch``: (12,) = 6 x [area m^2, peak pressure Pa], pad-major; zeros under point contact.

    Timing: the outputs are discrete state, updated every ``config.period`` seconds (first at t = 0
    through an initialization event) and zero-order held in between, like a real tactile array's frame
    rate. The computation (:func:`read_tactile`) loops over contact-surface faces in Python, so it is not
    evaluated on every physics step. With the plant's default sampled output ports, a sample at time t
    sees the contact results of the plant's last step.
    """

    def __init__(self, plant: MultibodyPlant, hand: HandModel, config: TactileConfig | None = None):
        """
        Args:
          plant: the finalized plant that holds ``hand`` (registered with a SceneGraph).
          hand: from ``AddShadowHand``.
          config: thresholds, saturation and sampling period (validated here).
        """
        super().__init__()
        config = config or TactileConfig()
        config.validate()
        if hand.plant is not plant:
            raise ValueError("TactileSensor: `hand` was added to a different plant")
        self._plant = plant
        self._config = config
        self._pads_by_geometry = pad_geometry_map(plant, hand)

        self._contact_results_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        z = np.zeros
        self._force_state = self.DeclareDiscreteState(z(NUM_PADS))
        self._intensity_state = self.DeclareDiscreteState(z(NUM_PADS))
        self._in_contact_state = self.DeclareDiscreteState(z(NUM_PADS))
        self._points_state = self.DeclareDiscreteState(z(3 * NUM_PADS))
        self._patch_state = self.DeclareDiscreteState(z(2 * NUM_PADS))
        self.DeclareInitializationDiscreteUpdateEvent(self._sample)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._sample)
        self._force_port = self.DeclareStateOutputPort("tactile.force", self._force_state)
        self._intensity_port = self.DeclareStateOutputPort("tactile.intensity", self._intensity_state)
        self._in_contact_port = self.DeclareStateOutputPort("tactile.in_contact", self._in_contact_state)
        self._points_port = self.DeclareStateOutputPort("tactile.contact_points_W", self._points_state)
        self._patch_port = self.DeclareStateOutputPort("tactile.patch", self._patch_state)

    # ---- accessors ----------------------------------------------------------------------------------
    @property
    def config(self) -> TactileConfig:
        return self._config

    @property
    def pads_by_geometry(self) -> dict:
        """The GeometryId -> pad id map (see :func:`pad_geometry_map`); a copy."""
        return dict(self._pads_by_geometry)

    def get_contact_results_input_port(self):
        """The ``contact_results`` input port (AbstractValue ContactResults)."""
        return self._contact_results_port

    def get_force_output_port(self):
        """The ``tactile.force`` output port, (6,) N."""
        return self._force_port

    def get_intensity_output_port(self):
        """The ``tactile.intensity`` output port, (6,) in [0, 1]."""
        return self._intensity_port

    def get_in_contact_output_port(self):
        """The ``tactile.in_contact`` output port, (6,) 0/1."""
        return self._in_contact_port

    def get_contact_points_output_port(self):
        """The ``tactile.contact_points_W`` output port, (18,) world-frame points, m."""
        return self._points_port

    def get_patch_output_port(self):
        """The ``tactile.patch`` output port, (12,) [area m^2, peak pressure Pa] per pad."""
        return self._patch_port

    def read(self, context) -> TactileReading:
        """A fresh (unsampled) reading from the ``contact_results`` input in ``context``."""
        port = self._contact_results_port
        if not port.HasValue(context):
            raise RuntimeError("TactileSensor: input port 'contact_results' is not connected; wire it from "
                               "plant.get_contact_results_output_port()")
        return read_tactile(self._plant, self._pads_by_geometry, port.Eval(context), self._config)

    # ---- events -------------------------------------------------------------------------------------
    def _sample(self, context, discrete_state) -> None:
        reading = self.read(context)
        discrete_state.set_value(self._force_state, reading.force)
        discrete_state.set_value(self._intensity_state, reading.intensity)
        discrete_state.set_value(self._in_contact_state, reading.in_contact.astype(float))
        discrete_state.set_value(self._points_state, reading.contact_points_W.reshape(-1))
        discrete_state.set_value(self._patch_state, reading.patch.reshape(-1))
