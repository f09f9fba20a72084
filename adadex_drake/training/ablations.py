"""The ablations the evaluation compares (paper Sec. 4.3 and the supplementary), as one table.

Each entry says which of the four models it changes and how: constructor keyword arguments (merged over the
model's defaults and any ``--model-config``), the classifier class (``image``) or the adapter's pair metric.
An ablated model is trained into ``runs/NAME/<model>-<ablation>/``; models an ablation does not list are
shared with the base run (``runs/NAME/<model>/``), and ``train all --ablation X`` trains only the listed
ones. The adapter's classifier term uses ``classifier-<ablation>`` when the ablation also changes the
classifier, else the base ``classifier`` (a classifier and its adapter must read the same P_vt layout).

| ablation                  | cmap              | pose                  | classifier             | adapter                |
| ------------------------- | ----------------- | --------------------- | ---------------------- | ---------------------- |
| no_contact_ids_generation | contact_ids=False | contact_ids=False     |                        |                        |
| no_contact_ids_adaptation |                   |                       | contact_ids=False      | contact_ids=False      |
| object_only               |                   |                       | use_hand_cloud=False   |                        |
| no_tactile                |                   |                       | tactile_features=False | tactile_features=False |
| no_contact_map            |                   | use_contact_map=False |                        |                        |
| dense_tactile             |                   |                       | dense_tactile=True     | dense_tactile=True     |
| image                     |                   |                       | ImageGraspClassifier   |                        |
| pair_se3                  |                   |                       |                        | pairs metric "se3"     |
| pair_joints               |                   |                       |                        | pairs metric "joints"  |

``dense_tactile`` feeds the 8-column cloud ``x y z r g b k f`` built by the training code from the stored
P_vt (its k column) and the attempt's pad forces: f = force[k - 1] (N) for k > 0, else 0 (the model scales
it by ``force_scale`` and log1p, see `adadex_drake.models.common.P_VT_DENSE_COLUMNS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from adadex_drake.training.errors import TrainingError

MODELS = ("cmap", "pose", "classifier", "adapter")
#: models trained one at a time beside the four (not by `train all`, no ablations): the grasp-conditioned
#: contact map (`models.contact_map.ContactMapModel(condition_on_grasp=True)`).
EXTRA_MODELS = ("grasp_cmap",)


@dataclass(frozen=True)
class Ablation:
    description: str
    options: dict[str, dict] = field(default_factory=dict)  # model -> constructor keyword arguments
    image_classifier: bool = False  # the classifier is an ImageGraspClassifier
    pair_metric: str | None = None  # the adapter's pair metric (default "combined")

    @property
    def models(self) -> tuple[str, ...]:
        changed = set(self.options)
        if self.image_classifier:
            changed.add("classifier")
        if self.pair_metric:
            changed.add("adapter")
        return tuple(m for m in MODELS if m in changed)


ABLATIONS: dict[str, Ablation] = {
    "no_contact_ids_generation": Ablation(
        "w/o contact ID in generation: one 'contact' class in the contact map and the pose input",
        {"cmap": {"contact_ids": False}, "pose": {"contact_ids": False}}),
    "no_contact_ids_adaptation": Ablation(
        "w/o contact ID in adaptation: P_vt's k collapsed to contact / no contact (classifier and adapter)",
        {"classifier": {"contact_ids": False}, "adapter": {"contact_ids": False}}),
    "object_only": Ablation("object-only classifier: P_vt and s, no hand cloud",
                            {"classifier": {"use_hand_cloud": False}}),
    "no_tactile": Ablation("full point cloud w/o tactile: P_vt without k and c (classifier and adapter)",
                           {"classifier": {"tactile_features": False}, "adapter": {"tactile_features": False}}),
    "no_contact_map": Ablation("pose generator from P_obj alone (no contact map input)",
                               {"pose": {"use_contact_map": False}}),
    "dense_tactile": Ablation("per-point pad force (x y z r g b k f) instead of the 6-D intensity",
                              {"classifier": {"dense_tactile": True}, "adapter": {"dense_tactile": True}}),
    "image": Ablation("w/o PC: the classifier on rendered tactile images (ImageGraspClassifier)",
                      image_classifier=True),
    "pair_se3": Ablation("adapter trained on pairs of the se3 metric (no joint term)", pair_metric="se3"),
    "pair_joints": Ablation("adapter trained on pairs of the joints metric (no SE(3) term)",
                            pair_metric="joints"),
}


def get_ablation(name: str | None) -> Ablation | None:
    if name is None:
        return None
    try:
        return ABLATIONS[name]
    except KeyError:
        raise TrainingError(f"unknown ablation {name!r}; choose from {', '.join(ABLATIONS)}") from None


def applies_to(name: str | None, model: str) -> bool:
    """True when ablation `name` changes `model` (always True for no ablation)."""
    return name is None or model in get_ablation(name).models


def run_folder(model: str, ablation: str | None) -> str:
    """``<model>`` or ``<model>-<ablation>``: the sub-folder of the run directory."""
    return model if ablation is None else f"{model}-{ablation}"


def classifier_folder_for_adapter(ablation: str | None) -> str:
    """The classifier run folder whose checkpoint the adapter's classifier term uses."""
    return run_folder("classifier", ablation if ablation and applies_to(ablation, "classifier") else None)
