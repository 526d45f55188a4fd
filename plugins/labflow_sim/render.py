"""Image formation: what the slide looks like, lit, through the lens, on a noisy sensor.

A scene is painted in the robot frame (the slide's appearance on its truth raster), pulled
into the image through the camera's exact pixel -> surface map with ``cv2.remap``, then lit
(uneven light, vignetting, optional glare), dusted, blurred and given sensor noise. Colours
and lighting come from a :class:`Look`; ``LOOKS`` holds presets the default never uses, and
:func:`random_look` draws new ones, so vision code is not tuned to one appearance.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow_sim.camera import CameraConfig, CameraModel
from labflow_sim.slide import Slide

RGB = tuple[float, float, float]

_DEFAULT_PALETTE: list[tuple[float, RGB]] = [
    (0.00, (238.0, 178.0, 42.0)),  # MAPbBr3: yellow-orange
    (0.25, (226.0, 128.0, 30.0)),  # orange
    (0.50, (165.0, 62.0, 22.0)),  # red-brown
    (0.75, (80.0, 32.0, 22.0)),  # dark brown
    (1.00, (28.0, 22.0, 21.0)),  # MAPbI3: near-black
]


class Look(BaseModel):
    """Colours (display RGB, 0-255) and lighting of a rendered scene."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    palette: list[tuple[float, RGB]] = Field(
        default_factory=lambda: list(_DEFAULT_PALETTE),
        description="film colour against composition x, piecewise linear")
    background_rgb: RGB = (206.0, 206.0, 200.0)  # the bed under the glass
    glass_tint: RGB = (0.96, 0.975, 0.955)  # the glass over the bed
    degraded_rgb: RGB = (196.0, 170.0, 70.0)  # decomposed film (PbI2-like yellow)
    absorb_per_um: float = Field(0.012, ge=0, description="darkening with thickness")
    mottle: float = Field(0.05, ge=0, le=0.5, description="film texture, relative")
    saturation: float = Field(1.0, ge=0, le=2)
    exposure: float = Field(1.0, gt=0, le=3)
    vignette: float = Field(0.25, ge=0, le=0.9)
    gradient: float = Field(0.12, ge=0, le=0.6, description="light falling off across the field")
    gradient_deg: float = 35.0
    light_rgb: RGB = (1.0, 0.98, 0.94)
    glare: float = Field(0.0, ge=0, le=1, description="a soft specular spot")
    glare_at: tuple[float, float] = (0.55, -0.35)  # normalised image coordinates
    dust: float = Field(25.0, ge=0, description="mean number of dust specks per frame")


LOOKS: dict[str, Look] = {
    "default": Look(),
    "dim": Look(exposure=0.6, vignette=0.45, gradient=0.25, gradient_deg=200.0),
    "warm": Look(light_rgb=(1.0, 0.84, 0.62), background_rgb=(222.0, 212.0, 188.0)),
    "dark_bed": Look(background_rgb=(38.0, 40.0, 46.0), glass_tint=(1.12, 1.12, 1.15)),
    "glare": Look(exposure=1.2, glare=0.45, vignette=0.1, dust=60.0),
    "pale": Look(palette=[(0.0, (232.0, 200.0, 120.0)), (0.5, (170.0, 110.0, 80.0)),
                          (1.0, (70.0, 60.0, 58.0))], saturation=0.7, mottle=0.12),
}


def random_look(rng: np.random.Generator) -> Look:
    """A look drawn well beyond the default's colours and lighting."""
    bed = rng.uniform(30, 235)
    bed_rgb = tuple(float(np.clip(bed + rng.normal(0, 12), 0, 255)) for _ in range(3))
    base = np.array([c for _, c in _DEFAULT_PALETTE])
    palette = [(x, tuple(float(v) for v in np.clip(c * rng.uniform(0.75, 1.2, 3), 0, 255)))
               for x, c in zip((0.0, 0.25, 0.5, 0.75, 1.0), base, strict=True)]
    return Look(
        palette=palette,
        background_rgb=bed_rgb,
        absorb_per_um=float(rng.uniform(0.0, 0.025)),
        mottle=float(rng.uniform(0.0, 0.15)),
        saturation=float(rng.uniform(0.6, 1.3)),
        exposure=float(rng.uniform(0.55, 1.3)),
        vignette=float(rng.uniform(0.0, 0.5)),
        gradient=float(rng.uniform(0.0, 0.35)),
        gradient_deg=float(rng.uniform(0, 360)),
        light_rgb=tuple(float(v) for v in rng.uniform(0.75, 1.0, 3)),
        glare=float(rng.uniform(0, 0.4) if rng.random() < 0.4 else 0.0),
        glare_at=(float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.8, 0.8))),
        dust=float(rng.uniform(0, 80)),
    )


