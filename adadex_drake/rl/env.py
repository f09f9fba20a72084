"""GraspEnv: a goal-conditioned Gymnasium environment over the simulated grasp station.

A thin wrapper in the spirit of `pydrake.gym.DrakeGymEnv` (simulator + action port + observation +
reward), written out because each episode may change the object, and a station is built once per object
and reused (`DrakeGymEnv` rebuilds or reuses a single simulator). Stations are cached per object name.

Episode (UniDexGrasp's first stage, conditioned on a grasp from the grasp proposer):
  reset: an object of the split (uniform), placed on the table at a random xy and yaw; the cameras' cloud
    (rendered once: ~0.1 s); the heuristic proposer's grasp from that cloud as the target; the hand put at
    the reach planner's collision-free pre-grasp for it, with that pre-grasp as the first command.
  step: the action increments the command sent to the station's `hand.desired_state` (PD targets); the
    plant advances one control period (0.1 s); observation, reward and the success test follow.
  end: success (terminated, see `adadex_drake.rl.reward`), the object pushed off or away (terminated),
    or the time limit (truncated).

Action (28, in [-1, 1]; zero = hold the command):
  [0:3]  palm translation increment, world (= C) axes, x `max_position_step` m
  [3:6]  palm rotation increment, rotation vector in world axes applied on the left, x `max_rotation_step` rad
  [6:28] joint target increments, x `max_joint_step` rad (then clamped to the joint limits)
The palm command is kept inside a workspace box around the object and within 0.6 rad of the target's
orientation (the root chart is centred near it; see `adadex_drake.hand.model`).

Observation: `adadex_drake.rl.observation` (196 floats, frame C). Reward: `adadex_drake.rl.reward`.

Training re-uses rendered placements (`EnvConfig.views_per_object` per object), moved rigidly to a new table
pose at each reset: the cloud, the target and the pre-grasp are the rendered ones transformed by the same
yaw and xy shift (what cameras rotated with the object would see). `fresh_views` renders every reset.

info (every step): rise (m), pads (pads in contact), sim_time (s); at the end of an episode also
is_success (bool), reason ("" on success) and outcome (`adadex_drake.data.executor.OUTCOME_CODES`).
"""

import copy
import time
import zlib
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator

from adadex_drake.config.scenario import Scenario, load_scenario
from adadex_drake.data.candidates import PerturbationConfig, perturb
from adadex_drake.data.executor import OUTCOME_CODES
from adadex_drake.diagrams.station import MakeGraspStation
from adadex_drake.eval.episode import PARK_POSITION_W
from adadex_drake.eval.success import SuccessCriteria, lift_failure_reason, pose_change
from adadex_drake.hand.model import chart_centred_on
from adadex_drake.hand.state import HandState, quat_from_rotvec, quat_multiply, rotvec_from_quat
from adadex_drake.planning.hand_kinematics import PadKinematics
from adadex_drake.planning.heuristic_proposer import GraspProposalError, HeuristicGraspProposer
from adadex_drake.planning.reach_planner import PlanningError, ReachPlanner
from adadex_drake.rl.config import EnvConfig
from adadex_drake.rl.observation import ACTION_DIM, OBS_CLIP, basis_points, build_observation, object_features, obs_dim
from adadex_drake.rl.reward import RewardTerms, grasp_reward
from adadex_drake.systems.point_cloud_utils import point_cloud_to_numpy

# The command's orientation stays within this angle (rad) of the target's: far from the root chart's
# Euler singularity (the chart is centred on the pre-grasp, within 10 deg of the target).
MAX_ROTATION_OFFSET = 0.6
# The object "lifts off" (the pre-lift snapshot stops updating) once it has risen this far, m.
LIFT_OFF_RISE = 0.01


@dataclass
class View:
    """One rendered placement: what the robot saw and planned, world frame W (metres)."""

    X_WO: RigidTransform  # true object rest pose (simulation only)
    xyz_W: np.ndarray  # (N, 3) perceived cloud
    rgb: np.ndarray  # (N, 3) in [0, 1]
    target_W: HandState  # the proposer's grasp
    pregrasp_W: HandState  # the reach planner's pre-grasp for it
    planner: ReachPlanner = field(repr=False, default=None)

    def moved(self, T: RigidTransform) -> "View":
        """The same view with the object moved rigidly by T (a yaw about W's z and an xy shift)."""
        xyz = (T.rotation().matrix() @ self.xyz_W.T).T + T.translation()
        return View(T @ self.X_WO, xyz, self.rgb, self.target_W.expressed_in(T), self.pregrasp_W.expressed_in(T),
                    None)


