"""The SMAX family's maps and entity layout: SMAC map names, unit types, token widths, the paper's task lists.

Pure data and parsing (no JAX): :func:`parse_map` reads a SMAC map name, :func:`smax_layout` gives
the entity layout every map of the family shares token widths with.
"""

from __future__ import annotations

import re

from sb3_mattar.common.layout import EntityGroup, EntityLayout

# SMAX's unit types, in SMAX's index order; the one-hot in every token runs over all six.
SMAX_UNIT_TYPES = ("marine", "marauder", "stalker", "zealot", "zergling", "hydralisk")
# SMAC's map-name letters -> SMAX unit type index
_UNIT_LETTERS = {"m": 0, "s": 2, "z": 3}
N_UNIT_TYPES = len(SMAX_UNIT_TYPES)
N_BASIC_ACTIONS = 5  # SMAX: 0-3 move (diagonal directions rotated), 4 stop; attacks follow
STOP_ACTION = 4  # the no-op of a dead agent
OWN_WIDTH = 5 + N_UNIT_TYPES
UNIT_WIDTH = 9 + N_UNIT_TYPES
STATE_UNIT_WIDTH = 7 + N_UNIT_TYPES
DEFAULT_EPISODE_LIMIT = 100  # SMAX's max_steps

# The paper's maps that SMAX can express (Tables 1 and 3; 3s4z and 3s5z_vs_3s7z from Table 6 / Figure 4).
SMAX_MARINE_MAPS = (
    "3m", "4m", "5m", "6m", "7m", "8m", "9m", "10m",
    "4m_vs_5m", "5m_vs_6m", "6m_vs_7m", "7m_vs_8m", "8m_vs_9m", "9m_vs_10m", "10m_vs_11m", "10m_vs_12m",
)  # fmt: skip
SMAX_SZ_MAPS = ("1s8z", "1s9z", "2s3z", "2s8z", "2s9z", "3s4z", "3s5z", "3s5z_vs_3s6z", "3s5z_vs_3s7z", "7s3z")
SMAX_MAPS = SMAX_MARINE_MAPS + SMAX_SZ_MAPS

# Transfer profiles: the paper's source tasks and its unseen tasks (Table 3: marines, Table 1: stalkers/zealots).
SMAX_MARINE_SOURCES = ("5m", "5m_vs_6m", "8m_vs_9m", "10m_vs_11m")
SMAX_MARINE_UNSEEN = ("3m", "4m", "4m_vs_5m", "6m", "6m_vs_7m", "7m", "7m_vs_8m", "8m", "9m", "9m_vs_10m", "10m", "10m_vs_12m")
SMAX_SZ_SOURCES = ("2s3z", "3s5z", "3s5z_vs_3s6z")
SMAX_SZ_UNSEEN = ("1s8z", "1s9z", "2s8z", "2s9z", "7s3z")
# also unseen in the paper, outside Table 1: Table 6 (3s4z) and Figure 4c (3s5z_vs_3s7z)
SMAX_SZ_EXTRA_UNSEEN = ("3s4z", "3s5z_vs_3s7z")
SMAX_FAMILIES = {
    "smax-marines": {"sources": SMAX_MARINE_SOURCES, "unseen": SMAX_MARINE_UNSEEN},
    "smax-sz": {"sources": SMAX_SZ_SOURCES, "unseen": SMAX_SZ_UNSEEN},
}

INSTALL_HINT = "SMAX needs JaxMARL: pip install 'sb3_mattar[smax]'"


def smax_env_id(map_name: str) -> str:
    """The gymnasium id of a SMAX map, e.g. ``mattar/SMAX-3m-v0``."""
    return f"mattar/SMAX-{map_name}-v0"


# -- map names -------------------------------------------------------------------------------------
def parse_map(map_name: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Unit types (SMAX indices) of the allies and the enemies of a SMAC-style map name.

    ``"5m_vs_6m"`` -> 5 marines against 6; ``"2s3z"`` -> 2 stalkers and 3 zealots on each side.

    :param map_name: a map name made of ``<count><m|s|z>`` parts, optionally ``<allies>_vs_<enemies>``.
    :return: ``(ally unit types, enemy unit types)``
    """
    if not isinstance(map_name, str):
        raise TypeError(f"map_name must be a str, got {type(map_name).__name__}")
    if map_name.upper().startswith("MMM"):
        raise ValueError(
            f"SMAX cannot express the MMM series ({map_name!r}): it needs medivacs (healing units), "
            f"and SMAX has no medivac. SMAX unit types: {', '.join(SMAX_UNIT_TYPES)}"
        )
    sides = map_name.split("_vs_")
    if len(sides) > 2 or not all(re.fullmatch(r"(\d+[msz])+", side) for side in sides):
        raise ValueError(
            f"unknown SMAX map {map_name!r}: expected SMAC-style names like '3m', '5m_vs_6m', '2s3z', "
            f"'3s5z_vs_3s6z' (letters m marine, s stalker, z zealot); the paper's maps: {', '.join(SMAX_MAPS)}"
        )
    teams = tuple(_parse_team(side) for side in sides)
    allies, enemies = teams if len(teams) == 2 else (teams[0], teams[0])
    if not allies or not enemies:
        raise ValueError(f"SMAX map {map_name!r} needs at least one unit on each side")
    return allies, enemies


def _parse_team(spec: str) -> tuple[int, ...]:
    types: list[int] = []
    for count, letter in re.findall(r"(\d+)([msz])", spec):
        types += [_UNIT_LETTERS[letter]] * int(count)
    return tuple(types)


def smax_layout(map_name: str) -> EntityLayout:
    """The entity layout of a SMAX map (needs no JAX)."""
    allies, enemies = parse_map(map_name)
    n_allies, n_enemies = len(allies), len(enemies)
    return EntityLayout(
        n_agents=n_allies,
        own_width=OWN_WIDTH,
        obs_groups=(EntityGroup("ally", n_allies - 1, UNIT_WIDTH), EntityGroup("enemy", n_enemies, UNIT_WIDTH)),
        state_groups=(EntityGroup("agent", n_allies, STATE_UNIT_WIDTH), EntityGroup("enemy", n_enemies, STATE_UNIT_WIDTH)),
        n_basic_actions=N_BASIC_ACTIONS,
        target_group="enemy",
        agent_state_group="agent",
    )
