"""Errors that reach the user as one clear line (the CLI prints them without a traceback)."""


class WarpshadeError(Exception):
    """Base of every error warpshade raises on purpose."""


class SceneError(WarpshadeError):
    """The stage cannot be rendered as asked.

    The message names the file, the prim path and the attribute at fault where there is one,
    e.g. ``scene.usda: /World/Mesh.faceVertexIndices: index 12 out of range (8 points)``.
    """

    def __init__(self, message: str, *, layer: str | None = None, prim: str | None = None,
                 attribute: str | None = None):
        where = ""
        if prim:
            where = prim + (f".{attribute}" if attribute else "")
        elif attribute:
            where = attribute
        parts = [p for p in (layer, where) if p]
        super().__init__(": ".join(parts + [message]))
        self.layer, self.prim, self.attribute = layer, prim, attribute
        self.where, self.reason = where, message  # "/Prim.attribute" and what is wrong there


class SettingsError(WarpshadeError):
    """A render setting is out of range or malformed (resolution, spp, threads, ...).

    With `field` (a `RenderSettings` field, or ``frames``), the message is
    ``"<field>: <reason>"``; front ends read `field` and `reason` to say it their way (the
    CLI names the flag, the service's API the request field)."""

    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(f"{field}: {message}" if field else message)
        self.field, self.reason = field, message