class _ObjectSim:
    """A station for one object, its simulator and the views rendered so far."""

    def __init__(self, scenario: Scenario):
        self.station = MakeGraspStation(scenario)
        self.simulator = Simulator(self.station)
        self.context = self.simulator.get_mutable_context()
        self.default_context = self.context.Clone()
        self.views: dict[int, View | None] = {}
        self.fresh: tuple[int, View | None] | None = None  # the last placement-seeded view


def _yaw_shift(rng: np.random.Generator, placement) -> tuple[float, np.ndarray]:
    r = placement.xy_jitter * np.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    xy = np.asarray(placement.center_xy, dtype=float) + r * np.array([np.cos(a), np.sin(a)])
    return rng.uniform(-placement.yaw_range, placement.yaw_range), xy


class GraspEnv(gym.Env):
    """Goal-conditioned grasping on the simulated station (module docstring: spaces, episode, info).

    Args:
      config: the environment settings (default `EnvConfig()`).
      scenario: the station scenario (default: `config.scenario` or the shipped default), with
        `config.contact` and the object set per episode.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, *, scenario: Scenario | None = None):
        super().__init__()
        self.config = (config or EnvConfig()).validate()
        cfg = self.config
        if scenario is None:
            scenario = load_scenario(filename=cfg.scenario) if cfg.scenario else load_scenario()
        self.scenario = scenario
        self.scenario.contact = cfg.contact
        self.objects = list(cfg.objects) or _split_objects(cfg.split)
        self.criteria = SuccessCriteria()
        self.observation_space = gym.spaces.Box(-OBS_CLIP, OBS_CLIP, (obs_dim(cfg.bps_points),), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._bps = basis_points(cfg.bps_points, cfg.bps_radius)
        self._proposer = HeuristicGraspProposer(table_top_z=scenario.table.top_z)
        self._kin = PadKinematics()
        self._sims: dict[str, _ObjectSim] = {}
        self._unusable: set[str] = set()
        self._steps_per_episode = int(round(cfg.episode_time / cfg.control_period))
        self.record = False  # keep the pre-lift snapshot's hand cloud (rollouts)
        self._ep = None

    # ---- stations and views -------------------------------------------------------------------------
    def object_sim(self, name: str) -> _ObjectSim:
        if name not in self._sims:
            sc = copy.deepcopy(self.scenario)
            sc.object = name
            sc.validate()
            self._sims[name] = _ObjectSim(sc)
        return self._sims[name]

    def _render_view(self, sim: _ObjectSim, rng: np.random.Generator) -> View | None:
        """Places the object, parks the hand, renders the cloud, proposes a grasp and plans its pre-grasp."""
        st, ctx = sim.station, sim.context
        ctx.SetTimeStateAndParametersFrom(sim.default_context)
        X_WO = st.place_object(ctx, rng)
        st.hand.set_hand_state(st.plant_context(ctx), HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22)))
        xyz, rgb = point_cloud_to_numpy(st.GetOutputPort("object.point_cloud").Eval(ctx))
        if len(xyz) < 16:
            return None
        rgb = np.full_like(xyz, 0.5) if rgb is None else np.asarray(rgb, dtype=np.float64)
        if rgb.max() > 1.0:
            rgb = rgb / 255.0
        try:
            target = self._proposer.propose(xyz).clamped(st.hand.spec)
            planner = ReachPlanner(xyz, self.scenario.table.top_z, config=self.scenario.sequencer.reach)
            plan = planner.plan(target)
        except (GraspProposalError, PlanningError, ValueError):
            return None
        return View(X_WO, xyz, rgb, target, plan.pregrasp, planner)

    def _view_rng(self, name: str, k: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.config.seed, zlib.crc32(name.encode()), k]))

    def _draw_view(self, name: str, rng: np.random.Generator, placement_seed) -> View | None:
        sim = self.object_sim(name)
        if placement_seed is not None:
            if sim.fresh is None or sim.fresh[0] != placement_seed:
                sim.fresh = (placement_seed, self._render_view(sim, np.random.default_rng(placement_seed)))
            return sim.fresh[1]
        if self.config.fresh_views:
            return self._render_view(sim, rng)
        k = int(rng.integers(self.config.views_per_object))
        if k not in sim.views:
            sim.views[k] = self._render_view(sim, self._view_rng(name, k))
        view = sim.views[k]
        if view is None:
            if len(sim.views) == self.config.views_per_object and all(v is None for v in sim.views.values()):
                self._unusable.add(name)  # no view of this object has a grasp and pre-grasp: skip it
            return None
        # Move the rendered scene rigidly to a fresh table pose: yaw about the object's vertical axis.
        yaw, xy = _yaw_shift(rng, self.scenario.placement)
        p = view.X_WO.translation()
        X_new = RigidTransform(RotationMatrix.MakeZRotation(yaw) @ view.X_WO.rotation(), [xy[0], xy[1], p[2]])
        moved = view.moved(X_new @ view.X_WO.inverse())
        moved.planner = view.planner
        return moved

    # ---- gymnasium API ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Starts an episode. options: ``object`` (a name), ``placement_seed`` (int: render this placement,
        shared by every episode with the same seed), ``target_perturbation`` (overrides the config's)."""
        super().reset(seed=seed)
        options = options or {}
        rng = self.np_random
        view, name = None, None
        for _ in range(4 * len(self.objects) + 4):
            name = options.get("object") or self.objects[int(rng.integers(len(self.objects)))]
            if name in self._unusable and not options.get("object"):
                continue
            view = self._draw_view(name, rng, options.get("placement_seed"))
            if view is not None:
                break
            if options.get("object") or options.get("placement_seed") is not None:
                raise RuntimeError(f"GraspEnv.reset: no grasp and pre-grasp for {name} at this placement")
        if view is None:
            raise RuntimeError(f"GraspEnv.reset: no usable view on objects {self.objects}")
        scale = float(options.get("target_perturbation", self.config.target_perturbation))
        target, pregrasp = view.target_W, view.pregrasp_W
        if scale > 0 and view.planner is not None:
            noise = PerturbationConfig()
            noise = PerturbationConfig(noise.position_std * scale, noise.rotation_std * scale,
                                       noise.joint_std * scale, noise.min_scale, noise.max_scale)
            candidate = perturb(target, rng, noise)
            try:
                pregrasp = view.planner.plan(candidate).pregrasp
                target = candidate
            except PlanningError:
                pass  # unreachable perturbation: keep the proposer's grasp
        return self._start(name, view, target, pregrasp), self._info()

    def _start(self, name: str, view: View, target_W: HandState, pregrasp_W: HandState) -> np.ndarray:
        sim = self.object_sim(name)
        st, ctx = sim.station, sim.context
        ctx.SetTimeStateAndParametersFrom(sim.default_context)
        pc = st.plant_context(ctx)
        st.plant.SetFreeBodyPose(pc, st.object_body, view.X_WO)
        st.hand.set_hand_state(pc, pregrasp_W)
        st.set_root_chart(ctx, chart_centred_on(pregrasp_W))
        st.GetInputPort("hand.desired_state").FixValue(ctx, pregrasp_W.to_vector())
        sim.simulator.Initialize()
        p_WC = view.xyz_W.mean(axis=0)
        X_CW = RigidTransform(-p_WC)
        closed = self._kin.squeeze_target(target_W, self.scenario.sequencer.squeeze_depth)
        self._ep = _Episode(
            name=name, sim=sim, view=view, p_WC=p_WC, X_CW=X_CW, target_W=target_W,
            target_C=target_W.expressed_in(X_CW), target_O=target_W.expressed_in(view.X_WO.inverse()),
            closed_j=closed.j, command=pregrasp_W,
            object_block=object_features(view.xyz_W - p_WC, self._bps), palm_z0=float(pregrasp_W.p[2]),
            wall0=time.perf_counter())
        self._read()
        return self._observation()

    def step(self, action):
        ep = self._ep
        if ep is None:
            raise RuntimeError("GraspEnv.step: call reset() first")
        cfg = self.config
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        ep.command = self._next_command(ep, a)
        st, ctx = ep.sim.station, ep.sim.context
        st.GetInputPort("hand.desired_state").FixValue(ctx, ep.command.to_vector())
        ep.sim.simulator.AdvanceTo(ctx.get_time() + cfg.control_period)
        ep.steps += 1
        self._read()
        success = self._update_hold(ep)
        shift = float(np.linalg.norm(ep.X_WO.translation()[:2] - ep.view.X_WO.translation()[:2]))
        terms = grasp_reward(cfg.reward, hand_O=ep.hand_W.expressed_in(ep.X_WO.inverse()), target_O=ep.target_O,
                             command_j=ep.command.j, closed_j=ep.closed_j, in_contact=ep.in_contact, rise=ep.rise,
                             lift_height=cfg.lift_height,
                             object_shift_xy=shift, success=success)
        ep.reward_terms = terms
        fell = ep.X_WO.translation()[2] < self.scenario.table.top_z - 0.05 or shift > cfg.max_object_shift
        terminated = bool(success or fell)
        truncated = bool(not terminated and ep.steps >= self._steps_per_episode)
        if success:
            ep.reason = ""
        elif fell:
            ep.reason = "object pushed off the table" if shift <= cfg.max_object_shift else (
                f"object pushed {shift:.2f} m away")
        return self._observation(), float(terms.total), terminated, truncated, self._info(terminated or truncated)

    def close(self):
        self._sims.clear()
        self._ep = None

    # ---- internals ----------------------------------------------------------------------------------
    def _next_command(self, ep: "_Episode", a: np.ndarray) -> HandState:
        cfg = self.config
        c = ep.command
        p = c.p + cfg.max_position_step * a[:3]
        lo = np.array([ep.p_WC[0] - cfg.workspace_xy, ep.p_WC[1] - cfg.workspace_xy, self.scenario.table.top_z])
        hi = np.array([ep.p_WC[0] + cfg.workspace_xy, ep.p_WC[1] + cfg.workspace_xy,
                       self.scenario.table.top_z + cfg.workspace_z])
        q = quat_multiply(quat_from_rotvec(cfg.max_rotation_step * a[3:6]), c.q)
        q_t = ep.target_W.q
        rel = rotvec_from_quat(quat_multiply(q, q_t * np.array([1, -1, -1, -1])))
        angle = float(np.linalg.norm(rel))
        if angle > MAX_ROTATION_OFFSET:
            q = quat_multiply(quat_from_rotvec(rel * (MAX_ROTATION_OFFSET / angle)), q_t)
        j = c.j + cfg.max_joint_step * a[6:]
        return HandState(np.clip(p, lo, hi), q, j).clamped(ep.sim.station.hand.spec)

    def _read(self):
        ep = self._ep
        st, ctx = ep.sim.station, ep.sim.context
        port = st.GetOutputPort
        ep.hand_W = HandState.from_vector(port("hand.state_estimated").Eval(ctx))
        ep.v_WP = np.asarray(port("hand.velocity_estimated").Eval(ctx))[3:6].copy()
        ep.intensity = np.asarray(port("tactile.intensity").Eval(ctx)).copy()
        ep.in_contact = np.asarray(port("tactile.in_contact").Eval(ctx)).copy()
        ep.X_WO = st.object_pose(ctx)
        ep.rise = float(ep.X_WO.translation()[2] - ep.view.X_WO.translation()[2])
        ep.max_rise = max(ep.max_rise, ep.rise)
        if not ep.lifted_off:
            n = int((ep.in_contact > 0.5).sum())
            if n >= ep.snapshot_pads:  # the pre-lift moment: most pads touching before lift-off, latest
                ep.snapshot_pads = n
                ep.snapshot = self._snapshot(ep)
            if ep.rise >= LIFT_OFF_RISE:
                ep.lifted_off = True

    def _snapshot(self, ep: "_Episode") -> dict:
        st, ctx = ep.sim.station, ep.sim.context
        port = st.GetOutputPort
        snap = {"state_W": ep.hand_W, "intensity": ep.intensity, "in_contact": ep.in_contact,
                "force": np.asarray(port("tactile.force").Eval(ctx)).copy(),
                "contact_points_W": np.asarray(port("tactile.contact_points_W").Eval(ctx)).reshape(6, 3).copy(),
                "X_WO": ep.X_WO, "time": ctx.get_time()}
        if self.record:
            snap["hand_cloud_W"] = np.asarray(port("hand.point_cloud").Eval(ctx), dtype=np.float64).copy()
        return snap

    def X_PO(self) -> RigidTransform:
        """The object's pose in the palm frame now."""
        ep = self._ep
        pc = ep.sim.station.plant_context(ep.sim.context)
        return ep.sim.station.hand.palm_body.EvalPoseInWorld(pc).inverse() @ ep.X_WO

    def _update_hold(self, ep: "_Episode") -> bool:
        """The shared success criterion, online: lifted 80% of the lift height, then held `hold_time`
        without slipping in the palm. A failed hold (slip) restarts the window."""
        cfg = self.config
        t = ep.sim.context.get_time()
        if ep.rise < self.criteria.min_rise_fraction * cfg.lift_height:
            ep.hold_start = None
            if ep.lifted_off:
                ep.reason = f"object not lifted (rose {ep.max_rise:.3f} m of {cfg.lift_height:.3f} m)"
                ep.outcome = OUTCOME_CODES["not_lifted"]
            return False
        if ep.hold_start is None:
            ep.hold_start = (t, self.X_PO())
            return False
        if t - ep.hold_start[0] < cfg.hold_time - 1e-9:
            return False
        slip, slip_angle = pose_change(ep.hold_start[1], self.X_PO())
        ep.slip, ep.slip_angle = slip, slip_angle
        reason = lift_failure_reason(ep.rise, cfg.lift_height, slip, slip_angle, self.criteria)
        if not reason:
            ep.outcome = OUTCOME_CODES["success"]
            return True
        ep.reason, ep.outcome = reason, OUTCOME_CODES["slipped"]
        ep.hold_start = (t, self.X_PO())
        return False

    def _observation(self) -> np.ndarray:
        ep = self._ep
        cfg = self.config
        return build_observation(
            hand_C=ep.hand_W.expressed_in(ep.X_CW), v_WP=ep.v_WP, command_C=ep.command.expressed_in(ep.X_CW),
            target_C=ep.target_C, closed_j=ep.closed_j, intensity=ep.intensity, in_contact=ep.in_contact,
            object_block=ep.object_block, palm_rise=float(ep.hand_W.p[2] - ep.palm_z0),
            phase=ep.steps / self._steps_per_episode,
            step_scales=(cfg.max_position_step, cfg.max_rotation_step, cfg.max_joint_step))

    def _info(self, done: bool = False) -> dict:
        ep = self._ep
        info = {"object": ep.name, "rise": ep.rise, "pads": int((ep.in_contact > 0.5).sum()),
                "sim_time": ep.sim.context.get_time()}
        if done:
            if ep.outcome != OUTCOME_CODES["success"] and not ep.reason:
                ep.reason = f"object not lifted (rose {ep.max_rise:.3f} m of {self.config.lift_height:.3f} m)"
            info.update(is_success=ep.outcome == OUTCOME_CODES["success"], reason=ep.reason, outcome=ep.outcome)
        return info

    # ---- for rollouts and evaluation ----------------------------------------------------------------
    @property
    def episode(self) -> "_Episode":
        """The running episode's record (views, targets, snapshot, outcome); None before reset()."""
        return self._ep

    def hold(self, duration: float) -> tuple[float, float]:
        """Keeps the last command for `duration` s; returns the object's (slip m, slip angle rad) in the palm
        over that time (the evaluation's hold after the policy's lift)."""
        ep = self._ep
        X0 = self.X_PO()
        ctx = ep.sim.context
        ep.sim.simulator.AdvanceTo(ctx.get_time() + duration)
        self._read()
        return pose_change(X0, self.X_PO())


