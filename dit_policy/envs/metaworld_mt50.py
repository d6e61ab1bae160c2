"""MetaWorld v3 MT50: its 50 task names (as metaworld 3.1.1 lists them in `metaworld.env_dict.MT50_V3`) and
the language instructions of the 37 tasks that neither MT10 nor wall3 already has.

`metaworld_env` merges these into its `INSTRUCTIONS` and gives the 37 their own reset-seed block; MT10's ten
tasks and the three wall tasks keep the instructions and seeds they already had, so MT10 and wall3 data stay
valid. The suite itself is `dit_policy.eval.suites.mt50` ("metaworld-mt50", demos under the name "mt50").
Every task is built the cheap way, one goal-observable env per task (`metaworld_env.make_env`), never
through `metaworld.MT50()` (about 47 s to build all 50 task sets).

The suite's scripted experts are MetaWorld's own (`metaworld.policies`, one per task), on the wall tasks
too: their single fixed route (`metaworld_env.make_expert(task, routes=False)`), not wall3's two-route ones.
Each class is named `Sawyer<TaskInCamelCase>V3Policy` except peg-insert-side (`metaworld_env.EXPERT_CLASS`).

The instructions say what to do in plain words, as a person would ask it; held-out paraphrases use other
verbs and other nouns for the same objects, so they test wording the policy never saw, not a re-ordering.
"""

from __future__ import annotations

MT50_TASKS: tuple[str, ...] = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3",
    "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3", "drawer-open-v3", "faucet-open-v3",
    "faucet-close-v3", "hammer-v3", "handle-press-side-v3", "handle-press-v3", "handle-pull-side-v3",
    "handle-pull-v3", "lever-pull-v3", "pick-place-wall-v3", "pick-out-of-hole-v3", "pick-place-v3",
    "plate-slide-v3", "plate-slide-side-v3", "plate-slide-back-v3", "plate-slide-back-side-v3",
    "peg-insert-side-v3", "peg-unplug-side-v3", "soccer-v3", "stick-push-v3", "stick-pull-v3", "push-v3",
    "push-wall-v3", "push-back-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3", "sweep-into-v3",
    "sweep-v3", "window-open-v3", "window-close-v3",
)

