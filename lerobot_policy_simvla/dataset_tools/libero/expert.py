"""Scripted pick-and-place expert for LIBERO (written for and tested on libero_spatial task 0).

No LIBERO demonstrations ship in any wheel, so offline tests and smoke trainings need demos made
here. The expert cheats: it reads object positions from the simulator and steers the end effector
through fixed waypoints with LIBERO's relative OSC_POSE actions. It never rotates the gripper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OPEN, CLOSED = -1.0, 1.0


@dataclass(frozen=True)
class _Phase:
    name: str
    gripper: float
    tol: float | None  # advance once within `tol` metres of the target; None: after `max_steps`
    max_steps: int


_PHASES = (
    _Phase("hover", OPEN, 0.012, 60),  # above the grasp point
    _Phase("descend", OPEN, 0.008, 60),
    _Phase("grasp", CLOSED, None, 12),  # hold still while the fingers close
    _Phase("lift", CLOSED, 0.008, 60),
    _Phase("carry", CLOSED, 0.012, 60),  # above the place point
    _Phase("lower", CLOSED, 0.008, 60),
    _Phase("release", OPEN, None, 10**9),  # hold still, open, until the episode ends
)


class PickPlaceExpert:
    """Picks the first object of interest of the task's bddl and sets it on the second.

    For libero_spatial task 0 that is akita_black_bowl_1 onto plate_1. The grasp point sits
    `grasp_offset` from the object's origin so that the fingers close on the bowl's rim.
    """

    def __init__(
        self,
        grasp_offset: tuple[float, float, float] = (0.0, -0.05, 0.01),
        hover_height: float = 0.12,
        carry_height: float = 0.15,
        place_height: float = 0.06,
        gain: float = 30.0,  # action per metre of error; actions are clipped to [-1, 1]
    ):
        self.grasp_offset = np.asarray(grasp_offset, dtype=np.float64)
        self.hover_height, self.carry_height, self.place_height = hover_height, carry_height, place_height
        self.gain = gain
        self.reset()

    def reset(self) -> None:
        self._phase = 0
        self._steps_in_phase = 0
        self._table_z: float | None = None
        self._hold: np.ndarray | None = None

    @property
    def phase(self) -> str:
        return _PHASES[self._phase].name

    def __call__(self, sim_env) -> np.ndarray:
        """One 7-d action for the robosuite env `sim_env` (LeRobot's `LiberoEnv._env.env`)."""
        data = sim_env.sim.data
        obj_name, place_name = sim_env.obj_of_interest[:2]
        obj = np.array(data.body_xpos[sim_env.obj_body_id[obj_name]])
        place = np.array(data.body_xpos[sim_env.obj_body_id[place_name]])
        eef = np.array(data.site_xpos[sim_env.robots[0].eef_site_id])
        if self._table_z is None:
            self._table_z = float(obj[2])  # object height at rest, fixed for the episode

        phase = _PHASES[self._phase]
        target = self._target(phase.name, obj, place, eef)
        error = target - eef
        self._steps_in_phase += 1
        reached = phase.tol is not None and np.linalg.norm(error) < phase.tol
        if reached or self._steps_in_phase >= phase.max_steps:
            self._phase = min(self._phase + 1, len(_PHASES) - 1)
            self._steps_in_phase = 0
            self._hold = None

        action = np.zeros(7, dtype=np.float32)
        action[:3] = np.clip(error * self.gain, -1.0, 1.0)
        action[6] = phase.gripper
        return action

    def _target(self, name: str, obj: np.ndarray, place: np.ndarray, eef: np.ndarray) -> np.ndarray:
        up = np.array([0.0, 0.0, 1.0])
        offset_xy = self.grasp_offset * [1.0, 1.0, 0.0]
        if name == "hover":
            return obj + offset_xy + up * self.hover_height
        if name == "descend":
            return obj + self.grasp_offset
        if name == "lift":
            return np.r_[eef[:2], self._table_z + self.carry_height]
        if name == "carry":
            return place + offset_xy + up * self.carry_height
        if name == "lower":
            return place + offset_xy + up * self.place_height
        if self._hold is None:  # grasp / release: stay where the phase started
            self._hold = eef
        return self._hold
