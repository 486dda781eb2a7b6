"""warpshade: USD stages rendered with NVIDIA Warp CPU kernels and the classic
ambient + diffuse + specular lighting sum, to OpenEXR. See docs/contract.md.

The public names load on first use (PEP 562), and loading them loads neither USD nor Warp nor
NumPy (those load when a stage is opened or rendered): `import warpshade` and
`from warpshade import render_stage, RenderSettings` stay quick for pipelines that import
warpshade and may never render, and the `warpshade` command handles Ctrl-C from its first
moment (USD and Warp take a second to import; a command interrupted then still ends with one
line, not a traceback).

The renderer needs only warp-lang, usd-core, numpy, OpenEXR and Pillow; the render job service
(the `service` package: `warpshade serve`, `submit`, ...) needs the `service` extra."""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {"RenderResult": "api", "StageRenderer": "api", "render_file": "api",
           "render_stage": "api", "SceneError": "errors", "SettingsError": "errors",
           "WarpshadeError": "errors", "RenderSettings": "settings"}

__all__ = [*_PUBLIC, "__version__"]


def lazy_names(package: str, public: dict[str, str]):
    """A package's PEP 562 `__getattr__` and `__dir__`: each name of `public` (name → the
    submodule that defines it) and each submodule imported on first use, then kept."""
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str):
        if name in public:
            value = getattr(importlib.import_module(f".{public[name]}", package), name)
        elif not name.startswith("__"):
            try:  # a submodule: `import warpshade; warpshade.film.read_exr(...)`
                value = importlib.import_module(f".{name}", package)
            except ModuleNotFoundError as error:
                if error.name != f"{package}.{name}":
                    raise
                raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *public})

    return __getattr__, __dir__


__getattr__, __dir__ = lazy_names(__name__, _PUBLIC)
