"""warpshade: USD stages rendered with NVIDIA Warp CPU kernels and the classic
ambient + diffuse + specular lighting sum, to OpenEXR. See docs/contract.md."""
__version__ = "0.1.0"

from .api import RenderResult, StageRenderer, render_file, render_stage  # noqa: E402
from .errors import SceneError, SettingsError, WarpshadeError  # noqa: E402
from .settings import RenderSettings  # noqa: E402

__all__ = ["RenderResult", "RenderSettings", "StageRenderer", "SceneError", "SettingsError", "WarpshadeError",
           "render_file", "render_stage", "__version__"]
