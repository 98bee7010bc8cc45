"""Natural-language instructions for the 50 Meta-World v3 tasks, and per-simulator access to them.

Every task has

* one ``train`` instruction: the string stored as the LeRobot ``task`` of each collected frame
  (``meta/tasks.parquet``) and the one the policy is evaluated with by default;
* ``phrasings``: the *training* phrasings, the ``train`` instruction first and then natural
  rephrasings (other verbs, synonyms).  Collection stores them in the dataset
  (``meta/robodual_phrasings.json``) and training with ``instruction_augmentation`` draws one per
  sample;
* at least three held-out ``paraphrases`` that never appear in training data (disjoint from the
  phrasings, exact string, case-insensitive; tested); the evaluation uses them
  (``robodual eval --instructions heldout``) to test how robust a language-conditioned policy is
  to rewording.

Task names are canonical (no ``-v3`` suffix); :func:`instruction_for` accepts both forms.
:func:`training_phrasings` and :func:`heldout_phrasings` take the simulator too: Meta-World's
come from this module, another simulator's from its module's ``training_phrasings_for`` /
``paraphrases_for`` (ALOHA's live in :mod:`robodual.envs.aloha`).
"""

from __future__ import annotations

__all__ = [
    "INSTRUCTIONS",
    "heldout_phrasings",
    "instruction_for",
    "paraphrases_for",
    "training_phrasings",
    "training_phrasings_for",
]


def _entry(train: str, *paraphrases: str) -> dict:
    return {"train": train, "paraphrases": list(paraphrases)}


