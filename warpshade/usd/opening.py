"""Opening a stage: its root layer, an optional session layer over it, variant selections
authored in that session layer; USD's own errors as one line naming the file, its warnings
(composition, asset resolution) as one-line warnings."""
from __future__ import annotations

import os

from pxr import Sdf, Tf, Usd

from ..errors import SceneError
from .diagnostics import log, usd_diagnostics


def open_stage(path: str, session_layer: str | None = None,
               variants: list[tuple[str, str, str]] = ()) -> Usd.Stage:
    """Open a USD layer as a stage, with an optional session layer file over it and variant
    selections (prim path, variant set, variant) authored in the session layer. Raises
    SceneError naming the file, prim, variant set or variant on any failure."""
    with usd_diagnostics() as usd_warnings:  # composition and asset resolution
        stage = _open(path, session_layer)
        if variants:
            with Usd.EditContext(stage, stage.GetSessionLayer()):
                for prim_path, set_name, value in variants:
                    select_variant(stage, prim_path, set_name, value)
    for line in usd_warnings:
        log.warning(line)
    return stage


def select_variant(stage, prim_path: str, set_name: str, value: str) -> None:
    layer = stage.GetRootLayer().identifier
    prim = stage.GetPrimAtPath(prim_path) if Sdf.Path.IsValidPathString(prim_path) else None
    if not prim:
        raise SceneError(f"--variant: no prim at {prim_path}", layer=layer)
    sets = prim.GetVariantSets()
    if not sets.HasVariantSet(set_name):
        raise SceneError(f"--variant: no variant set {set_name!r} (it has "
                         f"{', '.join(sets.GetNames()) or 'none'})", layer=layer, prim=prim_path)
    variant_set = sets.GetVariantSet(set_name)
    names = variant_set.GetVariantNames()
    if value not in names:
        raise SceneError(f"--variant: {set_name} has no variant {value!r} (it has "
                         f"{', '.join(names)})", layer=layer, prim=prim_path)
    variant_set.SetVariantSelection(value)


def _open(path: str, session_layer: str | None) -> Usd.Stage:
    if not os.path.exists(path):
        raise SceneError("no such file", layer=path)
    if os.path.isdir(path):
        raise SceneError("is a folder, not a USD file", layer=path)
    if not Sdf.FileFormat.FindByExtension(os.path.splitext(path)[1].lstrip(".") or "-"):
        raise SceneError("is not a USD file (unknown extension)", layer=path)
    session = None
    if session_layer is not None:
        if not os.path.isfile(session_layer):
            raise SceneError("--session-layer: no such file", layer=session_layer)
        try:
            session = Sdf.Layer.FindOrOpen(session_layer)
        except Tf.ErrorException as error:
            raise SceneError(f"--session-layer: cannot be opened as USD: {first_line(error)}",
                             layer=session_layer) from None
        if session is None:
            raise SceneError("--session-layer: cannot be opened as USD", layer=session_layer)
    try:
        stage = (Usd.Stage.Open(path) if session is None
                 else Usd.Stage.Open(Sdf.Layer.FindOrOpen(path), session))
    except Tf.ErrorException as error:
        raise SceneError(f"cannot be opened as USD: {first_line(error)}", layer=path) from None
    if stage is None:
        raise SceneError("cannot be opened as USD", layer=path)
    return stage


def first_line(error: Exception) -> str:
    """The first message of a Tf error ("Error in 'func' at line N in file F : 'message'")."""
    first = [part for part in str(error).split("Error in ") if part.strip()][0]
    message = first.split(" : ", 1)[1] if " : " in first else first
    return " ".join(message.split()).strip("'\" ")[:300]
