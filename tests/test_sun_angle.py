"""The Sun-angle copies that the layer rule forces agree: render's and the envelope's (which the
planner and the report use), on random positions and Sun directions."""

from __future__ import annotations

import numpy as np

from envelope.sun import SUN
from envelope.sun import sun_angle as envelope_sun_angle
from render.lights import Sun
from render.lights import sun_angle as render_sun_angle


def test_render_and_envelope_sun_angles_agree_on_random_inputs() -> None:
    rng = np.random.default_rng(np.random.SeedSequence([15, 2]))
    for _ in range(20):
        P = rng.normal(scale=rng.uniform(0.1, 50.0), size=(4, 7, 3))
        d = rng.normal(size=3)
        s = d / np.linalg.norm(d)
        angle = envelope_sun_angle(P, d)
        assert angle.shape == (4, 7)
        np.testing.assert_allclose(render_sun_angle(P, s), angle, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Sun(direction=tuple(d)).sun_angle(P), angle, rtol=0, atol=1e-12)
    P = rng.normal(size=(100, 3))
    np.testing.assert_array_equal(render_sun_angle(P, SUN), envelope_sun_angle(P))


def test_sun_angle_is_the_angle_to_the_sun_direction() -> None:
    P = np.array([[-3.0, 0.0, 0.0], [0.0, 2.0, 0.0], [5.0, 0.0, 0.0], [-1.0, 1.0, 0.0]])
    expected = np.array([0.0, np.pi / 2, np.pi, np.pi / 4])
    np.testing.assert_allclose(envelope_sun_angle(P), expected, atol=1e-12)
    np.testing.assert_allclose(render_sun_angle(P, SUN), expected, atol=1e-12)
