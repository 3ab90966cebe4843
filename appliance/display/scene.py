"""What the display draws in one frame: a posed skeleton and a few lines of state.

The daemon and `dancebox render` fill a `Scene` per frame; the display never sees the engine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DisplayError


@dataclass
class Scene:
    """One frame for the display.

    Attributes
    ----------
    positions : np.ndarray [shape=(J, 3), dtype=float32]
        World joint positions, Y up, in the skeleton's units. May be empty (J = 0), e.g. when the
        daemon is halted before any motion is loaded.
    parents : np.ndarray [shape=(J,), dtype=int]
        Parent index of each joint, -1 for a root; parents come before their children.
    figure_height : float
        Standing height of the figure in the skeleton's units; it scales limbs, floor grid and
        camera, so cm and m skeletons look the same.
    status : str
        One line shown at the top (song, sensor state, fps).
    user_intensity, motion_intensity : float
        Meters in [0, 1]; values outside are clipped.
    halted : str or None
        When the daemon is halted on an error, the message shown big over the scene.
    joint_names : sequence of str or None
        Optional; lets the renderer find the head (drawn as a ball) and colour the left and right
        limbs apart.
    time : float or None
        Optional clock of the frame in seconds (song time); makes the camera's smoothing follow
        the frame clock instead of assuming 30 frames per second.
    floor_y : float or None
        Optional floor height; by default the renderer tracks the lowest joint.
    dark : bool
        The screen is off (outside the opening hours): a black frame, nothing drawn.
    facing : float or None
        Optional heading of the dancer's front, radians about Y (0 = +Z, towards the camera's
        start); when given, the camera turns gently after it (:mod:`.camera`).
    """

    positions: np.ndarray
    parents: np.ndarray
    figure_height: float
    status: str = ""
    user_intensity: float = 0.0
    motion_intensity: float = 0.0
    halted: str | None = None
    joint_names: tuple[str, ...] | list[str] | None = None
    time: float | None = None
    floor_y: float | None = None
    dark: bool = False
    facing: float | None = None

    def checked(self) -> "Scene":
        """Return the scene with arrays in the dtypes the renderer uses; raise on bad shapes.

        Raises
        ------
        DisplayError
            Positions not (J, 3), parents not (J,), a parent after its child, or a figure height
            that is not a positive finite number.
        """
        positions = np.asarray(self.positions, dtype=np.float32)
        parents = np.asarray(self.parents, dtype=np.int64)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise DisplayError(f"Scene.positions: expected shape (J, 3), got {positions.shape}")
        if parents.shape != (positions.shape[0],):
            raise DisplayError(
                f"Scene.parents: expected shape ({positions.shape[0]},) to match the positions,"
                f" got {parents.shape}"
            )
        if np.any(parents >= np.arange(parents.shape[0])):
            bad = int(np.nonzero(parents >= np.arange(parents.shape[0]))[0][0])
            raise DisplayError(
                f"Scene.parents: joint {bad} has parent {int(parents[bad])}; parents must come"
                " before their children (-1 for a root)"
            )
        height = float(self.figure_height)
        if not np.isfinite(height) or height <= 0:
            raise DisplayError(f"Scene.figure_height: expected a positive number, got {height}")
        if positions.shape[0] and not np.all(np.isfinite(positions)):
            raise DisplayError("Scene.positions: contains NaN or infinite values")
        if positions is self.positions and parents is self.parents:
            return self
        return Scene(
            positions, parents, height, self.status, self.user_intensity, self.motion_intensity,
            self.halted, self.joint_names, self.time, self.floor_y, self.dark, self.facing,
        )
