"""What the fingertips' hydroelastic resolution costs in tactile fidelity and time (issue 18).

    python benchmarks/tactile_resolution.py [--hints 0.002,0.004,0.008,0.016] [--seconds 0.5]

Scene: the palm-down hand with the index finger flexed 0.5 rad over a rigid box whose top is 0.5 mm into
the fingertip; the MCP target then goes 0.15 rad further (about 7 N). For each resolution hint of the
five distal links (the tactile pads; the other links keep the shipped 5 mm) it builds the plant, runs
`--seconds` of simulated time on one thread and prints the index pad's force (N), patch area (mm^2),
peak pressure (kPa), the contact surface's face count and the wall time per simulated second, and the
force and area error against the finest hint (the reference). The shipped hint is 4 mm.
"""

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import AddContactMaterial, AddRigidHydroelasticProperties, Box, ProximityProperties
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.hand.model import AddShadowHand, ApplyHandCollisionFilters
from adadex_drake.hand.sdf import generate_hand_sdf
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.systems.tactile_sensor import TactileSensor

FF, FFJ3 = 1, 1  # the index pad's id and its MCP flexion's index among the 22 joints
R_WP_DOWN = RotationMatrix.MakeXRotation(np.pi / 2)  # palm normal onto -z_W, fingers along -y_W


def spec_with_pad_hint(hint: float):
    spec = shadow_hand_spec()
    pad_links = {pad.link for pad in spec.pads if pad.name != "palm"}
    links = tuple(dataclasses.replace(link, resolution_hint=hint) if link.name in pad_links else link
                  for link in spec.links)
    return dataclasses.replace(spec, links=links)


def press(hint: float, seconds: float) -> dict:
    spec = spec_with_pad_hint(hint)
    sdf = Path(tempfile.mkdtemp()) / "hand.sdf"
    sdf.write_text(generate_hand_sdf(spec))
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=0.005, discrete_contact_approximation="lagged", contact_model="hydroelastic_with_fallback"),
        builder)
    hand = AddShadowHand(plant, spec=spec, sdf_path=sdf)
    ApplyHandCollisionFilters(hand, scene_graph)

    # The box must be registered before Finalize, so the tip's position comes from a kinematic copy.
    j = np.zeros(22)
    j[FFJ3] = 0.5
    s = HandState.from_pose(RigidTransform(R_WP_DOWN, [0, 0, 0.2]), j)
    probe = _tip_bottom(spec, s)
    size = (0.06, 0.06, 0.05)
    props = ProximityProperties()
    AddRigidHydroelasticProperties(0.01, props)
    AddContactMaterial(dissipation=10.0, point_stiffness=1e6, friction=CoulombFriction(1.0, 1.0), properties=props)
    top = probe[2] + 0.0005
    plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform([probe[0], probe[1], top - size[2] / 2]),
                                    Box(*size), "box", props)
    plant.Finalize()
    sensor = builder.AddSystem(TactileSensor(plant, hand, TactileConfig()))
    builder.Connect(plant.get_contact_results_output_port(), sensor.get_contact_results_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    hand.set_hand_state(plant_context, s)
    j_press = j.copy()
    j_press[FFJ3] += 0.15
    target = HandState(s.p, s.q, j_press)
    coords = hand.hand_coordinates_from_state(target, hand.root_chart(plant_context))
    plant.get_desired_state_input_port(hand.instance).FixValue(
        plant_context, np.concatenate([coords[hand.actuator_joint_order()], np.zeros(len(coords))]))
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    t0 = time.perf_counter()
    simulator.AdvanceTo(seconds)
    wall = time.perf_counter() - t0
    force = sensor.get_force_output_port().Eval(sensor.GetMyContextFromRoot(context))
    patch = sensor.get_patch_output_port().Eval(sensor.GetMyContextFromRoot(context))
    results = plant.get_contact_results_output_port().Eval(plant_context)
    faces = sum(results.hydroelastic_contact_info(i).contact_surface().num_faces()
                for i in range(results.num_hydroelastic_contacts()))
    k = FF - 1  # the tactile.patch port is pad-major: [area, peak] per pad
    return dict(hint=hint, force=float(force[k]), area=float(patch[2 * k]), peak=float(patch[2 * k + 1]),
                faces=faces, wall_per_s=wall / seconds)


def _tip_bottom(spec, s: HandState) -> np.ndarray:
    """World position of the index distal capsule's lowest point in state s (kinematics only)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.005), builder)
    hand = AddShadowHand(plant, spec=spec)
    plant.Finalize()
    diagram = builder.Build()
    context = plant.GetMyMutableContextFromRoot(diagram.CreateDefaultContext())
    hand.set_hand_state(context, s)
    (tip,) = spec.link(spec.pad(FF).link).geometry
    p = hand.pad_body(FF).EvalPoseInWorld(context).multiply(np.asarray(tip.xyz) + [0, 0, tip.length / 2])
    return p - [0, 0, tip.radius]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hints", default="0.002,0.004,0.008,0.016", help="pad resolution hints, m (finest first)")
    p.add_argument("--seconds", type=float, default=0.5)
    args = p.parse_args()
    rows = [press(float(h), args.seconds) for h in args.hints.split(",")]
    ref = rows[0]
    print(f"index fingertip press, {args.seconds} s simulated; reference: hint {ref['hint'] * 1000:g} mm")
    print(f"{'hint mm':>8}{'force N':>9}{'err %':>7}{'area mm2':>10}{'err %':>7}{'peak kPa':>10}{'faces':>7}"
          f"{'wall s/sim s':>13}")
    for r in rows:
        print(f"{r['hint'] * 1000:>8g}{r['force']:>9.3f}{100 * (r['force'] / ref['force'] - 1):>7.1f}"
              f"{r['area'] * 1e6:>10.1f}{100 * (r['area'] / ref['area'] - 1):>7.1f}{r['peak'] / 1000:>10.1f}"
              f"{r['faces']:>7d}{r['wall_per_s']:>13.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
