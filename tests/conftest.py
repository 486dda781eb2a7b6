"""Suite-wide checks: no image rendered anywhere in the suite contains NaN or Inf (every input
in the tests is finite; docs/stability.md)."""
from __future__ import annotations

import numpy as np
import pytest

from warpshade import render


@pytest.fixture(autouse=True)
def no_nan_or_inf_in_any_render(monkeypatch):
    original = render.Renderer.render

    def checked(self, *args, **kwargs):
        image = original(self, *args, **kwargs)
        assert np.isfinite(image).all(), "a render produced NaN or Inf from finite input"
        return image

    monkeypatch.setattr(render.Renderer, "render", checked)
    yield
