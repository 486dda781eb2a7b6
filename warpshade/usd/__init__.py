"""Reading USD stages into a `warpshade.scene.Scene`. The only package that imports `pxr`.

USD matrices are row-vector convention (``p_world = p_local · M``); everything leaving this
package is column-vector convention (``world_from_object = M.T``).
"""
from .stage import list_cameras, load_scene, open_stage

__all__ = ["list_cameras", "load_scene", "open_stage"]
