"""Where the shipped configuration lives: the source tree, or ``share/<pkg>/config`` of an install."""

from __future__ import annotations

from pathlib import Path

_REPO_CONFIG = Path(__file__).resolve().parents[2] / "config"
#: the packages that install part of config/ under share/<package>/config, in search order (each its own files:
#: scenarios and planner.yaml; tracker.yaml and the models; bridge.yaml, vehicle_sim.yaml, the DBC, layouts)
CONFIG_PACKAGES = ("idc_planning", "idc_control", "idc_bridge")


def config_dir(package: str = "idc_planning") -> Path:
    """The ``config`` folder of ``package``: the repository's (every package's files) when run from the source
    tree, else ``share/<package>/config`` of the install."""
    if _REPO_CONFIG.is_dir():
        return _REPO_CONFIG
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(package)) / "config"
    except Exception as exc:  # noqa: BLE001 - any lookup failure means the same to the user
        raise FileNotFoundError(
            f"no config folder: not at {_REPO_CONFIG} and {package} is not installed ({exc})"
        ) from exc


def config_dirs() -> tuple[Path, ...]:
    """Every folder :func:`resolve_config` looks in: the repository's, or each installed package's share."""
    if _REPO_CONFIG.is_dir():
        return (_REPO_CONFIG,)
    found, errors = [], []
    for package in CONFIG_PACKAGES:
        try:
            found.append(config_dir(package))
        except FileNotFoundError as exc:
            errors.append(str(exc))
    if not found:
        raise FileNotFoundError("; ".join(errors))
    return tuple(found)


def resolve_config(path: str | Path) -> Path:
    """An absolute or cwd-relative path if it exists, else a path relative to a config folder
    (:func:`config_dirs`: the repository's, or each installed package's share).

    ``scenarios/crossroad.yaml`` and ``crossroad`` (a scenario name) both resolve.
    """
    p = Path(path)
    if p.exists():
        return p
    bases = config_dirs()
    for base in bases:
        for cand in (base / p, base / "scenarios" / p, base / "scenarios" / f"{p}.yaml"):
            if cand.exists():
                return cand
    raise FileNotFoundError(
        f"{path}: no such file (also looked in {', '.join(str(b) for b in bases)} and their scenarios/)"
    )


DEFAULT_SCENARIO = "scenarios/crossroad.yaml"
