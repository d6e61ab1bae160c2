"""Suite "libero-10" (LIBERO-Long): LIBERO's libero_10 benchmark, evaluated as `libero-object` is (LIBERO's init
states, instructions and success check; 520 steps after 10 settle steps; `dit_policy.eval.suites.libero_object`
has the protocol). Needs `pip install -e ".[libero]"` to run; listing and looking it up do not.

Ten long tasks of two subtasks each, in eight scenes (LIBERO's task names start with the scene). The expert
(`dit-eval --policy expert`, `dit-data generate libero`) is `libero_goal_expert.GoalExpert`, as for libero-goal.
Held-out paraphrases keep each instruction's meaning in other words; they never appear in demos.
"""

from __future__ import annotations

from dit_policy.eval.suites.libero_goal import instructions_of
from dit_policy.eval.suites.libero_object import LiberoSuite

__all__ = ["LIBERO_10_TASKS", "SUITE"]

# task -> (LIBERO's instruction, held-out paraphrases of it)
_TEN: dict[str, tuple[str, tuple[str, str]]] = {
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket": (
        "put both the alphabet soup and the tomato sauce in the basket", (
            "drop the alphabet soup can and the tomato sauce can into the basket",
            "place the tomato sauce and the alphabet soup inside the basket")),
    "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket": (
        "put both the cream cheese box and the butter in the basket", (
            "place the butter and the cream cheese into the basket",
            "move the cream cheese box and the butter box inside the basket")),
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it": (
        "turn on the stove and put the moka pot on it", (
            "switch the stove on, then set the moka pot on top of it",
            "start the stove and place the coffee pot onto it")),
    "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it": (
        "put the black bowl in the bottom drawer of the cabinet and close it", (
            "place the black bowl into the cabinet's lowest drawer, then shut the drawer",
            "set the bowl inside the bottom drawer and push it closed")),
    "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate": (
        "put the white mug on the left plate and put the yellow and white mug on the right plate", (
            "set the white mug onto the plate on the left and the yellow-and-white mug onto the one on the right",
            "place the white cup on the left plate, then the yellow and white cup on the right plate")),
    "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy": (
        "pick up the book and place it in the back compartment of the caddy", (
            "lift the book and put it into the caddy's rear compartment",
            "take the book and slot it into the back section of the caddy")),
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate": (
        "put the white mug on the plate and put the chocolate pudding to the right of the plate", (
            "set the white mug onto the plate and place the chocolate pudding on the plate's right side",
            "place the white cup on the plate, then put the pudding box just right of the plate")),
    "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket": (
        "put both the alphabet soup and the cream cheese box in the basket", (
            "drop the alphabet soup can and the cream cheese into the basket",
            "place the cream cheese box and the alphabet soup inside the basket")),
    "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove": (
        "put both moka pots on the stove", (
            "set the two moka pots onto the stove", "place each of the coffee pots on the stove")),
    "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it": (
        "put the yellow and white mug in the microwave and close it", (
            "place the yellow-and-white mug inside the microwave, then shut its door",
            "set the yellow and white cup into the microwave and close the door")),
}


LIBERO_10_TASKS: tuple[str, ...] = tuple(_TEN)  # LIBERO's order
SUITE = LiberoSuite("libero-10", LIBERO_10_TASKS, instructions_of(_TEN))
