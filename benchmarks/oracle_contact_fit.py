"""The decoder's oracle test: the hand fitted to a *measured* contact map, executed, against the heuristic.

Before any contact-map model is trained, the decoder (`planning.contact_fit.ContactMapFitter`) must turn a
good map into a grasp that lifts. For every scene (object, placement) of the chosen objects:

1. the data engine's executor observes the object at rest (`data.executor.AttemptExecutor`);
2. the heuristic proposer's grasp is executed (the reference);
3. grasps synthesized on the true mesh (as the data engine does) are executed; each that lifts gives a
   measured contact map on the camera cloud (`AttemptRecord.contact_map`), and so does the heuristic's
   grasp when it lifts;
4. for each such map the fitter, seeing only the cloud and the map, fits the hand and the best-energy
   grasp is executed, from the successful grasp perturbed by the data engine's perturbation noise
   ("perturbed") and, for the synthesized maps, from the heuristic grasp ("cold": it knows nothing of the
   map's grasp). With `--decoder ik --root-weights 0,W,...` each map is decoded with each pull of the palm
   towards the start (`MapDecoderConfig.root_position_weight`), all from the same perturbed start; with
   `--ik-variants` (YAML: name -> `MapDecoderConfig` fields) with each of those settings too;
5. with `--undecoded`, the perturbed start itself is executed as well ("perturbed_undecoded"): what the
   decoder adds over the start it was given.

It prints the lift rate of each, on the scenes where a map exists, and writes the rows as JSON lines
(resumable: finished scenes are skipped). Point contact, the collection stage timings.

    python benchmarks/oracle_contact_fit.py --split unseen_objects --placements 2 --seed 0 --out results/oracle.jsonl

Choose settings on other seeds than the evaluation's (the evaluation's trial seeds derive from --seed 0;
this script's scene seeds from its own --seed via `data.collector.shard_seed`).
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scene_runs import done_scenes, run_scenes, scene_rows


def run_scene(object_name: str, placement: int, seed: int, synth_pool: int, synth_run: int, maps: int,
              fit_config_yaml: str = "", decoder: str = "fit", root_weights: tuple = (0.0,),
              ik_variants_yaml: str = "", undecoded: bool = False, cold: bool = True) -> dict:
    import torch

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.data.candidates import PerturbationConfig, perturb, states_to_world
    from adadex_drake.data.collector import collection_sequencer, shard_seed
    from adadex_drake.data.executor import AttemptExecutor, Unreachable
    from adadex_drake.data.synthesis import GraspSynthesizer
    from adadex_drake.hand.state import HandState
    from adadex_drake.planning.cloud_sdf import CloudSDF
    from adadex_drake.planning.contact_fit import ContactMapFitter
    from adadex_drake.planning.contact_ik import ContactIKError
    from adadex_drake.planning.heuristic_proposer import GraspProposalError, HeuristicGraspProposer
    from adadex_drake.planning.map_decoder import ContactMapDecoder, MapDecoderConfig

    torch.set_num_threads(1)
    s_seed = shard_seed(seed, object_name, placement)
    base = load_scenario(data="contact: point\n")
    base.sequencer = collection_sequencer()
    scenario = base.for_trial(object_name, s_seed)
    rng = np.random.default_rng(s_seed)
    ex = AttemptExecutor(scenario)
    obs = ex.observe(rng)
    X_WC = obs.X_WC
    row = {"object": object_name, "placement": placement, "scene_seed": s_seed, "heuristic": None,
           "maps": [], "errors": []}

    def execute(target_W: HandState):
        try:
            return ex.run(target_W)
        except Unreachable as e:
            row["errors"].append(f"unreachable: {e}")
            return None

    heuristic_W, heuristic_rec = None, None
    try:
        heuristic_W = HeuristicGraspProposer(table_top_z=scenario.table.top_z).propose(obs.xyz_W)
        heuristic_rec = execute(heuristic_W)
        row["heuristic"] = bool(heuristic_rec is not None and heuristic_rec.success)
        row["heuristic_touch"] = _touch(heuristic_rec)
    except GraspProposalError as e:
        row["heuristic"] = False
        row["errors"].append(f"heuristic: {e}")
    model = ex.station.object_model
    successes, order = [], []
    if synth_run > 0:
        synth = GraspSynthesizer().synthesize(model.mesh, synth_pool, seed=int(rng.integers(2**31)),
                                              table_z=model.bottom_z)
        ok = (synth.penetration <= 0.005) & (synth.contact_distance <= 0.012)
        order = [i for i in np.argsort(synth.energy) if ok[i]][:synth_run]
        for g in states_to_world(synth.states[order], obs.X_WO):
            rec = execute(g)
            if rec is not None and rec.success:
                successes.append(rec)
    fitter = ContactMapFitter(config=load_fit_config(fit_config_yaml)) if decoder == "fit" else None
    ik_decoders = {"" if not w else f"_w{w:g}": ContactMapDecoder(MapDecoderConfig(root_position_weight=w))
                   for w in root_weights}
    ik_decoders.update({f"_{name}": ContactMapDecoder(config)
                        for name, config in load_ik_variants(ik_variants_yaml).items()})
    table_z_C = scenario.table.top_z - float(obs.p_WC[2])
    plain = ContactMapDecoder()  # the map's targets and the synthesis energy of each executed grasp
    sources = [("synthesis", rec) for rec in successes[:maps]]
    if row["heuristic"]:  # the heuristic's own map: can the decoder give back a grasp that robust?
        sources.append(("heuristic", heuristic_rec))
    for source, rec in sources:
        cloud_C, labels = rec.object_cloud[:, :3], rec.contact_map
        target_C = HandState.from_vector(rec.target)
        targets = plain.targets(cloud_C, labels)
        entry = {"source": source, "pads": [int(k) for k in np.unique(labels) if k > 0], "source_touch": _touch(rec),
                 "target_depth": _target_depths(cloud_C, targets)}
        sdf = None  # the cloud's CloudSDF for the energy terms, built once per map (open3d normals: ~0.1 s)
        starts = {"perturbed": perturb(target_C, rng, PerturbationConfig())}
        if cold and heuristic_W is not None and source == "synthesis":
            starts["cold"] = heuristic_W.expressed_in(X_WC.inverse())
        variants = ("",) if fitter is not None else tuple(ik_decoders)  # the fit has no variants
        runs = [(name + v, start_C, v) for name, start_C in starts.items() for v in variants]
        if undecoded:
            runs.append(("perturbed_undecoded", starts["perturbed"], None))
        for name, start_C, variant in runs:
            t0 = time.perf_counter()
            fit = None
            try:
                if variant is None:
                    best_C = start_C
                elif fitter is not None:
                    fit = fitter.fit(cloud_C, labels, start_C.to_vector()[None], table_z=table_z_C,
                                     seed=int(rng.integers(2**31)))
                    best_C = HandState.from_vector(fit.states[0])
                else:
                    best_C = ik_decoders[variant].decode(cloud_C, labels, start_C, table_z=table_z_C)
            except (ValueError, ContactIKError) as e:
                entry[name] = None
                row["errors"].append(f"fit {name}: {e}")
                continue
            fit_time = time.perf_counter() - t0
            out = execute(HandState(best_C.p + obs.p_WC, best_C.q, best_C.j))
            entry[name] = bool(out is not None and out.success)
            entry[f"{name}_reason"] = out.reason if out is not None else "unreachable"
            entry[f"{name}_touch"] = _touch(out)
            entry[f"{name}_fit_s"] = fit_time
            if fit is not None:
                entry[f"{name}_terms"] = {k: float(v[0]) for k, v in fit.terms.items()}
                entry[f"{name}_map_m"] = float(fit.terms["map"][0]) / max(1, int(fit.pads.sum()))
            if fit is None:  # the synthesis energy's terms of the executed grasp, the map's pads in contact
                sdf = sdf or CloudSDF(np.asarray(cloud_C, dtype=float))
                energy, terms = plain.energies(sdf, [best_C], targets, table_z=table_z_C)
                entry[f"{name}_terms"] = {"energy": float(energy[0]), **{k: float(v[0]) for k, v in terms.items()}}
            entry[f"{name}_start_pos_err_m"] = float(np.linalg.norm(start_C.p - target_C.p))
            entry[f"{name}_fit_pos_err_m"] = float(np.linalg.norm(best_C.p - target_C.p))
        row["maps"].append(entry)
    row["synthesized_run"] = len(order)
    row["synthesized_lifted"] = len(successes)
    return row


def _target_depths(cloud_C, targets: dict) -> dict:
    """pad id -> how far below the cloud's top its decoder target lies, as a fraction of the cloud's height."""
    z = np.asarray(cloud_C)[:, 2]
    top, height = float(z.max()), max(float(np.ptp(z)), 1e-9)
    return {int(k): (top - float(p[2])) / height for k, p in targets.items()}


def load_ik_variants(text: str) -> dict:
    """name -> MapDecoderConfig from YAML text mapping names to field overrides, e.g.
    "{n45: {normal_tolerance: 0.785}, w100n45: {root_position_weight: 100, normal_tolerance: 0.785}}"."""
    import yaml
    from pydrake.common.yaml import yaml_load_typed

    from adadex_drake.planning.map_decoder import MapDecoderConfig
    if not text.strip():
        return {}
    try:
        entries = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ValueError(f"--ik-variants is not YAML: {e}") from None
    if not isinstance(entries, dict) or not all(isinstance(v, dict) for v in entries.values()):
        raise ValueError(f"--ik-variants must map names to MapDecoderConfig fields, got {text!r}")
    if not all(isinstance(name, str) for name in entries):  # YAML reads a bare off / on / no / yes as a bool
        raise ValueError(f"--ik-variants: the names must be strings, got {list(entries)} (quote off, on, yes, no)")
    return {name: yaml_load_typed(schema=MapDecoderConfig, data=yaml.safe_dump(fields),
                                       defaults=MapDecoderConfig()).validate() for name, fields in entries.items()}


def load_fit_config(text: str):
    """A ContactFitConfig from YAML text ("" = the defaults), e.g. "w_map: 100" or "synthesis: {w_force_closure: 0}"."""
    from pydrake.common.yaml import yaml_load_typed

    from adadex_drake.planning.contact_fit import ContactFitConfig
    if not text.strip():
        return ContactFitConfig()
    return yaml_load_typed(schema=ContactFitConfig, data=text, defaults=ContactFitConfig()).validate()


def _touch(rec) -> dict | None:
    """What the pads felt at the pre-lift moment of an executed attempt: which pads (ids), total force (N)."""
    if rec is None:
        return None
    return {"pads": [int(k) + 1 for k in np.flatnonzero(np.asarray(rec.in_contact) > 0)],
            "force": float(np.sum(rec.force)), "palm_height": float(rec.state[2])}


def _task(args):
    return run_scene(*args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--split", default="unseen_objects")
    p.add_argument("--objects", help="comma-separated registry names (overrides --split)")
    p.add_argument("--placements", type=int, default=2, help="scenes per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--synth-pool", type=int, default=24)
    p.add_argument("--synth-run", type=int, default=6,
                   help="synthesized grasps executed per scene (0: only the heuristic's map is fitted)")
    p.add_argument("--maps", type=int, default=2, help="measured maps fitted per scene at most")
    p.add_argument("--fit-config", default="", help="ContactFitConfig overrides as YAML, e.g. 'w_map: 100'")
    p.add_argument("--decoder", choices=("fit", "ik"), default="fit",
                   help="fit: ContactMapFitter (energy); ik: ContactMapDecoder (pads on the regions by IK)")
    p.add_argument("--root-weights", default="0",
                   help="ik decoder: comma-separated pulls of the palm position towards the start (per m^2, "
                        "MapDecoderConfig.root_position_weight); each is decoded and executed (0: 'perturbed', "
                        "others 'perturbed_wW')")
    p.add_argument("--ik-variants", default="",
                   help="ik decoder: more settings, YAML name -> MapDecoderConfig fields, e.g. "
                        "\"{n45: {normal_tolerance: 0.785}}\" (rows 'perturbed_NAME', 'cold_NAME')")
    p.add_argument("--undecoded", action="store_true",
                   help="also execute the perturbed start itself, not decoded ('perturbed_undecoded')")
    p.add_argument("--no-cold", action="store_true", help="skip the decodes from the heuristic grasp ('cold')")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, required=True, help="JSON lines, one per scene (resumed)")
    args = p.parse_args(argv)
    from adadex_drake.objects.registry import list_objects
    objects = args.objects.split(",") if args.objects else [e.name for e in list_objects(args.split)]
    done = done_scenes(args.out)
    load_fit_config(args.fit_config)  # a bad override fails here, not in every scene
    try:
        load_ik_variants(args.ik_variants)
    except (ValueError, RuntimeError) as e:
        p.error(str(e))
    root_weights = tuple(float(w) for w in args.root_weights.split(","))
    if any(not (np.isfinite(w) and w >= 0) for w in root_weights):
        p.error(f"--root-weights must be finite and >= 0, got {args.root_weights}")
    tasks = [(o, k, args.seed, args.synth_pool, args.synth_run, args.maps, args.fit_config, args.decoder,
              root_weights, args.ik_variants, args.undecoded, not args.no_cold)
             for k in range(args.placements) for o in objects if (o, k) not in done]
    print(f"{len(tasks)} scene(s) to run, {len(done)} done -> {args.out}", file=sys.stderr)
    run_scenes(_task, tasks, args.out, workers=args.workers, describe=lambda row: (
        f"{row['object']} #{row['placement']}: heuristic {row['heuristic']}, "
        f"{row['synthesized_lifted']}/{row['synthesized_run']} synthesized lifted, "
        f"lifted per map {[''.join('+' if m[k] else '-' for k in sorted(_decoded_keys(m))) for m in row['maps']]}"))
    summarize(args.out)
    return 0


def _decoded_keys(entry: dict) -> list:
    """The names of an entry's executed grasps ("perturbed", "cold_w100", ...) that have an outcome."""
    return [k[:-len("_fit_s")] for k in entry if k.endswith("_fit_s") and entry.get(k[:-len("_fit_s")]) is not None]


def summarize(path: Path) -> None:
    rows = scene_rows(path)
    with_map = [r for r in rows if r["maps"]]
    print(f"{len(rows)} scenes, {len(with_map)} with a measured map")
    if not with_map:
        return
    h = np.mean([bool(r["heuristic"]) for r in with_map])
    print(f"heuristic on those scenes: {100 * h:.0f}% ({len(with_map)} scenes); on all: "
          f"{100 * np.mean([bool(r['heuristic']) for r in rows]):.0f}% ({len(rows)})")
    starts = sorted({k[:-len("_fit_s")] for r in with_map for m in r["maps"] for k in m if k.endswith("_fit_s")})
    for source in ("synthesis", "heuristic"):
        for start in starts:
            fits = [m[start] for r in with_map for m in r["maps"]
                    if m.get("source", "synthesis") == source and m.get(start) is not None]
            if not fits:
                continue
            t = [m[f"{start}_fit_s"] for r in with_map for m in r["maps"] if f"{start}_fit_s" in m]
            print(f"fitted to the measured maps of {source} successes, {start} start: {100 * np.mean(fits):.0f}% "
                  f"of {len(fits)} fits (fit {np.mean(t):.2f} s)")

if __name__ == "__main__":
    sys.exit(main())
