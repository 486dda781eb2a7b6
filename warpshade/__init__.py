"""warpshade: USD stages rendered with NVIDIA Warp CPU kernels and the classic
ambient + diffuse + specular lighting sum, to OpenEXR. See docs/contract.md.

The public names load on first use (PEP 562), so that `import warpshade.cli` is quick and the
`warpshade` command handles Ctrl-C from its first moment: USD and Warp take a second to
import, and a command that is interrupted then still ends with one line, not a traceback.

The renderer needs only warp-lang, usd-core, numpy, OpenEXR and Pillow; the render job service
(the `service` package: `warpshade serve`, `submit`, ...) needs the `service` extra."""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {"RenderResult": "api", "StageRenderer": "api", "render_file": "api",
           "render_stage": "api", "SceneError": "errors", "SettingsError": "errors",
           "WarpshadeError": "errors", "RenderSettings": "settings"}

__all__ = [*_PUBLIC, "__version__"]


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    elif not name.startswith("__"):
        try:  # a submodule: `import warpshade; warpshade.film.read_exr(...)`
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as error:
            if error.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
