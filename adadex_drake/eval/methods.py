"""The methods the evaluation compares: a registry from name to how its pipeline pieces are built.

A method turns (`MethodContext`, scenario) into `MethodParts`: the proposer system (ports
``object.point_cloud`` -> ``target_grasp``) and an optional `GraspRefinement` closing the loop at the
pre-lift moment. `adadex_drake.diagrams.pipeline.MakeGraspPipeline` wires them the same way for every
method, so methods differ only in their decisions.

    name                      proposer                         closed loop (judge, corrector)
    heuristic                 HeuristicGraspProposerSystem     - (open loop)
    no-adaptation             LearnedGraspProposer, decoded    - (open loop; = ablation-no-adaptation)
    adadexgrasp               LearnedGraspProposer, decoded    classifier, adapter
    adadexgrasp-keep-best     LearnedGraspProposer, decoded    classifier, adapter; after K corrections
                                                               back to the best-judged grasp, then lift
    ablation-regressed-pose   LearnedGraspProposer, regressed  - (open loop): the paper's first grasp
    adadexgrasp-regressed-pose  LearnedGraspProposer, regressed  classifier, adapter
    resample-cl               LearnedGraspProposer, regressed  classifier, ResampleCorrector
    intuitive-closed-loop     HeuristicGraspProposerSystem     ContactCountJudge, MoveCloserCorrector
    intuitive-closed-loop-learned  LearnedGraspProposer, regressed  ContactCountJudge, MoveCloserCorrector
    analytic                  AnalyticGraspProposer            - (open loop)
    ablation-*                LearnedGraspProposer, decoded    classifier, adapter (some ablated models)
    ppo                       (heuristic grasp as the goal)    a PPO policy drives the hand at 10 Hz from
                                                               proprioception, touch and the cloud
                                                               (`MethodParts.episode`, adadex_drake.rl)
    diffuser                  DiffuserGraspProposer            - (open loop): N BPS-diffusion samples, the
                                                               vision evaluator's best (DexDiffuser)
    diffuser-vt               DiffuserGraspProposer            EvaluatorJudge (visuo-tactile evaluator),
                                                               EvaluatorGradientCorrector (DexDiffuser-VT)

"decoded": the pose generator's grasp is a coarse guess and the grasp is read off the contact map by IK
(`planning.map_grasp`, `MethodContext.map_grasp`); "regressed": the pose generator's output itself (the
paper's h'_psi2; the baselines built on the learned proposer keep it).

The DexDiffuser baselines (`adadex_drake.eval.diffuser_baseline`) read ``<weights>/diffuser``,
``diffuser_evaluator`` (both) and ``diffuser_evaluator_vt`` (diffuser-vt), trained with
``python -m adadex_drake.train diffuser|diffuser_evaluator|diffuser_evaluator_vt --data STORE --out RUN``;
``MethodContext.diffuser_samples`` is N.

A policy-driven method (``ppo``) has no proposer and sequencer: its `MethodParts.episode` runs the whole
trial on the station (`adadex_drake.rl.policy.run_policy_episode`) and returns the same `EpisodeResult`,
judged by the shared criterion of `adadex_drake.eval.success` after the same hold. Its policy is
``MethodContext.ppo_policy`` (``--ppo-policy``: a run folder of ``python -m adadex_drake.rl train`` or a
model .zip), else ``<weights>/ppo/``.

Weights. ``MethodContext.weights`` is a folder that `adadex_drake.models.pretrained.load_models` reads
(default: the shipped ``adadex_drake/assets/weights/``), e.g. ``runs/NAME`` written by
``python -m adadex_drake.train all --data STORE --out runs/NAME``. An ablation's changed models are read from
``<ablation_weights or weights>/<model>-<training ablation>/best.{json,safetensors}``, the folders
``python -m adadex_drake.train all --ablation <training ablation> --out runs/NAME`` writes (see
`adadex_drake.training.ablations`); the models it does not change come from the base folder. A missing
checkpoint raises `MethodError` naming the train command.

Models are loaded once per process (`_MODEL_CACHE`, keyed on the checkpoint path and its modification
time) and used for inference only, so trials in one worker share them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from adadex_drake.errors import AdadexError

# The model modules (torch, diffusers) are imported where a model is loaded, not here: a worker that only
# runs the heuristic or analytic baselines starts faster.

__all__ = ["ABLATION_METHODS", "METHODS", "MethodContext", "MethodError", "MethodParts", "MethodSpec",
           "build_method", "check_method", "get_method"]


class MethodError(AdadexError, ValueError):
    """A method cannot be built: unknown name, missing weights, or not implemented."""


@dataclass
class MethodContext:
    """What a method needs besides the scenario. Plain data (picklable), sent to every worker.

    Attributes:
      weights: folder of the trained models (None: the shipped ``assets/weights``).
      ablation_weights: run folder holding the ablations' ``<model>-<ablation>/`` sub-folders (None: `weights`).
      seed: the trial's seed: seeds the proposer's candidates, the adapter's sampling and the resampling.
      tau, max_iterations: the closed loop's threshold and K (paper: 0.5 and 5).
      num_candidates: the learned proposer's K candidates (1: the model's deterministic grasp).
      analytic_candidates: grasps the analytic baseline optimises per trial.
      ppo_policy: the ``ppo`` method's trained policy (run folder or .zip; None: ``<weights>/ppo/``).
      diffuser_samples: grasps the DexDiffuser proposer samples and ranks per trial (N).
      map_grasp: YAML overrides of `planning.map_grasp.MapGraspConfig` for the methods whose first grasp is
        decoded from the contact map ("" = the defaults).
    """

    weights: str | None = None
    ablation_weights: str | None = None
    seed: int = 0
    tau: float = 0.5
    max_iterations: int = 5
    num_candidates: int = 1
    analytic_candidates: int = 16
    ppo_policy: str | None = None
    diffuser_samples: int = 16
    map_grasp: str = ""

    def ppo_policy_path(self) -> Path:
        return Path(self.ppo_policy).expanduser() if self.ppo_policy else self.weights_dir() / "ppo"

    def weights_dir(self) -> Path:
        from adadex_drake.models.pretrained import shipped_weights_dir
        return Path(self.weights).expanduser() if self.weights else shipped_weights_dir()

    def ablation_dir(self) -> Path:
        return Path(self.ablation_weights).expanduser() if self.ablation_weights else self.weights_dir()


@dataclass
class MethodParts:
    """What a method plugs into a trial: a proposer (and optional refinement) for `MakeGraspPipeline`, or,
    for a policy-driven method, `episode(scenario, *, max_sim_time, push_test) -> EpisodeResult`, which runs
    the whole trial itself (then `proposer` is None)."""

    proposer: object
    refinement: object = None
    episode: Callable | None = None


@dataclass(frozen=True)
class MethodSpec:
    """One method of the registry.

    Attributes:
      name: the CLI name.
      description: one line for the docs and the report.
      build: (ctx, scenario) -> MethodParts.
      models: the base models it loads (``cmap``, ``pose``, ``classifier``, ``adapter``), checked up front.
      ablation: the training ablation name (`adadex_drake.training.ablations.ABLATIONS`) or None.
      closed_loop: whether it has a refinement (the report's refinement statistics).
      paper: the paper's (seen, unseen objects, unseen categories) success rates, % (None: not in the paper).
      paper_name: the paper's row name.
      implemented: False for the documented placeholders (building them raises NotImplementedError).
      check: optional (ctx, name) -> None raising MethodError when what the method needs besides `models`
        is missing (the ``ppo`` policy); called by `check_method`.
    """

    name: str
    description: str
    build: Callable
    models: tuple[str, ...] = ()
    ablation: str | None = None
    closed_loop: bool = False
    paper: tuple[float, float, float] | None = None
    paper_name: str = ""
    implemented: bool = True
    check: Callable | None = None


# ---- model loading ----------------------------------------------------------------------------------
_MODEL_CACHE: dict[tuple, object] = {}

_TRAIN_HINT = ("train them with `python -m adadex_drake.train all --data STORE --out runs/NAME` "
               "(collect STORE with `python -m adadex_drake.collect --out STORE`) and pass --weights runs/NAME")


def _cached_load(json_path: Path, kind: str):
    key = (str(json_path.resolve()), json_path.stat().st_mtime_ns, kind)
    if key not in _MODEL_CACHE:
        from adadex_drake.data.schema import NUM_OBJECT_POINTS
        from adadex_drake.models.checkpoints import load_checkpoint
        _MODEL_CACHE[key] = load_checkpoint(json_path, expected_kind=kind, num_points=NUM_OBJECT_POINTS)
    return _MODEL_CACHE[key]


def _base_model(ctx: MethodContext, name: str, method: str):
    from adadex_drake.models.checkpoints import CheckpointError
    from adadex_drake.models.pretrained import KINDS, _checkpoint
    folder = ctx.weights_dir()
    try:
        return _cached_load(_checkpoint(folder, name), KINDS[name])
    except CheckpointError as e:
        raise MethodError(f"method {method!r} needs the trained {name!r} model: {e}. To make all four: "
                          f"{_TRAIN_HINT}") from None


def _optional_model(ctx: MethodContext, name: str):
    """The weights folder's `name` model, or None when the folder has none (a model that only changes what
    is displayed, such as the grasp-conditioned contact map)."""
    from adadex_drake.models.checkpoints import CheckpointError
    from adadex_drake.models.pretrained import KINDS, _checkpoint
    try:
        path = _checkpoint(ctx.weights_dir(), name)
    except CheckpointError:
        return None
    return _cached_load(path, KINDS[name])


def _ablation_model(ctx: MethodContext, name: str, ablation: str, method: str):
    from adadex_drake.models.checkpoints import CheckpointError
    from adadex_drake.models.pretrained import KINDS
    from adadex_drake.training.ablations import get_ablation, run_folder
    abl = get_ablation(ablation)
    if name not in abl.models:
        return _base_model(ctx, name, method)
    folder = ctx.ablation_dir() / run_folder(name, ablation)
    kind = "image_classifier" if (name == "classifier" and abl.image_classifier) else KINDS[name]
    json_path = folder / "best.json"
    if not json_path.is_file():
        raise MethodError(f"method {method!r} ({abl.description}) needs the ablated {name!r} model in "
                          f"{folder}/best.json, which does not exist; train it with `python -m adadex_drake.train "
                          f"all --ablation {ablation} --data STORE --out RUN` and pass --ablation-weights RUN "
                          f"(or --weights RUN)")
    try:
        return _cached_load(json_path, kind)
    except CheckpointError as e:
        raise MethodError(f"method {method!r}: the ablated {name!r} model in {folder} cannot be loaded: {e}") from None


# ---- builders ---------------------------------------------------------------------------------------
def _refinement_config(ctx: MethodContext, **loop):
    """The method's `RefinementConfig`: the context's tau, K and seed, and `loop`'s fields (final_grasp,
    lift_check, lift_check_regrasp, lift_check_hold)."""
    from adadex_drake.systems.grasp_refinement import RefinementConfig
    return RefinementConfig(tau=ctx.tau, max_iterations=ctx.max_iterations, seed=ctx.seed % (2**31), **loop)


def _heuristic_proposer(scenario):
    from adadex_drake.systems.heuristic_proposer_system import HeuristicGraspProposerSystem
    return HeuristicGraspProposerSystem(table_top_z=scenario.table.top_z)


def map_grasp_config(ctx: MethodContext):
    """The `MapGraspConfig` of `ctx.map_grasp` (YAML overrides of the defaults); MethodError if it is bad."""
    from pydrake.common.yaml import yaml_load_typed

    from adadex_drake.planning.map_grasp import MapGraspConfig
    if not ctx.map_grasp.strip():
        return MapGraspConfig()
    try:
        return yaml_load_typed(schema=MapGraspConfig, data=ctx.map_grasp, defaults=MapGraspConfig()).validate()
    except (RuntimeError, ValueError) as e:
        raise MethodError(f"--map-grasp {ctx.map_grasp!r}: {e}") from None


def _learned_proposer(ctx, cmap, pose, scenario=None):
    """The learned proposer; with a scenario, its grasp decoded from the contact map (`MapGraspConfig`) and,
    where the weights have one, the chosen grasp's map predicted by the grasp-conditioned contact map (what
    MeshCat draws); without one the pose generator's regressed grasp (the paper's h'_psi2 output)."""
    from adadex_drake.systems.grasp_pose_generator import LearnedGraspProposer
    n = ctx.num_candidates if getattr(pose, "latent_dim", 0) else 1
    if scenario is None:
        return LearnedGraspProposer(cmap, pose, num_candidates=n, seed=ctx.seed % (2**31))
    return LearnedGraspProposer(cmap, pose, num_candidates=n, seed=ctx.seed % (2**31),
                                decoder=map_grasp_config(ctx), table_top_z=scenario.table.top_z,
                                grasp_contact_map_model=_optional_model(ctx, "grasp_cmap"))


