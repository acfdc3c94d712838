"""The real OpenStreetMap city networks shipped inside the eclipse-sumo wheel (sumo.md)."""

from __future__ import annotations

from pathlib import Path

from drift.errors import ConfigError

# name → path under $SUMO_HOME/tools/game (sumo.md "What the eclipse-sumo wheel holds")
NETWORKS: dict[str, str] = {
    "DRT": "DRT/osm.net.xml",  # Berlin, 1,911 junctions: arterials, multi-lane, 21 signals
    "A10KW": "A10KW/osm.net.xml",  # Berlin ring motorway area: merges, fast roads
    "bs3d": "bs3d/bs.net.xml",  # Braunschweig old town: narrow one-lane streets
    "fkk_in": "fkk_in/ingolstadt.net.xml.gz",  # Ingolstadt: wide multi-lane junctions
}


def sumo_home() -> Path:
    try:
        import sumo
    except ImportError:  # pragma: no cover - declared dependency
        raise ConfigError(
            "eclipse-sumo is not installed; run: pip install eclipse-sumo libsumo"
        ) from None
    return Path(sumo.SUMO_HOME)


def network_path(name: str) -> Path:
    """Path of a named network's .net.xml; unknown names fail with the valid list."""
    if name not in NETWORKS:
        raise ConfigError(
            f"unknown network {name!r}; valid networks: {', '.join(sorted(NETWORKS))}"
        )
    path = sumo_home() / "tools" / "game" / NETWORKS[name]
    if not path.exists():
        raise ConfigError(f"network {name!r} not found at {path}; reinstall eclipse-sumo")
    return path
