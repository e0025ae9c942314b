"""Where the shipped configuration lives: the source tree, or ``share/<pkg>/config`` of an install."""

from __future__ import annotations

from pathlib import Path

_REPO_CONFIG = Path(__file__).resolve().parents[2] / "config"


def config_dir() -> Path:
    """The ``config`` folder: the repository's when run from the source tree, else the installed share."""
    if _REPO_CONFIG.is_dir():
        return _REPO_CONFIG
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("idc_planning")) / "config"
    except Exception as exc:  # noqa: BLE001 - any lookup failure means the same to the user
        raise FileNotFoundError(
            f"no config folder: not at {_REPO_CONFIG} and idc_planning is not installed ({exc})"
        ) from exc


def resolve_config(path: str | Path) -> Path:
    """An absolute or cwd-relative path if it exists, else a path relative to :func:`config_dir`.

    ``scenarios/crossroad.yaml`` and ``crossroad`` (a scenario name) both resolve.
    """
    p = Path(path)
    if p.exists():
        return p
    base = config_dir()
    for cand in (base / p, base / "scenarios" / p, base / "scenarios" / f"{p}.yaml"):
        if cand.exists():
            return cand
    raise FileNotFoundError(f"{path}: no such file (also looked in {base} and {base / 'scenarios'})")


DEFAULT_SCENARIO = "scenarios/crossroad.yaml"