def _build_heuristic(ctx, scenario, name):
    return MethodParts(_heuristic_proposer(scenario))


def _build_no_adaptation(ctx, scenario, name, decoded=True):
    return MethodParts(_learned_proposer(ctx, _base_model(ctx, "cmap", name), _base_model(ctx, "pose", name),
                                         scenario if decoded else None))


def _refinement(scenario, ctx, judge, corrector, **loop):
    from adadex_drake.systems.grasp_refinement import GraspRefinement
    config = _refinement_config(ctx, **loop)
    hypotheses = None
    if config.switches:  # the contact hypotheses of the first grasp's own order
        from adadex_drake.planning.next_hypothesis import NextHypothesisCorrector
        hypotheses = NextHypothesisCorrector(map_grasp_config(ctx))
    return GraspRefinement(judge, corrector, config, mapping_radius=scenario.tactile.mapping_radius,
                           hypotheses=hypotheses)


def _build_adadexgrasp(ctx, scenario, name, ablation=None, decoded=True, switch=False, sequencer=None, **loop):
    """The learned proposer and the classifier + adapter loop; `loop`: `RefinementConfig` fields; `sequencer`:
    `SequencerConfig` fields set on `scenario.sequencer` (in place: the pipeline is built from it afterwards)."""
    for field_name, value in (sequencer or {}).items():
        if not hasattr(scenario.sequencer, field_name):
            raise ValueError(f"method {name}: SequencerConfig has no field {field_name!r}")
        setattr(scenario.sequencer, field_name, value)
    scenario.sequencer.validate()
    load = (lambda m: _ablation_model(ctx, m, ablation, name)) if ablation else (lambda m: _base_model(ctx, m, name))
    cmap, pose, classifier, adapter = (load(m) for m in ("cmap", "pose", "classifier", "adapter"))
    judge, corrector = classifier, adapter
    if classifier.config.get("dense_tactile") or adapter.config.get("dense_tactile"):
        from adadex_drake.eval.baselines import DenseTactileCorrector, DenseTactileJudge
        sat = scenario.tactile.saturation_force
        if classifier.config.get("dense_tactile"):
            judge = DenseTactileJudge(classifier, sat)
        if adapter.config.get("dense_tactile"):
            corrector = DenseTactileCorrector(adapter, sat, seed=ctx.seed % (2**31))
    if switch:
        from adadex_drake.planning.next_hypothesis import AdaptThenSwitchCorrector, NextHypothesisCorrector
        from adadex_drake.systems.grasp_adapter_system import as_corrector
        cfg = _refinement_config(ctx, **loop)  # the adapter wrapped as GraspRefinement wraps it
        local = as_corrector(corrector, seed=cfg.seed, correction_target=cfg.correction_target)
        corrector = AdaptThenSwitchCorrector(local, NextHypothesisCorrector(map_grasp_config(ctx)))
    return MethodParts(_learned_proposer(ctx, cmap, pose, scenario if decoded else None),
                       _refinement(scenario, ctx, judge, corrector, **loop))


