"""Ground-truth scene generator: ray-cast textured rooms with walkers and a carried box.

`write_scene` renders a preset to a TUM-style folder with poses, depth, instance labels,
clean plates (views without the moving objects) and the movers' volumes per frame;
`points_inside_dynamic` asks whether 3D points lie inside those volumes.
"""

from dlrecon.scenes.dynamic import load_dynamic, points_inside_dynamic
from dlrecon.scenes.layout import PATHS, PRESETS, WORLDS, Scene, build_scene
from dlrecon.scenes.realism import LEVELS, CameraEffects, effects_for
from dlrecon.scenes.render import View, render_view
from dlrecon.scenes.writer import DEPTH_FACTOR, write_scene

__all__ = ["PRESETS", "PATHS", "WORLDS", "LEVELS", "CameraEffects", "effects_for", "Scene", "View", "build_scene", "render_view", "write_scene", "points_inside_dynamic",
           "load_dynamic", "DEPTH_FACTOR"]
