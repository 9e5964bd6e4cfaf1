"""The demo room as an exact renderer, for checking NPR and the anchor index against known
geometry."""

import numpy as np

from nacr_core import demo
from nacr_core import geometry as geo


class AnalyticRenderer:
    """The demo room (`nacr_core.demo`) with the NeRF's `render_image` interface: RGB, depth
    along the unit ray and accumulation, exact."""

    def __init__(self, seed: int = 0, gain_3=(1.0, 1.0, 1.0)):
        self.seed, self.gain = seed, gain_3

    def render_image(self, K_33, R_wfc_33, centre_3, width, height, appearance=None, mask=None):
        o, d = geo.pixel_rays(K_33, R_wfc_33, centre_3, width, height)
        t, surf = demo.cast(o, d)
        rgb = demo.surface_colour(o + t[:, None] * d, surf, self.seed) * self.gain
        rgb, t = np.clip(rgb, 0, 1).reshape(height, width, 3), t.reshape(height, width)
        acc = np.ones((height, width))
        if mask is not None:  # as SceneNerf.render_image: nothing outside the mask
            rgb[~mask], t[~mask], acc[~mask] = 0.0, np.nan, 0.0
        return rgb, t, acc
