"""What to fly: mission files (TOML), their schema, trajectories and the sequencer.

``load_mission("pick-and-place")`` loads a built-in mission, ``load_mission("swoop-grasp:case2")``
one variant of it (a bare ``"swoop-grasp"`` is its first variant), and
``load_mission("path/to/file.toml", variant=...)`` a file. Loading parses the file
(:mod:`missions.schema`) and plans the whole timeline against the mission's limits (and the
vehicle's geofence and joint limits when ``vehicle`` is given), so a mission that loads is
flyable from its nominal start; :class:`~missions.sequencer.MissionSequencer` checks again from
the measured start before arming.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from companion.config import VehicleConfig
from companion.errors import MissionError
from companion.validation import read_text_file

from .schema import Mission, MissionObject, parse_mission_text
from .sequencer import MissionSequencer, validate_timeline

__all__ = ["Mission", "MissionObject", "MissionSequencer", "builtin_missions", "load_mission"]

_VARIANT_SEPARATOR = ":"


def _builtin_dir() -> Path:
    return Path(str(resources.files("missions") / "builtin"))


def _builtin_files() -> dict[str, Path]:
    return {p.stem: p for p in sorted(_builtin_dir().glob("*.toml"))}


def builtin_missions() -> dict[str, str]:
    """The shipped missions, one entry per variant: the name ``load_mission`` accepts → description."""
    listing = {}
    for stem, path in _builtin_files().items():
        mission = parse_mission_text(path.read_text(encoding="utf-8"), f"builtin:{stem}")
        for variant in mission.variants or (None,):
            name = f"{stem}{_VARIANT_SEPARATOR}{variant}" if variant else stem
            listing[name] = f"{mission.description} ({variant})" if variant else mission.description
    return listing


def load_mission(name_or_path: str | Path, variant: str | None = None, vehicle: VehicleConfig | None = None) -> Mission:
    """A validated mission: a built-in name (``name`` or ``name:variant``) or a TOML file path."""
    text, source, variant = _read(name_or_path, variant)
    mission = parse_mission_text(text, source, variant)
    try:
        validate_timeline(mission, vehicle=vehicle)
    except MissionError as exc:
        raise MissionError(f"{source}: {exc}") from None
    return mission


def _is_builtin_name(name: str) -> bool:
    return not name.endswith(".toml") and "/" not in name and "\\" not in name


def _read(name_or_path: str | Path, variant: str | None) -> tuple[str, str, str | None]:
    """(TOML text, source name, variant) of a built-in name or a file path."""
    if isinstance(name_or_path, str) and _is_builtin_name(name_or_path):
        stem, _, named_variant = name_or_path.partition(_VARIANT_SEPARATOR)
        if named_variant and variant is not None and variant != named_variant:
            raise MissionError(f"variant = {variant!r}: conflicts with {name_or_path!r}")
        files = _builtin_files()
        if stem not in files and Path(name_or_path).exists():
            return read_text_file("mission file", name_or_path, MissionError), name_or_path, variant
        if stem not in files:
            raise MissionError(f"mission {name_or_path!r}: no such built-in mission (built-in: {', '.join(builtin_missions())})")
        return files[stem].read_text(encoding="utf-8"), f"builtin:{stem}", named_variant or variant
    path = Path(name_or_path)
    return read_text_file("mission file", path, MissionError), str(path), variant
