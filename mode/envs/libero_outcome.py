"""What a LIBERO pick-and-place episode did with the objects: which were lifted, and so why it
failed (the wrong object, the right one dropped, nothing lifted).

Success alone cannot tell a policy that confuses the instruction from one that grasps poorly;
in LIBERO-Object the instructions differ in one word and every scene holds several of the
suite's objects, so the two failures call for different remedies (the goal's conditioning
against more or better demonstrations). The tracker reads the privileged object positions the
simulator reports ("<instance>_pos") at every step; it changes nothing in the episode.

Classes of an episode:
  success       the simulator's goal check passed
  wrong_object  another object than the goal's was lifted (whatever happened to the goal's)
  dropped       only the goal's object was lifted, and the goal was not reached
  not_lifted    no object was lifted (the approach or the grasp failed)
An object counts as lifted when its origin rose LIFT_M above where it rested after the reset;
the container (the basket, a plate) is left out, as it is what the object goes into.
A dropped episode also says how close the goal's object came to the container while lifted
(closest_carry_m, horizontal): near zero, it was over the container and missed on the way
down; a few centimetres, it was let go short of it; far, it fell on the way.
Given the commanded gripper (LIBERO: > 0 closes), every episode also counts its closes (the
steps where the command turns from open to closed) and the step of the first: an object never
lifted with no close at all is a policy that hovered at the object and never decided to grasp,
not a grasp that slipped.
"""

from __future__ import annotations

from typing import Any

import numpy as np

LIFT_M = 0.05          # a rise of 5 cm: well above settling and pushing, below any carry height
MOVE_M = 0.02          # a horizontal shift of 2 cm: the object was touched or pushed
CLASSES = ("success", "wrong_object", "dropped", "not_lifted")


class LiftTracker:
    """Lifts of the scene's objects over one episode, the container `target` left out."""

    def __init__(self, objects: list[str], goal_object: str, target: str):
        if goal_object not in objects:
            raise ValueError(f"goal object {goal_object!r} is not among the scene's {objects}")
        self.goal_object, self.target = goal_object, target
        self.objects = [o for o in objects if o != target]
        self.closest: float | None = None
        self.start: dict[str, np.ndarray] = {}
        self.rise: dict[str, float] = {}
        self.first_lifted: str | None = None
        # Closes of the commanded gripper; None until a step gives the command.
        self.closes: int | None = None
        self.first_close: int | None = None
        self.closed, self.steps = False, 0

    def reset(self, raw: dict[str, Any]) -> None:
        missing = [o for o in self.objects if f"{o}_pos" not in raw]
        if missing:
            raise ValueError(f"the observation has no position for {missing}")
        self.start = {o: np.asarray(raw[f"{o}_pos"], dtype=np.float64).copy()
                      for o in self.objects}
        self.rise = {o: 0.0 for o in self.objects}
        self.first_lifted = None
        self.closest = None
        self.last = dict(self.start)
        self.closes, self.first_close, self.closed, self.steps = None, None, False, 0

    def update(self, raw: dict[str, Any], gripper: float | None = None) -> None:
        """One step's observation `raw`, reached by commanding the gripper `gripper`."""
        self.steps += 1
        if gripper is not None:
            closed = float(gripper) > 0.0
            self.closes = self.closes or 0
            if closed and not self.closed:
                self.closes += 1
                self.first_close = self.steps if self.first_close is None else self.first_close
            self.closed = closed
        for o in self.objects:
            pos = np.asarray(raw[f"{o}_pos"], dtype=np.float64)
            self.last[o] = pos
            self.rise[o] = max(self.rise[o], float(pos[2] - self.start[o][2]))
            if self.first_lifted is None and self.rise[o] > LIFT_M:
                self.first_lifted = o
        goal, where = self.last[self.goal_object], raw.get(f"{self.target}_pos")
        if where is not None and goal[2] - self.start[self.goal_object][2] > LIFT_M:
            d = float(np.linalg.norm(goal[:2] - np.asarray(where, dtype=np.float64)[:2]))
            self.closest = d if self.closest is None else min(self.closest, d)

    def outcome(self, success: bool) -> dict[str, Any]:
        """The episode's class (CLASSES) and what it is read from."""
        lifted = [o for o in self.objects if self.rise[o] > LIFT_M]
        moved = [o for o in self.objects
                 if float(np.linalg.norm((self.last[o] - self.start[o])[:2])) > MOVE_M]
        if success:
            kind = "success"
        elif any(o != self.goal_object for o in lifted):
            kind = "wrong_object"
        elif lifted:
            kind = "dropped"
        else:
            kind = "not_lifted"
        return {"class": kind, "goal_object": self.goal_object, "lifted": lifted,
                "first_lifted": self.first_lifted, "moved": moved,
                "goal_rise_m": round(self.rise[self.goal_object], 4),
                "closest_carry_m": None if self.closest is None else round(self.closest, 4),
                "closes": self.closes, "first_close_step": self.first_close}