INSTRUCTIONS: dict[str, dict] = {
    "assembly": _entry(
        "pick up the nut and place it onto the peg",
        "grab the ring-shaped nut and slide it down over the peg",
        "put the nut on the peg",
        "lift the nut and fit it around the vertical peg",
    ),
    "basketball": _entry(
        "pick up the basketball and dunk it into the hoop",
        "grab the ball and drop it through the basket",
        "score a basket with the ball",
        "lift the ball and put it in the hoop",
    ),
    "bin-picking": _entry(
        "pick up the cube from the left bin and place it in the right bin",
        "move the block from one bin into the other bin",
        "transfer the cube to the other container",
        "take the cube out of its bin and drop it into the empty bin",
    ),
    "box-close": _entry(
        "pick up the lid and close the box with it",
        "put the cover on the box",
        "grab the box lid and place it on top of the box",
        "cover the box with its lid",
    ),
    "button-press-topdown": _entry(
        "press the button from the top",
        "push the button down from above",
        "press down on the button",
        "hit the button with a downward push",
    ),
    "button-press-topdown-wall": _entry(
        "press the button behind the wall from the top",
        "reach over the wall and push the button down",
        "push the button down from above, avoiding the wall",
        "press down on the button on the other side of the wall",
    ),
    "button-press": _entry(
        "press the button on the front of the box",
        "push the button forward",
        "poke the button horizontally until it clicks in",
        "press the button facing the robot",
    ),
    "button-press-wall": _entry(
        "press the button behind the wall",
        "go around the wall and push the button",
        "push the button that sits behind the small wall",
        "avoid the wall and press the front button",
    ),
    "coffee-button": _entry(
        "press the button on the coffee machine",
        "push the coffee maker's button",
        "start the coffee machine by pressing its button",
        "hit the button on the front of the coffee machine",
    ),
    "coffee-pull": _entry(
        "pull the mug away from the coffee machine",
        "slide the cup out from under the coffee maker",
        "drag the mug back toward you",
        "take the mug out of the coffee machine",
    ),
    "coffee-push": _entry(
        "push the mug under the coffee machine",
        "slide the cup into the coffee maker",
        "move the mug forward until it is below the spout",
        "put the cup under the coffee machine",
    ),
    "dial-turn": _entry(
        "turn the dial",
        "rotate the knob",
        "spin the dial around",
        "twist the round knob on the box",
    ),
    "disassemble": _entry(
        "pick the nut up off the peg",
        "remove the nut from the peg",
        "lift the ring off the peg",
        "take the nut off the peg and raise it",
    ),
    "door-close": _entry(
        "close the door",
        "swing the door shut",
        "push the open door closed",
        "shut the cabinet door",
    ),
    "door-lock": _entry(
        "lock the door by turning the lock down",
        "turn the door lock to the locked position",
        "rotate the lock on the door downward",
        "secure the door with its lock",
    ),
    "door-open": _entry(
        "open the door",
        "pull the door open by its handle",
        "swing the door open",
        "grab the handle and open the cabinet door",
    ),
    "door-unlock": _entry(
        "unlock the door by turning the lock",
        "rotate the lock on the door to unlock it",
        "turn the door lock to the open position",
        "release the door lock",
    ),
    "hand-insert": _entry(
        "insert the gripper into the hole",
        "put the hand into the hole in the table",
        "lower the gripper into the opening",
        "move the end effector down into the hole",
    ),
    "drawer-close": _entry(
        "close the drawer",
        "push the drawer shut",
        "slide the open drawer closed",
        "shut the drawer",
    ),
    "drawer-open": _entry(
        "open the drawer",
        "pull the drawer out",
        "slide the drawer open by its handle",
        "grab the handle and pull the drawer open",
    ),
    "faucet-open": _entry(
        "turn the faucet on",
        "rotate the faucet handle to open it",
        "open the tap",
        "twist the faucet handle to the open side",
    ),
    "faucet-close": _entry(
        "turn the faucet off",
        "rotate the faucet handle to close it",
        "close the tap",
        "twist the faucet handle back to the closed side",
    ),
    "hammer": _entry(
        "pick up the hammer and hit the nail into the wall",
        "grab the hammer and drive the nail in",
        "use the hammer to knock the nail into the board",
        "hammer the nail",
    ),
    "handle-press-side": _entry(
        "press the handle down from the side",
        "push the side handle downward",
        "press down on the handle sticking out sideways",
        "lower the side lever by pressing it",
    ),
    "handle-press": _entry(
        "press the handle down",
        "push the handle downward",
        "press down on the handle",
        "lower the handle all the way",
    ),
    "handle-pull-side": _entry(
        "pull the handle up from the side",
        "lift the side handle upward",
        "raise the handle sticking out sideways",
        "pull up on the side lever",
    ),
    "handle-pull": _entry(
        "pull the handle up",
        "lift the handle upward",
        "raise the handle",
        "pull up on the handle",
    ),
    "lever-pull": _entry(
        "pull the lever up",
        "lift the lever",
        "rotate the lever upward",
        "raise the lever arm",
    ),
    "pick-place-wall": _entry(
        "pick up the puck and place it at the goal behind the wall",
        "lift the puck over the wall and put it on the target",
        "grab the puck and move it past the wall to the goal",
        "carry the puck around the wall to the target spot",
    ),
    "pick-out-of-hole": _entry(
        "pick the puck up out of the hole",
        "lift the puck out of the hole in the table",
        "grab the puck from inside the hole and raise it",
        "take the puck out of the hole",
    ),
    "pick-place": _entry(
        "pick up the puck and place it at the goal",
        "grab the puck and put it on the target",
        "lift the puck and move it to the goal position",
        "carry the puck to the target spot",
    ),
    "plate-slide": _entry(
        "slide the plate into the goal",
        "push the plate forward into the net",
        "slide the puck-like plate into the goal area",
        "move the plate into the cabinet goal",
    ),
    "plate-slide-side": _entry(
        "slide the plate sideways into the goal",
        "push the plate to the side into the net",
        "slide the plate laterally into the goal area",
        "move the plate sideways into the cabinet goal",
    ),
    "plate-slide-back": _entry(
        "slide the plate back out of the goal",
        "pull the plate out of the net toward you",
        "drag the plate back from the goal",
        "retrieve the plate from the cabinet goal",
    ),
    "plate-slide-back-side": _entry(
        "slide the plate sideways out of the goal",
        "pull the plate out of the net to the side",
        "drag the plate laterally away from the goal",
        "retrieve the plate sideways from the cabinet goal",
    ),
    "peg-insert-side": _entry(
        "pick up the peg and insert it sideways into the hole",
        "grab the peg and push it into the hole in the box",
        "insert the peg horizontally into the opening",
        "put the peg into the side hole",
    ),
    "peg-unplug-side": _entry(
        "pull the peg sideways out of the hole",
        "unplug the peg from the box",
        "remove the peg from the side hole",
        "grab the peg and slide it out of the hole",
    ),
    "soccer": _entry(
        "push the soccer ball into the goal",
        "kick the ball into the net",
        "score a goal with the soccer ball",
        "roll the ball into the goal",
    ),
    "stick-push": _entry(
        "pick up the stick and use it to push the bottle to the goal",
        "grab the stick and shove the container forward with it",
        "use the stick as a tool to push the bottle",
        "hold the stick and push the thermos toward the target",
    ),
    "stick-pull": _entry(
        "pick up the stick and use it to pull the bottle to the goal",
        "grab the stick and drag the container with it",
        "use the stick as a tool to pull the bottle",
        "hook the thermos with the stick and pull it toward the target",
    ),
    "push": _entry(
        "push the puck to the goal",
        "slide the puck to the target",
        "shove the puck over to the goal position",
        "move the puck to the target by pushing it",
    ),
    "push-wall": _entry(
        "push the puck around the wall to the goal",
        "slide the puck past the wall to the target",
        "move the puck to the goal behind the wall by pushing it",
        "shove the puck around the obstacle to the target",
    ),
    "push-back": _entry(
        "pull the puck back to the goal",
        "drag the puck toward you to the target",
        "slide the puck backwards to the goal position",
        "move the puck back to the target",
    ),
    "reach": _entry(
        "reach the goal position",
        "move the gripper to the target",
        "put the hand at the goal point",
        "bring the end effector to the target location",
    ),
    "reach-wall": _entry(
        "reach the goal position behind the wall",
        "move the gripper over the wall to the target",
        "put the hand at the goal point past the wall",
        "bring the end effector around the wall to the target",
    ),
    "shelf-place": _entry(
        "pick up the puck and place it on the shelf",
        "put the puck onto the shelf",
        "lift the puck and set it on the shelf",
        "move the puck up onto the shelf",
    ),
    "sweep-into": _entry(
        "sweep the puck into the hole",
        "push the puck into the hole in the table",
        "slide the puck into the opening",
        "brush the puck over into the hole",
    ),
    "sweep": _entry(
        "sweep the puck off the table",
        "push the puck off the edge of the table",
        "slide the puck over the table edge",
        "brush the puck off the table",
    ),
    "window-open": _entry(
        "slide the window open",
        "open the window",
        "push the window sideways to open it",
        "slide the window pane to open it",
    ),
    "window-close": _entry(
        "slide the window closed",
        "close the window",
        "push the window sideways to close it",
        "slide the window pane shut",
    ),
}