def _build_hypothesis_switch(ctx, scenario, name, lift_check=False):
    from adadex_drake.planning.next_hypothesis import NextHypothesisCorrector
    cmap, pose, classifier = (_base_model(ctx, m, name) for m in ("cmap", "pose", "classifier"))
    return MethodParts(_learned_proposer(ctx, cmap, pose, scenario),
                       _refinement(scenario, ctx, classifier, NextHypothesisCorrector(map_grasp_config(ctx)),
                                   lift_check=lift_check))


def _build_resample(ctx, scenario, name):
    from adadex_drake.eval.baselines import ResampleCorrector
    cmap, pose, classifier = (_base_model(ctx, m, name) for m in ("cmap", "pose", "classifier"))
    corrector = ResampleCorrector(cmap, pose, seed=ctx.seed % (2**31))
    return MethodParts(_learned_proposer(ctx, cmap, pose), _refinement(scenario, ctx, classifier, corrector))


def _build_intuitive(ctx, scenario, name, learned=False):
    from adadex_drake.eval.baselines import ContactCountJudge, MoveCloserCorrector
    proposer = (_learned_proposer(ctx, _base_model(ctx, "cmap", name), _base_model(ctx, "pose", name)) if learned
                else _heuristic_proposer(scenario))
    return MethodParts(proposer, _refinement(scenario, ctx, ContactCountJudge(), MoveCloserCorrector()))


