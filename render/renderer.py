"""PyBullet's TinyRenderer in its own DIRECT client: one per process, owning the scene bodies.

The software TinyRenderer is used because it honours ``lightDirection`` and the ambient /
diffuse / specular coefficients and renders shadows; the hardware OpenGL path ignores them.
"""

from __future__ import annotations

import numpy as np

from render.camera import Intrinsics
from render.lights import Sun


def pybullet():
    """The ``pybullet`` module, imported on first use.

    Its import prints a build banner on stderr; importing it only where a client is made keeps
    that line out of every ``eatraj`` command that does not render (and out of error output).
    """
    import pybullet as pb

    return pb


RENDERER_NAME = "pybullet.ER_TINY_RENDERER"

# TinyRenderer samples each pixel at its corner rather than its centre: rendered content sits
# half a pixel right and up of the ideal pinhole image (measured on flat squares, 30 positions:
# +0.52 px in u, -0.48 px in v). The projection matrix is shifted to cancel it, so the images
# match the intrinsics ``K`` with the OpenCV pixel-centre convention.
TINY_RENDERER_SHIFT_PX = (-0.5, 0.5)


class TinyRenderer:
    """A PyBullet DIRECT client and its ``getCameraImage`` call (TinyRenderer).

    Create it inside the process that renders (a PyBullet client is not shareable across
    processes); :meth:`close` disconnects it.
    """

    name = RENDERER_NAME

    def __init__(self) -> None:
        self.pb = pybullet()
        self.client = self.pb.connect(self.pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet: could not connect a DIRECT client")

    def render(
        self, intrinsics: Intrinsics, view: list[float], sun: Sun
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render the client's bodies; returns ``rgb: [H, W, 3]`` uint8 and ``seg: [H, W]``.

        ``seg`` holds the body id of each pixel and ``-1`` for the background.
        """
        w, h = intrinsics.width, intrinsics.height
        pb = self.pb
        _, _, rgba, _, seg = pb.getCameraImage(
            w,
            h,
            viewMatrix=view,
            projectionMatrix=intrinsics.projection_matrix(TINY_RENDERER_SHIFT_PX),
            renderer=pb.ER_TINY_RENDERER,
            physicsClientId=self.client,
            **sun.tiny_renderer_args(),
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3]
        return rgb, np.asarray(seg, dtype=np.int32).reshape(h, w)

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self.client >= 0 and self.pb.isConnected(self.client):
            self.pb.disconnect(self.client)
        self.client = -1
