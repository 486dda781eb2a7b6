"""Reading USD stages into a `warpshade.scene.Scene`. The only package that imports `pxr`.

USD matrices are row-vector convention (``p_world = p_local · M``); everything leaving this
package is column-vector convention (``world_from_object = M.T``).

The names below load on first use (`warpshade.lazy_names`): opening a stage loads only the USD
modules that takes, so that the command line opens the stage while Warp starts on its own
thread (`warpshade.runtime`); reading a scene loads the rest.
"""
from .. import lazy_names

_PUBLIC = {"Product": "products", "find_render_settings": "camera", "list_cameras": "stage",
           "load_scene": "stage", "open_stage": "opening", "read_products": "products"}

__all__ = sorted(_PUBLIC)

__getattr__, __dir__ = lazy_names(__name__, _PUBLIC)
