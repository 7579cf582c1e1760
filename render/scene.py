"""The rendered scene: target bodies in a TinyRenderer client, the Ego camera, the Sun, the Earth.

:class:`Scene` renders one sample of a relative state ``x = [p, v]`` (Hill frame; ``v`` does
not change the image) with an integer ``seed``: the target's attitude, the Earth background and
the camera noise are drawn from the seed's streams (:mod:`render.randomization`), so the same
``(x, seed)`` always gives the same pixels. The result holds what training and PnP need: the
image, the ground-truth keypoint pixels and their visibility, the target quaternion, the
intrinsics and the camera pose.

Visibility of a keypoint: it projects inside the image, in front of the camera, a ray from the
camera to it (stopped ``keypoint_margin_m`` short of the point) hits no part of the target
(PyBullet ``rayTestBatch`` on the parts' collision shapes, so self-occlusion is exact): that is
``in_view``; ``visible`` also asks for a rendered target pixel within 1 px of it (a thin array
seen edge-on at long range can be thinner than a pixel and not rasterized at all).

Anti-aliasing: ``supersample = s`` renders ``s x s`` finer and averages blocks (edges get
fractional coverage, which sub-pixel keypoint regression can use); the intrinsics ``K`` of the
output image are unchanged (block centres map to pixel centres), at about ``s^2`` times the
render cost.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.camera import Intrinsics, look_at, project, view_matrix
from render.lights import Sun
from render.limits import check_camera
from render.randomization import CameraNoise, EarthBackground, random_attitude, sample_streams
from render.renderer import TinyRenderer
from render.rotations import quaternion_matrix
from render.target import DEFAULT_KEYPOINT_COUNT, Target, load_target

TARGET_FIELDS = ("target", "target_keypoints", "target_units", "target_keypoint_count")
"""The scene fields that name the target (it enters job keys by content, ``Target.sha256``)."""
_OMIT = {"omit_if_default": True}  # absent from configs and hashes while at the default


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines the rendered images (the ``[scene]`` table of a render config).

    ``target`` (default ``data/target/target.json``): a primitives JSON, OBJ or URDF file;
    ``target_keypoints``: a keypoints JSON file (body frame, in ``target_units``), or none to
    use the JSON target's own keypoints or choose ``target_keypoint_count`` on a mesh.
    """

    camera: Intrinsics = field(default_factory=Intrinsics)
    sun: Sun = field(default_factory=Sun)
    earth: EarthBackground = field(default_factory=EarthBackground)
    noise: CameraNoise = field(default_factory=CameraNoise)
    keypoint_margin_m: float = 0.03
    supersample: int = 1
    target: Path | None = field(default=None, metadata=_OMIT)
    target_keypoints: Path | None = field(default=None, metadata=_OMIT)
    target_units: str = field(default="m", metadata=_OMIT)
    target_keypoint_count: int = field(default=DEFAULT_KEYPOINT_COUNT, metadata=_OMIT)

    def __post_init__(self) -> None:
        if not self.keypoint_margin_m >= 0:
            raise ValueError("keypoint_margin_m must be non-negative")
        if not 1 <= self.supersample <= 4:
            raise ValueError("supersample must be in 1..4")
        check_camera(self.camera.width, self.camera.height, self.supersample)
        if any(
            getattr(self, f.name) != f.default
            for f in dataclasses.fields(self)
            if f.name in TARGET_FIELDS
        ):
            self.load_target()  # validate now: one error line before anything runs

    def load_target(self) -> Target:
        """The scene's target model (cached; validated, see :func:`render.target.load_target`)."""
        from render.target import DEFAULT_TARGET

        return load_target(
            self.target or DEFAULT_TARGET,
            self.target_keypoints,
            self.target_units,
            self.target_keypoint_count,
        )

    def describe(self) -> dict:
        """The scene settings without the target's file names (hashed: the target enters by
        content, :attr:`render.target.Target.sha256`)."""
        out = dataclasses.asdict(self)
        for name in TARGET_FIELDS:
            out.pop(name)
        return out


