"""A Walabot-like simulated scanner that gives the raw 3D image, and a family of such scanners.

:class:`CubeScanner` computes the raw image a Walabot's ``GetRawImage`` returns -- a
``[x][y][z]`` cube of 0..255 counts over the arena and the depth range -- for hidden pipes
(:class:`~mpar_addon.rf.sim_scanner.HiddenPipe`, wall mm, z < 0 behind the face) under a
scanner placed on the wall by ``wall_from_sensor``; :func:`~mpar_addon.rf.sensor.reduce_raw_cube`
turns it into a :class:`~mpar_addon.rf.sensor.SensorFrame` as the Walabot adapter does.  Its
:class:`CubeModel` is a scanner and a wall at once, so that a detector can be tried on scanners
it was not tuned on (:func:`draw_model` draws one at random):

* the echo of a pipe comes from its near surface (depth ``centre - radius``), falls off with
  depth (``exp(-depth / attenuation_mm)``), spreads laterally by the beam
  (``beam_scale * (beam_sigma0_mm + beam_sigma_per_mm * depth)``, widened by the radius) and in
  range by ``range_sigma_mm``;
* the wall: a smooth background (strong near the face, falling with depth, slowly varying along
  the wall), a fine texture fixed in wall coordinates (aggregate, voids), and a layer echo (an
  interface at ``layer_depth_mm`` over the whole wall);
* per frame: gain jitter, speckle (multiplicative, per voxel), noise, rare impulses, then the
  device's 8-bit rounding (``counts_per_unit`` counts per unit amplitude, clipped to 0..255).

Units: mm, amplitudes in the scanner's arbitrary unit (an unattenuated 20 mm pipe peaks ~1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import apply_homography
from .sensor import ScannerSpec, sensor_from_image
from .sim_scanner import HiddenPipe

__all__ = ["CubeModel", "CubeScanner", "draw_model", "UNSEEN_MODEL"]


@dataclass(frozen=True)
class CubeModel:
    """One simulated scanner on one wall (see the module docstring; lengths mm).

    ``beam_sigma0_mm``, ``beam_sigma_per_mm``: the true beam (``beam_scale`` times it is the
    lateral sigma); the spec the detector is given may differ.
    """

    name: str = "cube"
    beam_sigma0_mm: float = 5.0
    beam_sigma_per_mm: float = 0.12
    beam_scale: float = 1.0
    range_sigma_mm: float = 10.0
    attenuation_mm: float = 70.0
    n_depth: int = 21
    background: float = 0.15
    background_decay_mm: float = 25.0
    texture: float = 0.02
    layer_amp: float = 0.0
    layer_depth_mm: float = 60.0
    gain_jitter: float = 0.05
    speckle: float = 0.2
    noise: float = 0.02
    spike_rate: float = 0.001
    counts_per_unit: float = 220.0

    def __post_init__(self):
        vals = asdict(self)
        vals.pop("name")
        if not all(math.isfinite(float(v)) for v in vals.values()):
            raise ConfigError(f"cube model {self.name!r} has a non-finite value")
        if not (self.beam_sigma0_mm > 0 and self.beam_sigma_per_mm >= 0 and self.beam_scale > 0):
            raise ConfigError(f"cube model {self.name!r}: the beam must have a positive width")
        if self.n_depth < 2 or self.range_sigma_mm <= 0 or self.attenuation_mm <= 0:
            raise ConfigError(
                f"cube model {self.name!r}: n_depth >= 2, range_sigma_mm and attenuation_mm > 0"
            )

    def beam_sigma_mm(self, depth_mm):
        return self.beam_scale * (self.beam_sigma0_mm + self.beam_sigma_per_mm * np.asarray(depth_mm, float))


#: the scanner of the "unseen" test: a Walabot-like raw cube, a beam ~9 + 0.24 depth mm wide, a
#: smooth background and texture, a layer echo, gain jitter, speckle, 8-bit rounding
UNSEEN_MODEL = CubeModel(
    "unseen walabot-like",
    beam_sigma0_mm=9.0,
    beam_sigma_per_mm=0.24,
    beam_scale=1.0,
    range_sigma_mm=12.0,
    attenuation_mm=50.0,
    background=0.18,
    texture=0.025,
    layer_amp=0.45,
    layer_depth_mm=45.0,
    gain_jitter=0.06,
    speckle=0.25,
    noise=0.03,
)


def draw_model(rng: np.random.Generator, spec: ScannerSpec, name: str = "") -> CubeModel:
    """A scanner and wall at random: beam x0.5..2 of the spec's (log-uniform), attenuation
    35..80 mm, range resolution 7..15 mm, background, texture, a layer echo (in 3 of 4 walls),
    gain jitter, speckle, noise."""
    return CubeModel(
        name or "random",
        beam_sigma0_mm=spec.beam_sigma0_mm,
        beam_sigma_per_mm=spec.beam_sigma_per_mm,
        beam_scale=float(math.exp(rng.uniform(math.log(0.5), math.log(2.0)))),
        range_sigma_mm=float(rng.uniform(7.0, 15.0)),
        attenuation_mm=float(rng.uniform(35.0, 80.0)),
        background=float(rng.uniform(0.05, 0.25)),
        background_decay_mm=float(rng.uniform(15.0, 40.0)),
        texture=float(rng.uniform(0.005, 0.04)),
        layer_amp=float(rng.uniform(0.1, 0.5) if rng.random() < 0.75 else 0.0),
        layer_depth_mm=float(rng.uniform(25.0, 115.0)),
        gain_jitter=float(rng.uniform(0.02, 0.1)),
        speckle=float(rng.uniform(0.1, 0.35)),
        noise=float(rng.uniform(0.015, 0.05)),
        spike_rate=float(rng.uniform(0.0, 0.002)),
        counts_per_unit=float(rng.uniform(160.0, 260.0)),
    )


class CubeScanner:
    """Raw ``[x][y][z]`` 0..255 images of hidden pipes for a :class:`CubeModel` (module docstring).

    Args:
        spec: the scanner's grid and depth range.
        model: the scanner and wall.
        pipes: hidden pipes (wall mm, centreline depth = -z).
        seed: per-frame randomness and the wall's fixed texture.
    """

    def __init__(self, spec: ScannerSpec, model: CubeModel, pipes: Sequence[HiddenPipe] = (), seed: int = 0):
        self.spec, self.model, self.pipes = spec, model, list(pipes)
        self.rng = np.random.default_rng(seed)
        w, h = spec.image_size
        xs, ys = np.meshgrid(np.arange(w), np.arange(h), indexing="ij")  # [x][y] order
        # pixel (i, j) of the raw image [x][y] is image column i, image row h-1-j
        self._pix = np.stack([xs.ravel(), (h - 1 - ys).ravel()], axis=1).astype(np.float64)
        z0, z1 = spec.depth_range_mm
        self.z_mm = z0 + np.arange(model.n_depth) * ((z1 - z0) / (model.n_depth - 1))
        trng = np.random.default_rng(seed + 4243)
        k = 10  # texture: random 3D waves of 12..40 mm, fixed in wall coordinates
        wl = trng.uniform(12.0, 40.0, k)
        d = trng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        self._tex_f = d / wl[:, None]
        self._tex_ph = trng.uniform(0, 2 * math.pi, k)
        kb = 5  # background's slow variation along the wall: waves of 200..800 mm
        wb = trng.uniform(200.0, 800.0, kb)
        ab = trng.uniform(0, math.pi, kb)
        self._bg_f = np.stack([np.cos(ab), np.sin(ab)], axis=1) / wb[:, None]
        self._bg_ph = trng.uniform(0, 2 * math.pi, kb)

    def clean(self, wall_from_sensor: np.ndarray) -> np.ndarray:
        """``(W * H, D)``: the noise-free amplitude (pipes, layer, background, texture)."""
        m = self.model
        pts = apply_homography(np.asarray(wall_from_sensor, float) @ sensor_from_image(self.spec), self._pix)
        z = self.z_mm[None, :]
        coherent = np.zeros((len(pts), len(self.z_mm)))
        for pipe in self.pipes:
            p = pipe.points_mm
            for a, b in zip(p[:-1], p[1:], strict=True):
                ab = b[:2] - a[:2]
                l2 = float(ab @ ab)
                t = np.zeros(len(pts)) if l2 == 0 else np.clip(((pts - a[:2]) @ ab) / l2, 0.0, 1.0)
                closest = a + t[:, None] * (b - a)
                lat = np.linalg.norm(pts - closest[:, :2], axis=1)
                surf = np.maximum(-closest[:, 2] - pipe.radius_mm, 0.5)
                sig = np.hypot(m.beam_sigma_mm(surf), 0.5 * pipe.radius_mm)
                amp = (
                    pipe.reflectivity
                    * math.sqrt(min(pipe.radius_mm, 25.0) / 10.0)
                    * np.exp(-surf / m.attenuation_mm)
                )
                lateral = amp * np.exp(-0.5 * (lat / sig) ** 2)
                coherent += lateral[:, None] * np.exp(-0.5 * ((z - surf[:, None]) / m.range_sigma_mm) ** 2)
        slow = 1.0 + 0.4 * np.cos(2 * math.pi * pts @ self._bg_f.T + self._bg_ph).mean(axis=1)
        if m.layer_amp > 0:
            layer = m.layer_amp * math.exp(-m.layer_depth_mm / m.attenuation_mm) * slow
            coherent += layer[:, None] * np.exp(-0.5 * ((z - m.layer_depth_mm) / m.range_sigma_mm) ** 2)
        xyz = np.concatenate(
            [np.repeat(pts, len(self.z_mm), axis=0), np.tile(-self.z_mm, len(pts))[:, None]], axis=1
        )
        tex = np.cos(2 * math.pi * xyz @ self._tex_f.T + self._tex_ph).sum(axis=1) / math.sqrt(
            len(self._tex_ph) / 2
        )
        tex = m.texture * tex.reshape(len(pts), -1) * np.exp(-z / m.attenuation_mm)
        bg = m.background * slow[:, None] * np.exp(-z / m.background_decay_mm)
        return coherent, bg + tex

    def sense_cube(self, wall_from_sensor: np.ndarray) -> np.ndarray:
        """One raw image ``(W, H, D)`` float32 of whole counts 0..255 ([x][y][z], as the SDK gives it)."""
        m = self.model
        coherent, incoherent = self.clean(wall_from_sensor)
        rng = self.rng
        speck = np.exp(m.speckle * rng.standard_normal(coherent.shape) - 0.5 * m.speckle**2)
        amp = (coherent * speck + incoherent) * (1.0 + m.gain_jitter * rng.standard_normal())
        amp = amp + m.noise * rng.standard_normal(amp.shape)
        spikes = rng.random(amp.shape) < m.spike_rate
        amp[spikes] += rng.uniform(0.2, 0.8, int(spikes.sum()))
        counts = np.clip(np.rint(amp * m.counts_per_unit), 0, 255)
        w, h = self.spec.image_size
        return counts.reshape(w, h, -1).astype(np.float32)
