"""Headless verification renders through pyrender (EGL on Mesa's software renderer).

``PYOPENGL_PLATFORM`` must be chosen before OpenGL is first imported; :func:`pyrender_module`
sets it to ``egl`` unless the user chose a platform already, then imports pyrender lazily.
"""

from __future__ import annotations

import functools
import os

import numpy as np

from avatar.errors import RenderError


@functools.lru_cache(maxsize=1)
def pyrender_module():
    """The ``pyrender`` module, imported on first use with EGL as the default OpenGL platform.

    Raises:
        RenderError: pyrender (or its EGL libraries) cannot be imported.
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import pyrender
    except ImportError as exc:
        raise RenderError(f"pyrender cannot be imported ({exc}): run `make setup` (it installs "
                          "libegl1, libegl-mesa0 and libgl1-mesa-dri)") from exc
    return pyrender


class Renderer:
    """An offscreen renderer; one OpenGL context per process, reused for every view.

    Creating and deleting an EGL context costs a few hundred milliseconds, so
    :func:`get_renderer` keeps one. The context belongs to the thread that made it.
    """

    def __init__(self) -> None:
        pyrender = pyrender_module()
        try:
            self._r = pyrender.OffscreenRenderer(64, 64)
        except (RuntimeError, OSError, ValueError, AttributeError, ImportError) as exc:
            raise RenderError(f"the headless renderer could not start ({type(exc).__name__}: "
                              f"{exc}); check PYOPENGL_PLATFORM (egl or osmesa) and that the "
                              "Mesa EGL libraries are installed (`make setup`)") from exc

    def close(self) -> None:
        self._r.delete()

    def render(self, vertices, faces, *, size: tuple[int, int], uv=None, texture=None,
               colors=None, view: np.ndarray, xmag: float, ymag: float, flat: bool = True,
               encode: bool = True, lighting: str = "headlight"):
        """Render a mesh with an orthographic camera.

        Args:
            size: (width, height) of the image in pixels.
            vertices: (V, 3) world metres. faces: (F, 3).
            uv: (V, 2) glTF-convention UVs with ``texture`` (S, S, 3) uint8, or
            colors: (V, 3) uint8 vertex colours; neither: a shaded grey surface.
            view: (4, 4) camera -> world pose (the camera looks down its -Z).
            xmag, ymag: half the view's width and height in metres.
            flat: unlit colours (texture as is); False: shaded with ``lighting``.
            lighting: ``headlight`` (one light along the view, ambient 0.35: what the
                synthetic photos and the evaluation's renders use) or ``studio`` (a key light
                from the upper left of the view, a weak fill from the right, little ambient:
                the shape's folds, terraces and fins show, for renders a person inspects).
            encode: re-encode the framebuffer with :func:`linear_to_srgb` (right for lit
                renders, whose shader works in linear light); False: the framebuffer as is,
                which for a flat render is the texture's or the vertex colours' stored sRGB
                values (pyrender's flat shader neither decodes nor lights them).

        Returns:
            colour (H, W, 3) uint8, mask (H, W) bool, depth (H, W) float32 (0: background).
        """
        return self.render_views(vertices, faces, [(view, xmag, ymag, size)], uv=uv,
                                 texture=texture, colors=colors, flat=flat, encode=encode,
                                 lighting=lighting)[0]

    def render_views(self, vertices, faces, views, *, uv=None, texture=None, colors=None,
                     flat: bool = True, encode: bool = True, lighting: str = "headlight"):
        """Render one mesh from several cameras, uploading it once.

        Args:
            views: sequence of (view (4, 4), xmag, ymag, (width, height)); see :meth:`render`
                for the other arguments.

        Returns:
            list of (colour, mask, depth), one per view.
        """
        pyrender = pyrender_module()
        import trimesh
        from PIL import Image

        if lighting not in LIGHTS:
            raise ValueError(f"unknown lighting {lighting!r}: choose one of {', '.join(LIGHTS)}")
        if texture is not None:
            # An explicit material: trimesh's default one carries a diffuse factor of 0.4,
            # which pyrender multiplies into the texture (every render 40% as bright).
            material = trimesh.visual.material.PBRMaterial(
                baseColorTexture=Image.fromarray(texture), baseColorFactor=[255, 255, 255, 255],
                metallicFactor=0.0, roughnessFactor=1.0)
            visual = trimesh.visual.TextureVisuals(
                uv=np.stack((uv[:, 0], 1.0 - uv[:, 1]), axis=1), material=material)
        elif colors is not None:
            visual = trimesh.visual.ColorVisuals(vertex_colors=colors)
        else:
            visual = None
        tm = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
        if visual is None:
            material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(0.75, 0.75, 0.78, 1.0),
                                                          metallicFactor=0.0, roughnessFactor=0.8)
            mesh = pyrender.Mesh.from_trimesh(tm, material=material, smooth=True)
        else:
            mesh = pyrender.Mesh.from_trimesh(tm, smooth=True)
        ambient, lights = LIGHTS[lighting]
        scene = pyrender.Scene(bg_color=(0, 0, 0, 0), ambient_light=(ambient,) * 3)
        scene.add(mesh)
        cam = pyrender.OrthographicCamera(xmag=1.0, ymag=1.0, znear=0.01, zfar=20.0)
        cam_node = scene.add(cam, pose=np.eye(4))
        light_nodes = [(scene.add(pyrender.DirectionalLight(intensity=intensity),
                                  pose=np.eye(4)), _toward(direction))
                       for intensity, direction in lights]
        flags = pyrender.RenderFlags.RGBA | (pyrender.RenderFlags.FLAT if flat else 0)
        out = []
        for view, xmag, ymag, size in views:
            cam.xmag, cam.ymag = float(xmag), float(ymag)
            scene.set_pose(cam_node, view)
            for node, turn in light_nodes:
                scene.set_pose(node, view @ turn)
            self._r.viewport_width, self._r.viewport_height = int(size[0]), int(size[1])
            colour, depth = self._r.render(scene, flags=flags)
            rgb = colour[..., :3]
            out.append((linear_to_srgb(rgb) if encode else np.ascontiguousarray(rgb),
                        depth > 0, depth))
        return out


#: Lighting name -> (ambient, [(intensity, direction the light travels in the camera's frame:
#: x right, y up, the view along -z)]).
LIGHTS = {
    "headlight": (0.35, [(3.0, (0.0, 0.0, -1.0))]),
    "studio": (0.02, [(1.8, (0.8, -0.55, -0.6)), (0.2, (-0.7, 0.1, -0.7))]),
}


def _toward(direction) -> np.ndarray:
    """(4, 4) rotation whose -Z axis is ``direction`` (3,) (a directional light shines along
    its -Z), its X axis horizontal in the camera's frame."""
    d = np.asarray(direction, np.float64)
    z = -d / np.linalg.norm(d)
    x = np.cross((0.0, 1.0, 0.0), z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack((x, np.cross(z, x), z), axis=1)
    return pose


_SRGB = np.clip(255.0 * (np.arange(256) / 255.0) ** (1 / 2.2), 0, 255).astype(np.uint8)


def linear_to_srgb(colour: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 linear framebuffer values -> uint8 sRGB (pyrender decodes sRGB textures
    to linear light and writes linear values; this re-encodes them, gamma 2.2)."""
    return _SRGB[colour]


@functools.lru_cache(maxsize=1)
def get_renderer() -> Renderer:
    """The process's renderer (created on first use)."""
    return Renderer()


def look_from(centre: np.ndarray, yaw_degrees: float, distance: float = 5.0) -> np.ndarray:
    """Camera pose looking at ``centre`` horizontally from angle ``yaw`` about +Y.

    yaw 0 looks from +Z (the avatar's front), 90 from +X (its left side), 180 from behind.
    Returns a (4, 4) camera -> world matrix.
    """
    a = np.radians(yaw_degrees)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    pose[:3, 3] = np.asarray(centre) + distance * pose[:3, 2]
    return pose


def camera_view(camera, depth: float = 5.0):
    """The pose and magnifications reproducing a fit's orthographic photo camera.

    Returns (view (4, 4), xmag, ymag) for :meth:`Renderer.render` at the photo's size.
    """
    x = (camera.width / 2 - camera.cx) / camera.scale
    y = (camera.cy - camera.height / 2) / camera.scale
    view = np.eye(4)
    view[:3, 3] = (x, y, depth)
    return view, camera.width / (2 * camera.scale), camera.height / (2 * camera.scale)
