"""Suite "libero-goal": LIBERO's libero_goal benchmark, evaluated as `libero-object` is (LIBERO's init states,
instructions and success check; 300 steps after 10 settle steps; `dit_policy.eval.suites.libero_object` has the
protocol). Needs `pip install -e ".[libero]"` to run; listing and looking it up do not.

Ten tasks in ONE kitchen layout (a bowl, a plate, cream cheese, a wine bottle, a cabinet, a stove, a wine
rack): only the instruction says which task, so a "scene"-state policy must read it. The expert (`dit-eval --policy expert`, `dit-data generate libero`)
is `libero_goal_expert.GoalExpert`: a plan of skills read from the task's bddl goal. Held-out paraphrases keep
each instruction's meaning in other words; they never appear in demos.
"""

from __future__ import annotations

from dit_policy.eval.suites.libero_object import LiberoSuite

__all__ = ["LIBERO_GOAL_TASKS", "SUITE", "instructions_of"]

# task -> (LIBERO's instruction, held-out paraphrases of it)
_GOAL: dict[str, tuple[str, tuple[str, str]]] = {
    "open_the_middle_drawer_of_the_cabinet": ("open the middle drawer of the cabinet", (
        "pull the cabinet's middle drawer open", "slide out the drawer in the middle of the cabinet")),
    "put_the_bowl_on_the_stove": ("put the bowl on the stove", (
        "set the black bowl down on the stove", "move the bowl onto the cooktop")),
    "put_the_wine_bottle_on_top_of_the_cabinet": ("put the wine bottle on top of the cabinet", (
        "place the bottle of wine up on the cabinet", "set the wine bottle onto the cabinet's top")),
    "open_the_top_drawer_and_put_the_bowl_inside": ("open the top drawer and put the bowl inside", (
        "pull out the upper drawer and place the bowl in it", "slide the top drawer open, then set the bowl into it")),
    "put_the_bowl_on_top_of_the_cabinet": ("put the bowl on top of the cabinet", (
        "place the black bowl up on the cabinet", "set the bowl onto the cabinet's top")),
    "push_the_plate_to_the_front_of_the_stove": ("push the plate to the front of the stove", (
        "slide the plate over to just in front of the stove", "shove the plate until it sits before the stove")),
    "put_the_cream_cheese_in_the_bowl": ("put the cream cheese in the bowl", (
        "place the cream cheese box into the black bowl", "drop the cream cheese inside the bowl")),
    "turn_on_the_stove": ("turn on the stove", (
        "switch the stove on", "twist the stove's knob to start it")),
    "put_the_bowl_on_the_plate": ("put the bowl on the plate", (
        "set the black bowl onto the plate", "place the bowl down on top of the plate")),
    "put_the_wine_bottle_on_the_rack": ("put the wine bottle on the rack", (
        "place the bottle of wine onto the wine rack", "set the wine bottle up on the rack")),
}



def instructions_of(table: dict) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    """task -> ((LIBERO's instruction,), held-out paraphrases) of a {task: (instruction, paraphrases)} table."""
    return {task: ((text,), heldout) for task, (text, heldout) in table.items()}


LIBERO_GOAL_TASKS: tuple[str, ...] = tuple(_GOAL)  # LIBERO's order
SUITE = LiberoSuite("libero-goal", LIBERO_GOAL_TASKS, instructions_of(_GOAL))