def palette_rgb(look: Look, composition: np.ndarray) -> np.ndarray:
    """Film colour (..., 3) at compositions x."""
    xs = np.array([p[0] for p in look.palette])
    cs = np.array([p[1] for p in look.palette])
    x = np.asarray(composition, float)
    return np.stack([np.interp(x, xs, cs[:, k]) for k in range(3)], axis=-1)


def slide_appearance(slide: Slide, look: Look) -> np.ndarray:
    """The slide's colour (display RGB, float32) on its truth raster, edges anti-aliased."""
    m = slide.maps
    res = m.frame.mm_per_px
    f32 = np.float32
    glass = (np.array(look.background_rgb) * np.array(look.glass_tint)).astype(f32)
    out = np.empty(m.shape + (3,), f32)
    out[:] = glass
    # Only cells that a film claims (itself and its thin apron) need colouring.
    cells = np.nonzero(m.owner)
    film_rgb = palette_rgb(look, [0.0] + [f.composition for f in slide.films]).astype(f32)
    t = np.maximum(m.thickness_um[cells], 5.0)
    shade = np.exp(f32(-look.absorb_per_um) * (t - f32(10.0)))
    film = film_rgb[m.owner[cells]] * (shade * (1.0 + f32(look.mottle) * m.mottle[cells]))[:, None]
    film += (np.array(look.degraded_rgb, f32) - film) * (0.6 * m.degraded[cells])[:, None]
    film += (glass - film) * m.pinholes[cells][:, None]
    alpha = np.clip(0.5 + m.edge_mm[cells] / f32(res), 0.0, 1.0)
    out[cells] = glass + (film - glass) * alpha[:, None]
    # A faint line where the glass ends.
    rim = max(1, int(round(0.25 / res)))
    for edge in (np.s_[:rim, :], np.s_[-rim:, :], np.s_[:, :rim], np.s_[:, -rim:]):
        out[edge] *= f32(0.85)
    if look.saturation != 1.0:
        mean = out.mean(-1, keepdims=True)
        out = mean + f32(look.saturation) * (out - mean)
    return np.clip(out, 0, 255, out=out)


def _dust(rng: np.random.Generator, shape: tuple[int, int], mean_count: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """Multiplicative (dark specks) and additive (bright specks) dust layers."""
    h, w = shape
    mul = np.ones((h, w), np.float32)
    add = np.zeros((h, w), np.float32)
    for _ in range(int(rng.poisson(mean_count))):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        sigma = rng.uniform(0.5, 2.2)
        r = int(np.ceil(3 * sigma))
        x0, x1 = max(int(x) - r, 0), min(int(x) + r + 1, w)
        y0, y1 = max(int(y) - r, 0), min(int(y) + r + 1, h)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        blob = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)).astype(np.float32)
        if rng.random() < 0.8:
            mul[y0:y1, x0:x1] *= 1.0 - rng.uniform(0.3, 0.75) * blob
        else:
            add[y0:y1, x0:x1] += rng.uniform(40, 110) * blob
    return mul, add


def finish(scene: np.ndarray, look: Look, camera: CameraConfig, rng: np.random.Generator
           ) -> np.ndarray:
    """Light, dust, blur and sensor noise for a scene (H, W, 3 display RGB) -> BGR uint8."""
    import cv2

    h, w = scene.shape[:2]
    f32 = np.float32
    un = (np.arange(w, dtype=f32) - f32(0.5 * w)) / f32(0.5 * w)
    vn = (np.arange(h, dtype=f32) - f32(0.5 * h)) / f32(0.5 * h)
    uu, vv = np.meshgrid(un, vn)
    g = math.radians(look.gradient_deg)
    light = look.exposure * (1.0 - 0.5 * look.vignette * (uu**2 + vv**2)) * (
        1.0 + look.gradient * (math.cos(g) * uu + math.sin(g) * vv))
    if look.glare > 0:
        gx, gy = look.glare_at
        glare = 255.0 * look.glare * np.exp(-((uu - gx) ** 2 + (vv - gy) ** 2) / (2 * 0.22**2))
    mul, add = _dust(rng, (h, w), look.dust)
    img = scene * (light * mul)[..., None] * np.asarray(look.light_rgb, f32)
    img += (add if look.glare <= 0 else add + glare * mul)[..., None]
    if camera.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), camera.blur_px)
    var = camera.noise_sigma**2 + camera.shot_noise * np.maximum(img, 0.0)
    img += rng.standard_normal(img.shape, dtype=f32) * np.sqrt(var)
    np.clip(img, 0, 255, out=img)
    rgb = np.rint(img, out=img).astype(np.uint8)
    return np.ascontiguousarray(rgb[..., ::-1])  # BGR, like an OpenCV capture


