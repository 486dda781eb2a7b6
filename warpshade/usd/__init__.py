"""Reading USD stages into a `warpshade.scene.Scene`. The only package that imports `pxr`.

USD matrices are row-vector convention (``p_world = p_local · M``); everything leaving this
package is column-vector convention (``world_from_object = M.T``).
"""
from .camera import find_render_settings
from .opening import open_stage
from .products import Product, read_products
from .stage import list_cameras, load_scene

__all__ = ["Product", "find_render_settings", "list_cameras", "load_scene", "open_stage",
           "read_products"]