def _build_analytic(ctx, scenario, name):
    from adadex_drake.eval.baselines import AnalyticGraspProposer
    return MethodParts(AnalyticGraspProposer(table_top_z=scenario.table.top_z,
                                             num_candidates=ctx.analytic_candidates, seed=ctx.seed % (2**31)))


def _ppo_policy(ctx: MethodContext, name: str):
    path = ctx.ppo_policy_path()
    try:
        from adadex_drake.rl.policy import PolicyNotFoundError, load_policy
    except ImportError as e:  # gymnasium / stable-baselines3 missing
        raise MethodError(f"method {name!r} needs gymnasium and stable-baselines3 ({e}); "
                          "pip install gymnasium stable-baselines3") from None
    try:
        return load_policy(path)
    except PolicyNotFoundError as e:
        raise MethodError(f"method {name!r}: {e}") from None


def _check_ppo(ctx, name):
    _ppo_policy(ctx, name)


def _build_ppo(ctx, scenario, name):
    policy = _ppo_policy(ctx, name)

    def episode(scenario, *, max_sim_time: float, push_test: bool):
        from adadex_drake.rl.policy import run_policy_episode
        return run_policy_episode(scenario, policy, max_sim_time=max_sim_time, push_test=push_test,
                                  log=lambda *a: None)
    return MethodParts(proposer=None, episode=episode)