class SimCamera:
    """The simulated camera over a slide: renders frames and knows the exact mapping.

    ``frame(seed)`` is deterministic; ``await capture()`` returns a new frame each call (its
    noise and dust drawn from the camera's seed and a frame counter), as the ``Camera``
    protocol asks.
    """

    def __init__(self, slide: Slide, config: CameraConfig | None = None,
                 look: Look | None = None, seed: int | None = None) -> None:
        self.slide = slide
        self.look = look or Look()
        glass = slide.glass_mm
        self.model = CameraModel(config, look_at=((glass[0] + glass[2]) / 2,
                                                  (glass[1] + glass[3]) / 2),
                                 plane_z=slide.config.z_mm)
        self.seed = slide.config.seed if seed is None else seed
        self._captured = 0
        self._xy: np.ndarray | None = None
        self._appearance: dict[int, np.ndarray] = {}

    @property
    def config(self) -> CameraConfig:
        return self.model.config

    def surface_map(self) -> np.ndarray:
        """(H, W, 2) robot XY seen at each pixel centre, on the slide's true surface."""
        if self._xy is None:
            self._xy = self.model.pixel_plane_map(self.slide.surface.z)
        return self._xy

    def robot_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Exact projection of robot XY (..., 2) on the slide's surface to distorted pixels."""
        xy = np.asarray(xy, float)
        return self.model.robot_to_pixel(xy, self.slide.surface.z(xy[..., 0], xy[..., 1]))

    def _sample_points(self) -> np.ndarray:
        """(H, W, 2) where on the slide (as imaged) each pixel looks."""
        return self.surface_map()

    def scene(self, look: Look | None = None) -> np.ndarray:
        """The noiseless, unlit scene in the image (H, W, 3 display RGB, float32)."""
        import cv2

        look = look or self.look
        key = hash(look.model_dump_json())
        if key not in self._appearance:
            self._appearance = {key: slide_appearance(self.slide, look)}
        px = self.slide.maps.frame.to_px(self._sample_points()).astype(np.float32)
        bed = tuple(float(v) for v in look.background_rgb)
        return cv2.remap(self._appearance[key], px[..., 0], px[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=bed)

    def frame(self, seed: int | Sequence[int] | None = None, look: Look | None = None,
              noise: bool = True) -> np.ndarray:
        """One BGR uint8 frame. ``noise=False`` renders the clean, unlit, dust-free scene."""
        look = look or self.look
        scene = self.scene(look)
        if not noise:
            rgb = np.clip(np.rint(scene), 0, 255).astype(np.uint8)
            return np.ascontiguousarray(rgb[..., ::-1])
        rng = np.random.default_rng(self.seed if seed is None else seed)
        return finish(scene, look, self.config, rng)

    async def capture(self) -> np.ndarray:
        """A new frame (about 0.2 s of rendering, off the event loop's thread)."""
        self._captured += 1
        return await asyncio.to_thread(self.frame, [self.seed, self._captured])

    def label_image(self) -> np.ndarray:
        """uint16 (H, W): 0 = background, i + 1 where pixel centres see ``slide.films[i]``."""
        xy = self.surface_map()
        h, w = xy.shape[:2]
        labels = np.zeros((h, w), np.uint16)
        for i, film in enumerate(self.slide.films):
            uv = self.robot_to_pixel(film.outline.vertices)
            x0, y0 = np.floor(uv.min(0)).astype(int) - 3
            x1, y1 = np.ceil(uv.max(0)).astype(int) + 4
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            if x0 >= x1 or y0 >= y1:
                continue
            inside = film.outline.contains(xy[y0:y1, x0:x1])
            labels[y0:y1, x0:x1][inside] = i + 1
        return labels