@dataclass(frozen=True)
class Sample:
    """One rendered sample.

    Attributes
    ----------
    image : [H, W, 3] uint8, the noisy camera image.
    keypoints_px : [K, 2], ground-truth keypoint pixels (OpenCV convention, may be out of frame).
    visible : [K] bool, ``in_view`` and on a rendered target pixel (within 1 px).
    in_view : [K] bool, in frame and not self-occluded (ray test).
    q_target : [4], target attitude ``[x, y, z, w]`` rotating body vectors into the Hill frame.
    K : [3, 3], camera intrinsics.
    R_CH : [3, 3], camera rotation (``X_C = R_CH (X_H - p)``); ``p : [3]`` camera position.
    mask : [H, W] bool, target pixels (at least half covered when supersampling).
    earth : bool, whether the Earth is in the background.
    """

    image: np.ndarray
    keypoints_px: np.ndarray
    visible: np.ndarray
    in_view: np.ndarray
    q_target: np.ndarray
    K: np.ndarray
    R_CH: np.ndarray
    p: np.ndarray
    mask: np.ndarray
    earth: bool


def on_mask(uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Whether each pixel ``uv: [K, 2]`` has a ``mask: [H, W]`` pixel within 1 px, ``[K]``."""
    import cv2  # OpenCV on first use: keeps the scene schema light for the CLI

    h, w = mask.shape
    # Pad by one, dilate 3 x 3: a lookup at a rounded pixel (clipped to [-1, size]) answers it.
    near = cv2.dilate(np.pad(mask.astype(np.uint8), 1), np.ones((3, 3), np.uint8))
    cols = np.clip(np.rint(uv[:, 0]).astype(int), -1, w) + 1
    rows = np.clip(np.rint(uv[:, 1]).astype(int), -1, h) + 1
    return near[rows, cols] > 0


class Scene:
    """The target, camera, Sun and background in one PyBullet client (create one per process)."""

    def __init__(self, config: SceneConfig | None = None, target: Target | None = None) -> None:
        self.config = config or SceneConfig()
        self.target = target or self.config.load_target()
        self.renderer = TinyRenderer()
        self._bodies = [self._add_part(part) for part in self.target.parts]
        cam = self.config.camera
        cols, rows = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
        pix = np.stack([cols, rows, np.ones_like(cols)], axis=-1).astype(float)
        rays = pix @ np.linalg.inv(cam.K).T
        unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        self._rays_C = np.ascontiguousarray(np.moveaxis(unit, -1, 0), dtype=np.float32)
        self._half_diagonal = math.atan(math.hypot(cam.width, cam.height) / 2 / cam.focal_px)

    def _add_part(self, part) -> int:
        pb, client = self.renderer.pb, self.renderer.client
        if part.mesh is not None:
            return self._add_mesh(part)
        if part.shape == "box":
            shape = {"shapeType": pb.GEOM_BOX, "halfExtents": list(part.size)}
            visual = pb.createVisualShape(
                rgbaColor=part.rgba, specularColor=part.specular, physicsClientId=client, **shape
            )
            collision = pb.createCollisionShape(physicsClientId=client, **shape)
        else:
            radius, length = part.size
            visual = pb.createVisualShape(
                pb.GEOM_CYLINDER,
                radius=radius,
                length=length,
                rgbaColor=part.rgba,
                specularColor=part.specular,
                physicsClientId=client,
            )
            collision = pb.createCollisionShape(
                pb.GEOM_CYLINDER, radius=radius, height=length, physicsClientId=client
            )
        return pb.createMultiBody(
            0.0, collision, visual, basePosition=part.position, physicsClientId=client
        )

    def _add_mesh(self, part) -> int:
        """A static body of the part's triangles: flat-shaded visual, exact trimesh collision."""
        pb, client = self.renderer.pb, self.renderer.client
        tris = part.mesh.triangles()  # [F, 3, 3]
        normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        corners = tris.reshape(-1, 3).tolist()
        indices = list(range(len(corners)))
        visual = pb.createVisualShape(
            pb.GEOM_MESH,
            vertices=corners,
            indices=indices,
            normals=np.repeat(normal, 3, axis=0).tolist(),
            rgbaColor=part.rgba,
            specularColor=part.specular,
            physicsClientId=client,
        )
        collision = pb.createCollisionShape(
            pb.GEOM_MESH,
            vertices=part.mesh.vertices.tolist(),
            indices=part.mesh.faces.reshape(-1).tolist(),
            flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=client,
        )
        return pb.createMultiBody(0.0, collision, visual, physicsClientId=client)

    @property
    def K(self) -> np.ndarray:
        """Camera intrinsics ``[3, 3]``."""
        return self.config.camera.K

    def pose_target(self, q: np.ndarray) -> None:
        """Place every part for the target attitude ``q: [4]`` (centre at the Hill origin)."""
        R = quaternion_matrix(q)
        for body, part in zip(self._bodies, self.target.parts, strict=True):
            self.renderer.pb.resetBasePositionAndOrientation(
                body,
                (R @ np.asarray(part.position)).tolist(),
                list(q),
                physicsClientId=self.renderer.client,
            )

    def keypoints(
        self, q: np.ndarray, p: np.ndarray, R_CH: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pixels ``[K, 2]`` and visibility ``[K]`` of the keypoints for a posed target."""
        cam = self.config.camera
        P_H = self.target.keypoints @ quaternion_matrix(q).T
        uv, depth = project(P_H, R_CH, p, cam.K)
        in_frame = ((uv >= -0.5) & (uv <= np.array([cam.width, cam.height]) - 0.5)).all(axis=1)
        in_frame &= depth > cam.near
        ray = P_H - p
        ends = P_H - self.config.keypoint_margin_m * ray / np.linalg.norm(
            ray, axis=1, keepdims=True
        )
        hits = self.renderer.pb.rayTestBatch(
            [list(p)] * len(P_H), ends.tolist(), physicsClientId=self.renderer.client
        )
        unoccluded = np.array([hit[0] < 0 for hit in hits])
        return uv, in_frame & unoccluded

    def _render_target(self, view: list[float]) -> tuple[np.ndarray, np.ndarray]:
        """Target intensities ``[H, W, 3]`` (black space) and pixel coverage ``[H, W]``.

        With ``supersample = s`` the render is ``s`` times finer and box-filtered down.
        """
        cam, s = self.config.camera, self.config.supersample
        fine = dataclasses.replace(cam, width=s * cam.width, height=s * cam.height)
        rgb, seg = self.renderer.render(fine, view, self.config.sun)
        covered = seg >= 0  # TinyRenderer's background is white; space is black.
        image = rgb * (covered[..., None] * np.float32(1.0 / 255.0))
        if s == 1:
            return image, covered.astype(np.float32)
        import cv2

        # INTER_AREA at an integer factor is the s x s block mean (float32 in, float32 out).
        size = (cam.width, cam.height)
        coverage = cv2.resize(covered.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA), coverage

    def render(self, x: np.ndarray, seed: int, attitude: np.ndarray | None = None) -> Sample:
        """Render the state ``x: [6]`` (or ``[3]``, the position) with the sample ``seed``.

        ``attitude`` fixes the target quaternion instead of drawing it from the seed.

        Raises
        ------
        ValueError
            If the camera would be inside the target's bounding sphere.
        """
        p = np.asarray(x, dtype=float)[:3]
        radius = self.target.bounding_radius
        if not np.linalg.norm(p) > radius:
            raise ValueError(
                f"camera at range {np.linalg.norm(p):.3g} m is inside the target "
                f"(bounding radius {radius:.3g} m)"
            )
        streams = sample_streams(seed)
        q = (
            random_attitude(streams["attitude"])
            if attitude is None
            else np.asarray(attitude, float)
        )
        self.pose_target(q)
        R_CH = look_at(p)
        cfg = self.config
        image, coverage = self._render_target(view_matrix(R_CH, p))
        earth = cfg.earth.draw(
            image,
            1.0 - coverage,
            self._rays_C,
            R_CH @ cfg.sun.s,
            self._half_diagonal,
            streams["background"],
        )
        noisy = cfg.noise.apply(image, streams["noise"])
        uv, in_view = self.keypoints(q, p, R_CH)
        mask = coverage >= 0.5
        return Sample(
            image=noisy,
            keypoints_px=uv,
            visible=in_view & on_mask(uv, coverage > 0),
            in_view=in_view,
            q_target=q,
            K=cfg.camera.K,
            R_CH=R_CH,
            p=p,
            mask=mask,
            earth=earth,
        )

    def close(self) -> None:
        """Release the PyBullet client."""
        self.renderer.close()
