"""State layouts, shared by the env modules: one robot's envs can offer several state vectors (MetaWorld full |
proprio, OGBench scene | relative, PushT's layouts, LIBERO proprio | scene | privileged), each served as its own
embodiment, since a policy must never mix them."""

from __future__ import annotations

from collections.abc import Callable, Sequence


def check_layout(layout: str, layouts: Sequence[str], robot: str) -> str:
    """`layout` if it is one of `layouts`; else ValueError naming it and the known ones (`robot`: "MetaWorld")."""
    if layout not in layouts:
        raise ValueError(f"unknown {robot} state layout '{layout}', expected one of {list(layouts)}")
    return layout


def layout_of(name: str, layouts: Sequence[str], embodiment: Callable[[str], dict], robot: str) -> str:
    """The layout whose embodiment spec (`embodiment(layout)`) is named `name`; ValueError for another robot's."""
    for layout in layouts:
        if embodiment(layout)["name"] == name:
            return layout
    article = "an" if robot[:1].upper() in "AEIOU" else "a"
    raise ValueError(f"'{name}' is not {article} {robot} embodiment, expected one of "
                     f"{[embodiment(x)['name'] for x in layouts]}")
