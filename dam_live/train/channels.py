"""Choosing the channels a model is trained on: by group or by name.

A channel specification is a comma-separated list of group names and
channel names, e.g. ``"mouth"``, ``"JawOpen,MouthClose"`` or
``"mouth,BrowInnerUp"``. Groups select the blend shapes *present in the
data* whose names start with one of the group's prefixes:

========  ==========================================================
group     prefixes
========  ==========================================================
mouth     Jaw, Mouth, Cheek, Tongue (everything speech moves)
jaw       Jaw
lips      Mouth
eyes      Eye
brows     Brow
all       every channel in the data
========  ==========================================================

Channel names are matched in any spelling the capture readers accept
(``jawOpen``, ``jaw_open``); the result keeps the data's order.
"""

from __future__ import annotations

from typing import Sequence

from ..errors import ConfigError

__all__ = ["CHANNEL_GROUPS", "resolve_channels", "MAIN_CHANNELS"]

#: Group name -> name prefixes of its channels.
CHANNEL_GROUPS: dict[str, tuple[str, ...]] = {
    "mouth": ("Jaw", "Mouth", "Cheek", "Tongue"),
    "jaw": ("Jaw",),
    "lips": ("Mouth",),
    "eyes": ("Eye",),
    "brows": ("Brow",),
    "all": ("",),
}

#: The channels the evaluation reports one by one; a pair of names is
#: reported as the average of its Left and Right channels.
MAIN_CHANNELS: dict[str, tuple[str, ...]] = {
    "JawOpen": ("JawOpen",),
    "MouthClose": ("MouthClose",),
    "MouthPucker": ("MouthPucker",),
    "MouthFunnel": ("MouthFunnel",),
    "MouthSmile": ("MouthSmileLeft", "MouthSmileRight"),
    "MouthStretch": ("MouthStretchLeft", "MouthStretchRight"),
}


def _key(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


def resolve_channels(spec: str | Sequence[str] | None, available: Sequence[str]) -> tuple[str, ...]:
    """The channels of *available* selected by *spec*.

    Parameters
    ----------
    spec : str, sequence of str or None
        Comma-separated groups and names (see the module docstring), or a
        sequence of them; ``None`` means ``"mouth"``.
    available : sequence of str
        The channels the data has, in its order.

    Returns
    -------
    tuple of str
        Selected channels in the order of *available*, without duplicates.

    Raises
    ------
    ConfigError
        A name the data does not have, a group that selects nothing, or an
        empty selection.
    """
    if spec is None:
        spec = "mouth"
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s).strip() for s in spec]
    items = [s for s in items if s]
    if not items:
        raise ConfigError("no channels given: use a group (mouth, jaw, lips, eyes, brows, all) or names")
    by_key = {_key(name): name for name in available}
    chosen: set[str] = set()
    for item in items:
        group = CHANNEL_GROUPS.get(item.lower())
        if group is not None:
            found = [name for name in available if name.startswith(group)]
            if not found:
                raise ConfigError(f"channel group {item!r} selects none of the data's channels")
            chosen.update(found)
            continue
        key = _key(item)
        # Accept the capture readers' short suffixes (mouthSmile_L).
        for short, long in (("l", "left"), ("r", "right")):
            if key not in by_key and key.endswith(short) and key[:-1] + long in by_key:
                key = key[:-1] + long
        if key not in by_key:
            raise ConfigError(
                f"channel {item!r} is not in the data (groups: {', '.join(CHANNEL_GROUPS)}; "
                f"channels: {', '.join(available[:8])}{', ...' if len(available) > 8 else ''})"
            )
        chosen.add(by_key[key])
    return tuple(name for name in available if name in chosen)