#: Training rephrasings of each task (the ``train`` instruction is prepended to make the
#: task's ``phrasings``).  Written to be said by a person, and disjoint from the held-out
#: ``paraphrases`` of every task.
_PHRASINGS: dict[str, list[str]] = {
    "assembly": ["grab the nut and put it onto the peg", "place the nut over the peg",
                 "pick up the ring and drop it onto the peg", "fit the nut onto the peg"],
    "basketball": ["put the basketball in the hoop", "pick up the ball and drop it into the hoop",
                   "dunk the ball", "grab the basketball and dunk it through the basket"],
    "bin-picking": ["move the cube from the left bin to the right bin",
                    "pick the block out of the left bin and put it in the right one",
                    "transfer the cube into the right bin", "grab the cube and drop it in the other bin"],
    "box-close": ["close the box", "put the lid on the box", "pick up the lid and place it on the box",
                  "shut the box with its lid"],
    "button-press-topdown": ["press the button down", "push the button from the top", "press the top of the button",
                             "press the button vertically"],
    "button-press-topdown-wall": ["press the button behind the wall from above", "push the button behind the wall down",
                                  "press the top of the button past the wall", "go over the wall and press the button down"],
    "button-press": ["press the button", "push the button on the front of the box", "press the front button in",
                     "push in the button on the box"],
    "button-press-wall": ["push the button behind the wall", "press the button past the wall",
                          "reach around the wall and press the button", "press in the button behind the small wall"],
    "coffee-button": ["push the button on the coffee machine", "press the coffee maker button",
                      "turn on the coffee machine with its button", "press the coffee button"],
    "coffee-pull": ["pull the cup away from the coffee machine", "slide the mug away from the coffee maker",
                    "pull the mug out from under the coffee machine", "drag the mug away from the machine"],
    "coffee-push": ["push the cup under the coffee machine", "slide the mug under the coffee maker",
                    "push the mug forward into the coffee machine", "move the mug under the spout"],
    "dial-turn": ["rotate the dial", "turn the knob", "twist the dial", "turn the dial on the box"],
    "disassemble": ["pick up the nut from the peg", "take the nut off the peg", "lift the nut off the peg",
                    "pull the ring up off the peg"],
    "door-close": ["shut the door", "push the door closed", "close the open door", "swing the door closed"],
    "door-lock": ["lock the door", "turn the lock down", "rotate the door lock down to lock it",
                  "push the lock knob down"],
    "door-open": ["pull the door open", "open the door by its handle", "pull the door handle to open the door",
                  "swing open the door"],
    "door-unlock": ["unlock the door", "turn the lock to unlock the door", "rotate the door lock up",
                    "turn the lock back up"],
    "hand-insert": ["put the gripper into the hole", "insert the hand into the hole",
                    "move the gripper down into the hole", "place the gripper in the hole in the table"],
    "drawer-close": ["push the drawer closed", "push the drawer back in", "slide the drawer shut",
                     "close the open drawer"],
    "drawer-open": ["pull the drawer open", "pull out the drawer", "open the drawer by its handle",
                    "slide the drawer out"],
    "faucet-open": ["open the faucet", "turn on the faucet", "turn the tap on",
                    "rotate the faucet handle to turn it on"],
    "faucet-close": ["close the faucet", "turn off the faucet", "turn the tap off",
                     "rotate the faucet handle to turn it off"],
    "hammer": ["pick up the hammer and hit the nail", "hit the nail into the wall with the hammer",
               "use the hammer to drive the nail into the wall", "hammer the nail into the wall"],
    "handle-press-side": ["press the side handle down", "push the handle down from the side",
                          "press down the handle on the side", "push down the side lever"],
    "handle-press": ["push the handle down", "press the lever down", "push down the handle",
                     "press the handle all the way down"],
    "handle-pull-side": ["pull the side handle up", "lift the handle from the side", "pull up the handle on the side",
                         "raise the side lever"],
    "handle-pull": ["pull up the handle", "lift the handle", "pull the handle all the way up", "lift the handle up"],
    "lever-pull": ["pull up the lever", "push the lever up", "lift the lever up", "swing the lever upward"],
    "pick-place-wall": ["pick up the puck and put it at the goal behind the wall",
                        "move the puck over the wall to the goal", "place the puck on the goal behind the wall",
                        "grab the puck and put it down behind the wall at the goal"],
    "pick-out-of-hole": ["pick up the puck from the hole", "lift the puck out of the hole",
                         "grab the puck out of the hole", "remove the puck from the hole"],
    "pick-place": ["pick up the puck and put it at the goal", "place the puck at the goal",
                   "move the puck to the goal by picking it up", "grab the puck and set it down on the goal"],
    "plate-slide": ["push the plate into the goal", "slide the plate forward into the goal",
                    "move the plate into the goal", "slide the plate into the net"],
    "plate-slide-side": ["push the plate sideways into the goal", "slide the plate into the goal from the side",
                         "move the plate sideways into the goal", "slide the plate sideways into the net"],
    "plate-slide-back": ["pull the plate back out of the goal", "slide the plate out of the goal toward you",
                         "pull the plate out of the goal", "slide the plate back out of the net"],
    "plate-slide-back-side": ["pull the plate sideways out of the goal", "slide the plate out of the goal to the side",
                              "move the plate sideways out of the goal", "slide the plate sideways out of the net"],
    "peg-insert-side": ["insert the peg into the hole sideways", "pick up the peg and put it into the hole",
                        "push the peg sideways into the hole", "grab the peg and insert it into the side hole"],
    "peg-unplug-side": ["pull the peg out of the hole", "unplug the peg", "pull the peg out sideways",
                        "take the peg out of the hole"],
    "soccer": ["push the ball into the goal", "push the soccer ball into the net", "move the soccer ball into the goal",
               "shove the ball into the goal"],
    "stick-push": ["use the stick to push the bottle to the goal", "pick up the stick and push the bottle with it",
                   "grab the stick and push the bottle to the goal", "push the bottle to the goal with the stick"],
    "stick-pull": ["use the stick to pull the bottle to the goal", "pick up the stick and pull the bottle with it",
                   "grab the stick and pull the bottle to the goal", "pull the bottle to the goal with the stick"],
    "push": ["push the puck to the target", "slide the puck to the goal", "push the puck over to the goal",
             "move the puck to the goal by pushing it"],
    "push-wall": ["push the puck past the wall to the goal", "slide the puck around the wall to the goal",
                  "push the puck to the goal behind the wall", "push the puck around the wall to the target"],
    "push-back": ["pull the puck back to the target", "drag the puck back to the goal",
                  "pull the puck toward you to the goal", "slide the puck back to the goal"],
    "reach": ["reach the goal", "move the gripper to the goal position", "reach for the target",
              "move the hand to the goal"],
    "reach-wall": ["reach the goal behind the wall", "move the gripper to the goal behind the wall",
                   "reach over the wall to the goal", "move the hand past the wall to the goal position"],
    "shelf-place": ["place the puck on the shelf", "pick up the puck and put it on the shelf",
                    "set the puck down on the shelf", "grab the puck and place it on the shelf"],
    "sweep-into": ["sweep the puck into the hole in the table", "push the puck into the hole",
                   "slide the puck into the hole", "sweep the puck over into the hole"],
    "sweep": ["push the puck off the table", "sweep the puck off the edge", "slide the puck off the table",
              "sweep the puck over the edge of the table"],
    "window-open": ["slide open the window", "push the window open", "open the sliding window",
                    "slide the window to the side to open it"],
    "window-close": ["slide the window shut", "push the window closed", "close the sliding window",
                     "slide the window to the side to close it"],
}

