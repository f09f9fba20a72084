"""Configuration of the simulated tactile pads and of the tactile -> point-cloud mapping (paper Sec. 3.6).

:class:`TactileConfig` is plain data that a YAML scenario can carry. It loads with
``pydrake.common.yaml.yaml_load_typed(schema=TactileConfig, data=...)``; because ``yaml_load_typed`` builds
the default object and then *assigns* the loaded fields (bypassing ``__post_init__``), use
:func:`load_tactile_config` (which validates) or call :meth:`TactileConfig.validate` after loading.

Units: newtons, metres, seconds. This module is a leaf of the package (it imports only pydrake's YAML
loader) so configuration can be loaded without building a diagram.
"""

# No `from __future__ import annotations` here: yaml_load_typed reads the dataclass field types at run
# time and does not resolve string annotations.
import math
from dataclasses import dataclass

from pydrake.common.yaml import yaml_load_typed

__all__ = ["TactileConfig", "load_tactile_config"]


@dataclass
class TactileConfig:
    """Parameters of :class:`adadex_drake.systems.tactile_sensor.TactileSensor` and
    :class:`adadex_drake.systems.tactile_mapper.TactilePointCloudMapper`.

    A pad's reading is its normal contact force f (N). From it:
    ``in_contact = f > contact_threshold`` and ``intensity c = clip(f / saturation_force, 0, 1)``.
    """

    #: Force above which a pad counts as touching, N. 0.01 N is the paper's value (Sec. 3.6, "If the force
    #: on a finger exceeds a predefined threshold (0.01N in our experiments), that finger is marked as
    #: active"). It is far below any load that holds an object, so it only rejects numerical dust.
    contact_threshold: float = 0.01

    #: Normal force at which the intensity saturates at 1, N. 10 N is a firm fingertip grip: the hand's
    #: PD gains (see `adadex_drake.hand.spec`) give ~10-15 N at a fingertip when a flexion target lies
    #: 0.3 rad past contact, about a real ShadowHand's rated fingertip force. Typical holding forces of
    #: 1-5 N then map to intensities 0.1-0.5, keeping resolution where grasps live.
    saturation_force: float = 10.0

    #: Object points within this distance of an active pad's contact point get that pad's id, m. 12 mm
    #: is about a distal pad's half-length (26 mm tip) and covers the ~6 mm-radius patch of a 5 N press
    #: with margin for the cloud's sampling: a 1024-point cloud of a 6 cm object has ~4.5 mm spacing, so
    #: ~20 points fall inside. It is below the 22 mm spacing of neighbouring fingertips, so two adjacent
    #: fingers' regions overlap only at their edges (ties go to the nearer pad).
    mapping_radius: float = 0.012

    #: Tactile sampling period, s; outputs are zero-order held between samples. 0.01 s = 100 Hz, two
    #: 5 ms physics steps per sample: faster than any grasp-phase decision and cheap enough for the
    #: ~1 ms Python loop over contact-surface faces each sample costs.
    period: float = 0.01

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "TactileConfig":
        """Checks every field; raises ValueError naming the bad one."""
        for name in ("contact_threshold", "saturation_force", "mapping_radius", "period"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"TactileConfig.{name} must be a number, got {value!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"TactileConfig.{name} must be finite, got {value}")
            setattr(self, name, value)
        if self.contact_threshold < 0:
            raise ValueError(f"TactileConfig.contact_threshold must be >= 0 N, got {self.contact_threshold}")
        for name in ("saturation_force", "mapping_radius", "period"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TactileConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.saturation_force <= self.contact_threshold:
            raise ValueError(
                f"TactileConfig.saturation_force ({self.saturation_force} N) must exceed contact_threshold "
                f"({self.contact_threshold} N), or every active pad would read intensity 1"
            )
        return self


def load_tactile_config(*, data: str | None = None, filename: str | None = None,
                        child_name: str | None = None) -> TactileConfig:
    """Loads a :class:`TactileConfig` from YAML text or a file, validated.

    Fields missing from the YAML keep their defaults; unknown fields are errors (``yaml_load_typed``'s
    behaviour). ``child_name`` selects a sub-mapping, e.g. ``"tactile"`` inside a scenario file.
    """
    if (data is None) == (filename is None):
        raise ValueError("load_tactile_config: pass exactly one of data= or filename=")
    config = yaml_load_typed(schema=TactileConfig, data=data, filename=filename, child_name=child_name,
                             defaults=TactileConfig())
    config.validate()
    return config
