"""Scripted pick-and-place experts for LIBERO, from the simulator's privileged object poses through
LIBERO's OSC_POSE controller (actions: end-effector position deltas, no rotation, and the gripper).

The task's goal comes from its BDDL problem (`parsed_problem["goal_state"]`), not from the
instruction text: a single ("in", object, "<target>_contain_region") or ("on", object, target)
predicate names the exact object instance and its target (LIBERO-Spatial's two black bowls are
told apart there). Phases: above the object, descend, close the gripper, lift, carry above the
target, lower, open. Until the grasp the gripper turns to the object's yaw (modulo a half turn,
the nearer way), so that its fingers, which close along the gripper's y axis, close along the
object's y axis (the short side of LIBERO's boxes). Each episode draws small offsets of its waypoints from its own generator, so
demonstrations of one layout differ. Goals of any other form (drawers, stoves, two predicates)
have no expert: `goal_of` raises NoExpertError naming the goal, and so does the first action
when the target is a region with no pose in the observation (LIBERO-Goal's stove, cabinet top
and rack). A bowl is grasped by its rim wall (RIM), carried so that the bowl, not the gripper,
ends over the target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Revisions of the script, recorded in every collected file's env_args (older files have none:
# revision 1). 2: once centred, the descent no longer stops to centre again, and it ends on
# contact (a stall); revision 1's tall-bottle descents ran to PHASE_TIMEOUT (closes timed by a
# counter; bottle episodes 175-197 steps against 123-133 for the boxes). Both are kept: the
# policies trained on revision 1's data are the better ones (docs/RESULTS.md), and a file's
# demonstrations can be collected again from its revision. 3: revision 2's descent, but once it
# stalls on a tall bottle's top the close holds that height instead of pressing on to the grasp
# point, so the fingers do not close on a bottle that the press is still tipping aside.
# 4: revision 1 in everything but when a stalled descent ends: revision 2's stall rule (the
# gripper went down less than STALL_DROP over its last STALL_STEPS descent steps, re-centring
# steps left out), so a tall bottle's close comes on the contact that stopped it, not at the
# timeout; it keeps revision 1's re-centring in the descent and its press while closing. A
# descent that reaches its grasp point (the boxes') never stalls, so it is revision 1's.
# REVISION: the default.
REVISIONS = (1, 2, 3, 4)
REVISION = 2
POS_SCALE = 0.05       # OSC_POSE: an action of 1 moves the target 5 cm (robosuite's output_max)
ROT_SCALE = 0.5        # ... and turns it 0.5 rad
XY_TOLERANCE = 0.002   # the descent starts once the gripper is within this of the object (xy):
                       # flat boxes leave the open fingers a few millimetres a side
CARRY = {"in": 0.28, "on": 0.20}       # height above the target's origin to carry at
RELEASE = {"in": 0.18, "on": 0.10}     # ... and to open the gripper at
GRASP_STEPS, RELEASE_STEPS, PHASE_TIMEOUT = 12, 10, 80
YAW_TOLERANCE = 0.08   # rad: the gripper is turned to the object before it descends
# Where to grasp, from the object's origin, by a word of its name: a bowl by its rim wall (its
# centre is empty); everything else at its origin, turned to its yaw.
RIM = {"bowl": np.array([0.0, 0.047, 0.045])}
# A descent that goes down less than STALL_DROP in STALL_STEPS steps has met the object (the
# fingers or the palm on a tall bottle's top, which it cannot pass) and closes there. Revision 1
# asked for STALL_STEPS consecutive steps of less than STILL_STEP each, which its re-centring
# (a step that centres is not a descent step) never let happen on a tall bottle.
STALL_STEPS, STALL_DROP, STILL_STEP = 6, 0.002, 0.001


class NoExpertError(ValueError):
    """A LIBERO task whose goal is not a single pick-and-place predicate."""


@dataclass(frozen=True)
class PickPlaceGoal:
    relation: str          # "in" or "on"
    obj: str               # body name whose "<obj>_pos" the observation carries
    target: str


def yaw(q: np.ndarray) -> float:
    """Heading about the world z axis of a robosuite quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    return float(np.arctan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z)))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    return (angle + period / 2) % period - period / 2


def goal_of(parsed_problem: dict) -> PickPlaceGoal:
    goal = [list(g) for g in parsed_problem.get("goal_state", [])]
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in CARRY:
        raise NoExpertError(f"no scripted expert for the goal {goal} (only a single 'in' or "
                            "'on' predicate: pick one object and place it)")
    relation, obj, target = goal[0]
    return PickPlaceGoal(relation, obj, target.removesuffix("_contain_region"))