@dataclass
class _Episode:
    name: str
    sim: _ObjectSim
    view: View
    p_WC: np.ndarray
    X_CW: RigidTransform
    target_W: HandState
    target_C: HandState
    target_O: HandState
    closed_j: np.ndarray
    command: HandState
    object_block: np.ndarray
    palm_z0: float
    wall0: float
    steps: int = 0
    hand_W: HandState | None = None
    v_WP: np.ndarray | None = None
    intensity: np.ndarray | None = None
    in_contact: np.ndarray | None = None
    X_WO: RigidTransform | None = None
    rise: float = 0.0
    max_rise: float = 0.0
    lifted_off: bool = False
    snapshot: dict | None = None
    snapshot_pads: int = 0
    hold_start: tuple | None = None
    slip: float = float("inf")
    slip_angle: float = float("inf")
    reason: str = ""
    outcome: int = OUTCOME_CODES["not_lifted"]
    reward_terms: RewardTerms | None = None


def _split_objects(split: str) -> list[str]:
    from adadex_drake.objects.registry import SPLITS, list_objects
    if split == "all":
        return [e.name for s in SPLITS for e in list_objects(s)]
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; splits: {', '.join(SPLITS)}, all")
    return [e.name for e in list_objects(split)]


def make_env(config_yaml: str, rank: int = 0, seed: int = 0, monitor: bool = True):
    """A picklable env factory for SubprocVecEnv (spawned workers): one torch thread, Monitor-wrapped,
    action space seeded with seed + rank."""
    def _init():
        import torch
        torch.set_num_threads(1)
        from adadex_drake.rl.config import env_config_from_yaml
        env = GraspEnv(env_config_from_yaml(config_yaml))
        env.action_space.seed(seed + rank)
        if monitor:
            from stable_baselines3.common.monitor import Monitor
            env = Monitor(env, info_keywords=("is_success",))
        return env
    return _init