_DIFFUSER_MODELS = {"diffuser": ("diffuser", "diffuser_evaluator"),
                    "diffuser-vt": ("diffuser", "diffuser_evaluator", "diffuser_evaluator_vt")}


def _diffuser_model(ctx: MethodContext, name: str, method: str):
    from adadex_drake.models.checkpoints import CheckpointError
    from adadex_drake.models.pretrained import KINDS, _checkpoint
    try:
        return _cached_load(_checkpoint(ctx.weights_dir(), name), KINDS[name])
    except CheckpointError as e:
        raise MethodError(f"method {method!r} needs the trained {name!r} model: {e}, and pass --weights RUN "
                          f"(the DexDiffuser models are not part of `train all`)") from None


def _check_diffuser(ctx, name):
    for m in _DIFFUSER_MODELS[name]:
        _diffuser_model(ctx, m, name)


def _build_diffuser(ctx, scenario, name):
    from adadex_drake.eval.diffuser_baseline import DiffuserGraspProposer, EvaluatorGradientCorrector, EvaluatorJudge
    diffuser, evaluator, *vt = (_diffuser_model(ctx, m, name) for m in _DIFFUSER_MODELS[name])
    proposer = DiffuserGraspProposer(diffuser, evaluator, num_samples=ctx.diffuser_samples, seed=ctx.seed % (2**31))
    if not vt:
        return MethodParts(proposer)
    return MethodParts(proposer, _refinement(scenario, ctx, EvaluatorJudge(vt[0]), EvaluatorGradientCorrector(vt[0])))


