"""Suite "libero-spatial": LIBERO's libero_spatial benchmark, evaluated as `libero-object` is (LIBERO's init
states, instructions and success check; 220 steps after 10 settle steps; `dit_policy.eval.suites.libero_object`
has the protocol). Needs `pip install -e ".[libero]"` to run; listing and looking it up do not.

Every task is "pick up the black bowl <where> and place it on the plate" in one kitchen scene with two black
bowls: only the instruction's spatial phrase says which bowl, so a state-only policy must read it (the "scene"
state lists both bowls in fixed slots, never which one is asked for). The expert (`dit-eval --policy expert`,
`dit-data generate libero-spatial`) is `libero_expert.PlaceOnExpert`: it pinches the bowl's rim and sets it on
the plate. Held-out paraphrases keep each location's meaning in other words; they never appear in demos.
"""

from __future__ import annotations

from dit_policy.eval.suites.libero_object import LiberoSuite

__all__ = ["LIBERO_SPATIAL_TASKS", "SUITE"]

_PLACE = "pick up the black bowl {} and place it on the plate"
# where the bowl is (LIBERO's phrase) -> held-out paraphrases of the whole instruction
_WHERE: dict[str, tuple[str, str]] = {
    "between the plate and the ramekin": (
        "grab the black bowl that sits between the plate and the ramekin and put it on the plate",
        "the black bowl in between the ramekin and the plate goes onto the plate"),
    "next to the ramekin": (
        "take the black bowl beside the ramekin and set it on the plate",
        "move the black bowl that is by the ramekin onto the plate"),
    "from table center": (
        "lift the black bowl in the middle of the table and put it onto the plate",
        "the black bowl at the centre of the table goes on the plate"),
    "on the cookie box": (
        "take the black bowl resting on the cookie box and set it on the plate",
        "move the black bowl off the box of cookies onto the plate"),
    "in the top drawer of the wooden cabinet": (
        "get the black bowl out of the wooden cabinet's top drawer and put it on the plate",
        "take the black bowl from the cabinet's upper drawer and set it on the plate"),
    "on the ramekin": (
        "grab the black bowl sitting on top of the ramekin and move it onto the plate",
        "lift the black bowl off the ramekin and place it on the plate"),
    "next to the cookie box": (
        "take the black bowl beside the cookie box and put it on the plate",
        "move the black bowl that is by the box of cookies onto the plate"),
    "on the stove": (
        "lift the black bowl off the stove and set it on the plate",
        "take the black bowl that sits on the stove and put it onto the plate"),
    "next to the plate": (
        "grab the black bowl beside the plate and put it onto the plate",
        "move the black bowl that is by the plate onto it"),
    "on the wooden cabinet": (
        "take the black bowl from the top of the wooden cabinet and set it on the plate",
        "lift the black bowl off the wooden cabinet and place it on the plate"),
}
INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    _PLACE.format(w).replace(" ", "_"): ((_PLACE.format(w),), heldout) for w, heldout in _WHERE.items()
}
LIBERO_SPATIAL_TASKS: tuple[str, ...] = tuple(INSTRUCTIONS)  # LIBERO's order

SUITE = LiberoSuite("libero-spatial", LIBERO_SPATIAL_TASKS, INSTRUCTIONS)