# task -> (train paraphrases, held-out paraphrases) for the MT50 tasks outside MT10 and wall3.
MT50_INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "assembly-v3": (
        ("put the ring onto the peg", "pick up the nut and slide it over the peg", "assemble the nut on the peg"),
        ("fit the round piece down over the post", "thread the loop around the pole"),
    ),
    "basketball-v3": (
        ("put the ball in the hoop", "dunk the basketball", "pick up the ball and drop it through the hoop"),
        ("score a basket", "sink the ball into the net"),
    ),
    "bin-picking-v3": (
        ("move the cube to the other bin", "pick the cube out of its bin and put it in the other one",
         "transfer the block between the bins"),
        ("carry the small box over to the empty container", "relocate the cube into the second tray"),
    ),
    "box-close-v3": (
        ("put the lid on the box", "close the box with its lid", "place the cover onto the box"),
        ("cap the container", "shut the case by setting its top on it"),
    ),
    "button-press-topdown-wall-v3": (
        ("press the button behind the wall from the top", "push the walled button down from above",
         "press down the button beyond the wall"),
        ("reach over the barrier and hit the switch downward", "tap the switch past the barrier from overhead"),
    ),
    "button-press-v3": (
        ("press the button on the front", "push the button forward", "press the button straight ahead"),
        ("poke the switch facing you", "jab the front switch"),
    ),
    "button-press-wall-v3": (
        ("press the button behind the wall", "push the button forward past the wall",
         "reach around the wall and press the button"),
        ("poke the switch on the other side of the barrier", "get past the barrier and jab the switch"),
    ),
    "coffee-button-v3": (
        ("press the coffee machine button", "push the button on the coffee maker", "start the coffee machine"),
        ("turn on the espresso maker", "hit the switch to brew a coffee"),
    ),
    "coffee-pull-v3": (
        ("pull the mug away from the coffee machine", "slide the cup out from under the coffee maker",
         "take the mug out of the coffee machine"),
        ("drag the coffee cup back toward you", "retrieve the cup from beneath the spout"),
    ),
    "coffee-push-v3": (
        ("push the mug under the coffee machine", "slide the cup into the coffee maker",
         "move the mug beneath the spout"),
        ("shove the coffee cup up to the machine", "get the cup into place for brewing"),
    ),
    "dial-turn-v3": (
        ("turn the dial", "rotate the knob", "spin the dial around"),
        ("twist the dial to a new setting", "give the control wheel a half turn"),
    ),
    "disassemble-v3": (
        ("take the ring off the peg", "lift the nut off the peg", "disassemble the nut from the peg"),
        ("pull the round piece up and off the post", "unthread the loop from the pole"),
    ),
    "door-close-v3": (
        ("close the door", "swing the door shut", "push the door closed"),
        ("shut the open door", "let the door back into its frame"),
    ),
    "door-lock-v3": (
        ("lock the door", "turn the door lock", "rotate the lock to lock the door"),
        ("twist the latch down to secure it", "bolt the door"),
    ),
    "door-unlock-v3": (
        ("unlock the door", "turn the lock to unlock the door", "rotate the door lock open"),
        ("twist the latch to release it", "undo the bolt on the door"),
    ),
    "hand-insert-v3": (
        ("put the block into the hole", "insert the block in the hole in the table",
         "drop the cube into the hole"),
        ("sink the small box into the opening", "stuff the cube down the gap in the tabletop"),
    ),
    "faucet-open-v3": (
        ("open the faucet", "turn the faucet on", "rotate the tap handle open"),
        ("start the water running", "twist the spigot to let water out"),
    ),
    "faucet-close-v3": (
        ("close the faucet", "turn the faucet off", "rotate the tap handle closed"),
        ("stop the water flowing", "twist the spigot shut"),
    ),
    "hammer-v3": (
        ("hammer the nail in", "pick up the hammer and drive in the nail", "hit the nail with the hammer"),
        ("pound the pin flush using the mallet", "use the tool to knock the peg into the wall"),
    ),
    "handle-press-side-v3": (
        ("press the handle down from the side", "push the side handle down", "press down on the handle sideways"),
        ("lower the lever that sticks out sideways", "bear down on the sideways grip"),
    ),
    "handle-press-v3": (
        ("press the handle down", "push the handle down", "press down on the handle"),
        ("force the grip to the bottom", "shove the lever arm downward"),
    ),
    "handle-pull-side-v3": (
        ("pull the handle up from the side", "lift the side handle up", "pull up on the handle sideways"),
        ("raise the lever that sticks out sideways", "hoist the sideways grip"),
    ),
    "handle-pull-v3": (
        ("pull the handle up", "lift the handle up", "pull up on the handle"),
        ("raise the grip to the top", "draw the lever arm upward"),
    ),
    "lever-pull-v3": (
        ("pull the lever up", "raise the lever", "lift the lever arm"),
        ("flip the lever upward", "swing the lever to the top"),
    ),
    "pick-out-of-hole-v3": (
        ("pick the puck out of the hole", "lift the puck out of the hole", "take the puck from the hole"),
        ("retrieve the disc from the pit and hold it up", "fish the disc out of the opening"),
    ),
    "plate-slide-v3": (
        ("slide the plate into the cabinet", "push the plate into the cabinet", "put the plate in the cabinet"),
        ("shove the dish into the cupboard", "get the dish into the cupboard along the table"),
    ),
    "plate-slide-side-v3": (
        ("slide the plate into the cabinet from the side", "push the plate sideways into the cabinet",
         "move the plate into the cabinet sideways"),
        ("shove the dish into the cupboard with a sideways move", "get the dish into the cupboard from the side"),
    ),
    "plate-slide-back-v3": (
        ("slide the plate out of the cabinet", "pull the plate back out of the cabinet",
         "take the plate out of the cabinet"),
        ("draw the dish out of the cupboard", "retrieve the dish from the cupboard"),
    ),
    "plate-slide-back-side-v3": (
        ("slide the plate out of the cabinet sideways", "pull the plate out of the cabinet from the side",
         "take the plate sideways out of the cabinet"),
        ("draw the dish out of the cupboard with a sideways move", "retrieve the dish from the cupboard's side"),
    ),
    "peg-unplug-side-v3": (
        ("unplug the peg", "pull the peg out of the hole", "remove the peg from the side hole"),
        ("yank the plug out sideways", "extract the pin from its socket"),
    ),
    "soccer-v3": (
        ("kick the ball into the goal", "push the soccer ball into the net", "score a goal with the ball"),
        ("knock the football between the posts", "get the ball past the goal line"),
    ),
    "stick-push-v3": (
        ("use the stick to push the box", "grab the stick and push the box with it",
         "push the box to the goal with the stick"),
        ("take the rod and shove the container forward", "poke the container along using the rod"),
    ),
    "stick-pull-v3": (
        ("use the stick to pull the box", "grab the stick and pull the box with it",
         "pull the box to the goal with the stick"),
        ("take the rod and drag the container over", "hook the container with the rod and haul it"),
    ),
    "push-back-v3": (
        ("push the puck back toward you", "pull the puck back to the goal", "slide the puck backward to the target"),
        ("bring the disc nearer to the robot", "draw the disc in to the mark close by"),
    ),
    "shelf-place-v3": (
        ("put the block on the shelf", "place the cube onto the shelf", "pick up the block and set it on the shelf"),
        ("stack the small box onto the rack", "store the cube up on the ledge"),
    ),
    "sweep-into-v3": (
        ("sweep the puck into the hole", "push the puck into the hole", "slide the puck into the hole"),
        ("brush the disc down the opening", "nudge the disc until it drops into the pit"),
    ),
    "sweep-v3": (
        ("sweep the puck off the table", "push the puck off the edge of the table", "slide the puck off the table"),
        ("brush the disc over the side", "clear the disc from the tabletop"),
    ),
}