def _with_name(fn, **kw):
    return lambda ctx, scenario, name: fn(ctx, scenario, name, **kw)


#: The full method's loop (adadexgrasp-switch-check), which its development variants extend.
_SWITCH_CHECK = dict(lift_check=True, lift_check_regrasp="look_correct", lift_check_hold=True,
                     propose_when_turned_over=True, switch_after_rejections=2, sequencer={"regain_rest_height": True})


# Evaluation name -> training ablation name (`adadex_drake.training.ablations.ABLATIONS`), with the paper's
# row and numbers (Table 2 and the supplementary).
ABLATION_METHODS: dict[str, tuple[str, str, tuple | None]] = {
    "ablation-cid-generation": ("no_contact_ids_generation", "w/o contact id in generation", (79, 75, 69)),
    "ablation-cid-adaptation": ("no_contact_ids_adaptation", "w/o contact id in adaptation", (84, 72, 73)),
    "ablation-object-only": ("object_only", "Object-only", (72, 67, 61)),
    "ablation-no-tactile": ("no_tactile", "Full Point Cloud w/o tactile", (78, 74, 67)),
    "ablation-image": ("image", "w/o PC", (74, 71, 64)),
    "ablation-no-cmap": ("no_contact_map", "w/o contact map (supp.)", (82, 78, 77)),
    "ablation-pair-se3": ("pair_se3", "pairs by SE(3) only (supp.)", (82, 75, 61)),
    "ablation-pair-joints": ("pair_joints", "pairs by joints only (supp.)", (84, 72, 57)),
    "ablation-dense-tactile": ("dense_tactile", "dense tactile modality (supp.)", None),
}