for _task, _extra in _PHRASINGS.items():
    INSTRUCTIONS[_task]["phrasings"] = [INSTRUCTIONS[_task]["train"], *_extra]
del _task, _extra


def _canonical(task: str) -> str:
    name = task.strip()
    if name.endswith("-v3"):
        name = name[: -len("-v3")]
    return name


def _lookup(task: str) -> dict:
    name = _canonical(task)
    try:
        return INSTRUCTIONS[name]
    except KeyError:
        raise ValueError(
            f"no instruction for task {task!r}; known tasks: {', '.join(sorted(INSTRUCTIONS))}"
        ) from None


def instruction_for(task: str) -> str:
    """The training instruction of ``task`` (with or without the ``-v3`` suffix)."""
    return _lookup(task)["train"]


def paraphrases_for(task: str) -> list[str]:
    """Held-out paraphrases of ``task``'s instruction (never used for training)."""
    return list(_lookup(task)["paraphrases"])


def training_phrasings_for(task: str) -> list[str]:
    """Training phrasings of Meta-World ``task``: its training instruction first, then rephrasings."""
    return list(_lookup(task)["phrasings"])


def training_phrasings(env: str, task: str) -> list[str]:
    """The training phrasings of ``task`` of simulator ``env`` (the training instruction first).

    A simulator module without ``training_phrasings_for`` gives ``[instruction_for(task)]``."""
    if str(env).strip().lower() == "metaworld":
        return training_phrasings_for(task)
    from robodual.envs import env_module

    mod = env_module(env)
    fn = getattr(mod, "training_phrasings_for", None)
    if fn is not None:
        return list(fn(task))
    train = getattr(mod, "instruction_for", None)
    if train is None:
        raise ValueError(f"env {env!r} defines no instructions")
    return [train(task)]


def heldout_phrasings(env: str, task: str) -> list[str]:
    """The held-out paraphrases of ``task`` of simulator ``env`` (never in training data)."""
    if str(env).strip().lower() == "metaworld":
        return paraphrases_for(task)
    from robodual.envs import env_module

    fn = getattr(env_module(env), "paraphrases_for", None)
    if fn is None:
        raise ValueError(f"env {env!r} defines no held-out paraphrases")
    return list(fn(task))