class PickPlaceExpert:
    """One episode of the pick-and-place script (revision `revision` of REVISIONS);
    act(raw) -> a 7-d action in [-1, 1]."""

    PHASES = ("above", "descend", "grasp", "lift", "carry", "lower", "release")

    def __init__(self, goal: PickPlaceGoal, rng: np.random.Generator, revision: int = REVISION):
        if revision not in REVISIONS:
            raise ValueError(f"expert revision {revision!r}: the script has revisions "
                             f"{list(REVISIONS)}")
        self.goal, self.revision = goal, revision
        jitter = rng.normal(0.0, 0.005, 3)                 # waypoint offsets of this episode
        self.carry_extra = float(rng.uniform(-0.02, 0.02))
        rim = next((v for k, v in RIM.items() if k in goal.obj), None)
        # Waypoints from the object's origin: above it, and the grasp point (which keeps a fifth
        # of the jitter: boxes leave millimetres to spare); a bowl by its rim, unturned.
        self.turns = rim is None
        if rim is None:
            self.above_at = np.array([jitter[0], jitter[1], 0.10])
            self.grasp_at = np.array([jitter[0] / 5, jitter[1] / 5, 0.005])
        else:
            self.above_at, self.grasp_at = rim + [0.0, 0.0, 0.08], rim
        # Where the gripper is relative to the object's origin once it holds it (xy): carrying
        # the gripper there puts the object itself over the target.
        self.held = self.grasp_at * [1, 1, 0] if rim is not None else np.zeros(3)
        self.phase, self.count = 0, 0
        self.lift_z: float | None = None       # fixed when the lift starts (the object rises)
        # The gripper's heights since the descent began (centred once), the last STALL_STEPS + 1;
        # revision 1: the steps in a row it moved less than STILL_STEP, and the last height.
        self.descent_z: list[float] = []
        self.still, self.last_z = 0, None
        self.stall_z: float | None = None      # revision 3: the height a stalled descent ended at

    @property
    def done(self) -> bool:
        return self.PHASES[self.phase] == "release" and self.count > RELEASE_STEPS

    def act(self, raw: dict) -> np.ndarray:
        g = self.goal
        if f"{g.target}_pos" not in raw:
            raise NoExpertError(f"the target {g.target!r} is a region without a pose in the "
                                "observation (a stove, a cabinet top, a rack): no expert")
        eef = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
        obj = np.asarray(raw[f"{g.obj}_pos"], dtype=np.float64)
        target = np.asarray(raw[f"{g.target}_pos"], dtype=np.float64)
        name = self.PHASES[self.phase]
        centring, turn = False, 0.0
        gripper = 1.0 if name in ("grasp", "lift", "carry", "lower") else -1.0
        if name == "above":
            goal = obj + self.above_at
        elif name in ("descend", "grasp"):
            goal = obj + self.grasp_at
            # Centre first, then go down, correcting xy on the way. Stopping to centre again
            # mid-descent made a tall bottle (its top pressed, pushed a few mm aside) alternate
            # pressing and re-centring until the phase timed out, and the close then came at
            # a moment no observation shows.
            # (Revision 1 centred again whenever the gripper was off by more than the
            # tolerance, in the descent and while it closed.)
            off = bool(np.linalg.norm((goal - eef)[:2]) > XY_TOLERANCE)
            centring = off and (self.revision in (1, 4) or
                                name == "descend" and not self.descent_z)
            if centring:
                goal[2] = eef[2]
            elif name == "grasp" and self.stall_z is not None:
                goal[2] = self.stall_z
        elif name == "lift":
            if self.lift_z is None:
                self.lift_z = max(obj[2] + 0.15, target[2] + CARRY[g.relation])
            goal = np.array([eef[0], eef[1], self.lift_z])
        elif name == "carry":
            goal = target + self.held + [0.0, 0.0, CARRY[g.relation] + self.carry_extra]
        else:                                           # lower, release
            goal = target + self.held + [0.0, 0.0, RELEASE[g.relation]]
        delta = goal - eef
        action = np.zeros(7)
        action[:3] = np.clip(delta / POS_SCALE, -1.0, 1.0)
        action[6] = gripper
        if name in ("above", "descend") and f"{g.obj}_quat" in raw and self.turns:
            # The fingers are symmetric: a half turn is the same grasp, so turn the short way.
            turn = wrap(yaw(raw[f"{g.obj}_quat"]) - yaw(raw["robot0_eef_quat"]), np.pi)
            action[5] = np.clip(turn / ROT_SCALE, -1.0, 1.0)
        self._advance(name, float(np.linalg.norm(delta)), float(eef[2]), centring, turn)
        return action

    def _advance(self, name: str, distance: float, z: float, centring: bool,
                 turn: float) -> None:
        self.count += 1
        if name == "descend" and self.revision == 1:
            self.still = self.still + 1 if self.last_z is not None and not centring and \
                abs(z - self.last_z) < STILL_STEP else 0
            self.last_z = z
        elif name == "descend" and not centring:
            self.descent_z = (self.descent_z + [z])[-(STALL_STEPS + 1):]
        if name == "grasp":
            reached = self.count > GRASP_STEPS
        elif name == "release":
            return
        else:
            close = distance < {"descend": 0.01, "above": 0.01}.get(name, 0.02)
            if self.revision == 1:
                stalled = name == "descend" and self.still >= STALL_STEPS
            else:
                stalled = name == "descend" and len(self.descent_z) > STALL_STEPS and \
                    self.descent_z[0] - z < STALL_DROP
            aligned = name != "above" or abs(turn) < YAW_TOLERANCE    # turned before going down
            reached = ((close or stalled) and aligned and not centring) or \
                self.count > PHASE_TIMEOUT
        if reached:
            if name == "descend" and stalled and self.revision == 3:
                self.stall_z = z
            self.phase, self.count = self.phase + 1, 0