def _registry() -> dict[str, MethodSpec]:
    m = [
        MethodSpec("heuristic", "the heuristic (geometric) proposer, open loop", _build_heuristic),
        MethodSpec("no-adaptation", "learned contact map + pose generator, the grasp decoded from the map by IK, "
                   "open loop", _build_no_adaptation, models=("cmap", "pose"), paper=(81, 78, 59),
                   paper_name="w/o adaptation"),
        MethodSpec("adadexgrasp", "the decoded first grasp + classifier-triggered adapter corrections (the "
                   "paper's method)", _build_adadexgrasp, models=("cmap", "pose", "classifier", "adapter"),
                   closed_loop=True, paper=(91, 82, 83), paper_name="Ours"),
        MethodSpec("ablation-regressed-pose", "the paper's first grasp: the pose generator's regressed grasp on "
                   "the unconditional contact map, open loop", _with_name(_build_no_adaptation, decoded=False),
                   models=("cmap", "pose")),
        MethodSpec("adadexgrasp-regressed-pose", "as adadexgrasp from the regressed first grasp",
                   _with_name(_build_adadexgrasp, decoded=False), models=("cmap", "pose", "classifier", "adapter"),
                   closed_loop=True),
        MethodSpec("adadexgrasp-keep-best", "as adadexgrasp, but after K corrections without a predicted "
                   "success it returns to the best-judged grasp before lifting (RefinementConfig.final_grasp "
                   "best)", _with_name(_build_adadexgrasp, final_grasp="best"),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-switch", "the decoded first grasp; the classifier triggers a re-grasp at the next "
                   "contact hypothesis instead of an adapter correction (planning.next_hypothesis)",
                   _build_hypothesis_switch, models=("cmap", "pose", "classifier"), closed_loop=True),
        MethodSpec("adadexgrasp-adapt-switch", "as adadexgrasp; the first correction is the adapter's, each "
                   "later one a re-grasp at the next contact hypothesis (planning.next_hypothesis)",
                   _with_name(_build_adadexgrasp, switch=True), models=("cmap", "pose", "classifier", "adapter"),
                   closed_loop=True),
        MethodSpec("adadexgrasp-lift-check", "as adadexgrasp, and the pads are watched during the lift: "
                   "when none presses any more the lift is aborted (set down, re-grasp at the adapter's "
                   "correction; RefinementConfig.lift_check)", _with_name(_build_adadexgrasp, lift_check=True),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-carry-check", "as adadexgrasp-look-again-correct, and the pads are watched "
                   "through the hold too, where objects slide out after the lift has stopped "
                   "(RefinementConfig.lift_check_hold)",
                   _with_name(_build_adadexgrasp, lift_check=True, lift_check_regrasp="look_correct",
                              lift_check_hold=True),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-topple-check", "as adadexgrasp-carry-check; when the drop turned the object over "
                   "(the cloud seen again is more than 25% and 2 cm lower) the re-grasp is the proposer's grasp "
                   "on the new cloud instead of the correction from the touch of the object as it stood "
                   "(RefinementConfig.propose_when_turned_over), and after a look the lift goes farther by as "
                   "much as the object now rests lower (SequencerConfig.regain_rest_height)",
                   _with_name(_build_adadexgrasp, lift_check=True, lift_check_regrasp="look_correct",
                              lift_check_hold=True, propose_when_turned_over=True,
                              sequencer={"regain_rest_height": True}),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-switch-check", "as adadexgrasp-topple-check; after the classifier's second "
                   "predicted failure the re-grasp is the next contact hypothesis of the first grasp's order, "
                   "each later grasp is lifted for the pads to judge, and a drop is looked at again and answered "
                   "by the hypothesis after it (RefinementConfig.switch_after_rejections)",
                   _with_name(_build_adadexgrasp, **_SWITCH_CHECK),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-drop-switch-check", "as adadexgrasp-switch-check; the look after the first drop "
                   "the lift check sees also takes the next contact hypothesis instead of the adapter's correction "
                   "(RefinementConfig.switch_after_drops)",
                   _with_name(_build_adadexgrasp, **_SWITCH_CHECK, switch_after_drops=1),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-release-check", "as adadexgrasp-switch-check; the hold is also lost when a pad "
                   "that pressed as it began lets go for 50 ms while another still presses "
                   "(RefinementConfig.hold_release_time)",
                   _with_name(_build_adadexgrasp, **_SWITCH_CHECK, hold_release_time=0.05),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-look-again", "as adadexgrasp-lift-check, but after the abort the hand leaves "
                   "the cameras' view, the object is seen again where the drop left it, and the re-grasp is "
                   "the proposer's grasp on that cloud (RefinementConfig.lift_check_regrasp look_propose)",
                   _with_name(_build_adadexgrasp, lift_check=True, lift_check_regrasp="look_propose"),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-look-again-correct", "as adadexgrasp-look-again, the re-grasp the adapter's "
                   "correction from the pre-lift touch placed in the new cloud's frame (look_correct)",
                   _with_name(_build_adadexgrasp, lift_check=True, lift_check_regrasp="look_correct"),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("adadexgrasp-switch-lift-check", "as adadexgrasp-switch, with the lift check of "
                   "adadexgrasp-lift-check", _with_name(_build_hypothesis_switch, lift_check=True),
                   models=("cmap", "pose", "classifier"), closed_loop=True),
        MethodSpec("adadexgrasp-adapt-switch-lift-check", "as adadexgrasp-adapt-switch, with the lift check "
                   "of adadexgrasp-lift-check", _with_name(_build_adadexgrasp, switch=True, lift_check=True),
                   models=("cmap", "pose", "classifier", "adapter"), closed_loop=True),
        MethodSpec("resample-cl", "learned proposer; the classifier triggers a fresh grasp from the generator",
                   _build_resample, models=("cmap", "pose", "classifier"), closed_loop=True,
                   paper=(59, 52, 46), paper_name="UniDexGrasp-CL"),
        MethodSpec("intuitive-closed-loop", "heuristic proposer; rule: no thumb + 1 contact -> close the "
                   "untouched fingers, palm 1 cm closer", _with_name(_build_intuitive), closed_loop=True,
                   paper=(76, 71, 65), paper_name="Intuitive Closed-Loop"),
        MethodSpec("intuitive-closed-loop-learned", "as intuitive-closed-loop, from the learned proposer's grasp",
                   _with_name(_build_intuitive, learned=True), models=("cmap", "pose"), closed_loop=True,
                   paper=(76, 71, 65), paper_name="Intuitive Closed-Loop"),
        MethodSpec("analytic", "grasp synthesis on the convex hull of the perceived cloud, open loop",
                   _build_analytic),
        MethodSpec("diffuser", "DexDiffuser: BPS-conditioned diffusion samples ranked by a BPS evaluator, open loop",
                   _build_diffuser, paper=(71, 69, 55), paper_name="DexDiffuser", check=_check_diffuser),
        MethodSpec("diffuser-vt", "DexDiffuser-VT: as diffuser, then a visuo-tactile evaluator judges the pre-lift "
                   "grasp and refines it by gradient ascent", _build_diffuser, closed_loop=True,
                   paper=(75, 71, 57), paper_name="DexDiffuser-VT", check=_check_diffuser),
        MethodSpec("ppo", "goal-conditioned PPO policy on proprioception, touch and cloud features "
                   "(UniDexGrasp (PPO)); goal: the heuristic grasp", _build_ppo, paper=(52, 46, 40),
                   paper_name="UniDexGrasp (PPO)", check=_check_ppo),
    ]
    for name, (abl, row, paper) in ABLATION_METHODS.items():
        m.append(MethodSpec(name, f"ablation {abl}: adadexgrasp with the {abl} models", _with_name(
            _build_adadexgrasp, ablation=abl), models=("cmap", "pose", "classifier", "adapter"), ablation=abl,
            closed_loop=True, paper=paper, paper_name=row))
    out = {s.name: s for s in m}
    out["ablation-no-adaptation"] = MethodSpec(
        "ablation-no-adaptation", "= no-adaptation", _build_no_adaptation, models=("cmap", "pose"),
        paper=(81, 78, 59), paper_name="w/o adaptation")
    return out


METHODS: dict[str, MethodSpec] = _registry()


def get_method(name: str) -> MethodSpec:
    try:
        return METHODS[name]
    except KeyError:
        import difflib
        close = difflib.get_close_matches(name, list(METHODS), n=3, cutoff=0.5)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise MethodError(f"unknown method {name!r}{hint}. Methods: {', '.join(METHODS)}") from None


def check_method(name: str, ctx: MethodContext) -> None:
    """Fails early (MethodError / NotImplementedError) when `name` cannot be built: unknown, a placeholder,
    or weights missing. Loads (and caches) the models it needs."""
    spec = get_method(name)
    map_grasp_config(ctx)  # a bad --map-grasp fails here, not in every trial
    if not spec.implemented:
        spec.build(ctx, None, name)  # raises NotImplementedError with the message
    if spec.check is not None:
        spec.check(ctx, name)
    for m in spec.models:
        if spec.ablation:
            _ablation_model(ctx, m, spec.ablation, name)
        else:
            _base_model(ctx, m, name)


def build_method(name: str, ctx: MethodContext, scenario) -> MethodParts:
    """The proposer and refinement of method `name` for `scenario` (a validated Scenario). A method may set
    sequencer options on `scenario` (`SequencerConfig`, in place): build the pipeline from it after this call."""
    spec = get_method(name)
    return spec.build(ctx, scenario, name)
