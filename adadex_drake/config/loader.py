"""Loading a config dataclass from a YAML file or string with `pydrake.common.yaml.yaml_load_typed`."""

from pathlib import Path

from pydrake.common.yaml import yaml_load_typed


def load_typed_config(schema, *, filename=None, data: str | None = None, default_path: Path | None = None,
                      what: str = "config file"):
    """Reads `schema` (a dataclass) from `filename` or the YAML string `data` (`default_path` when both are
    None); fields the YAML omits keep the dataclass defaults. Calls ``validate()`` when the class has one
    (`yaml_load_typed` bypasses ``__post_init__``). FileNotFoundError names a missing file as `what`."""
    if filename is None and data is None:
        filename = default_path
    if filename is not None:
        path = Path(filename)
        if not path.exists():
            raise FileNotFoundError(f"{what} {path} does not exist")
        cfg = yaml_load_typed(schema=schema, filename=str(path), defaults=schema())
    else:
        cfg = yaml_load_typed(schema=schema, data=data, defaults=schema())
    return cfg.validate() if hasattr(cfg, "validate") else cfg
