"""Detector and sensor models (registry kind ``mask_noise``): the masks and depth that a real
instance segmenter and depth sensor give, made from a rendered frame's exact ones.

Each model corrupts one :class:`~rfmpose.data.windows.Window` (the depth and labels around one
instance) with a numpy generator and returns the corrupted depth and the instance's mask; the
object cloud is the back-projection of that mask. ``docs/data.md`` ("Detector and sensor
noise") says what each effect does and what its default is modelled on.

* ``none``: the exact mask and depth (what the rendered frame holds).
* ``detector``: the model trained with by default. Lengths are fractions of the object's size
  in pixels, ``L = √(mask area)``; pixel counts are window pixels; ``strength`` scales the
  boundary effects, the quantisation step and every probability (0: the exact mask), not
  the fragment sizes or the cut fraction. Mask effects: boundary offset (dilation when positive, the usual
  case: masks bleed onto the table and what is behind), a shift, a jagged boundary, a
  closing that fills concavities (a mug's handle hole), false-positive fragments next to
  the object, and cuts (a part of the object missed). Sensor effects: flying pixels at depth
  discontinuities, holes, and disparity quantisation.
* ``lowres_mask``: a held-out model, never trained with: the mask a Mask R-CNN head pastes
  back (the exact mask resampled on a 28 × 28 grid over a jittered box, bilinearly upsampled
  and thresholded at 0.5), and depth read at randomly shifted pixels with drop-outs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import ndimage

from rfmpose.registry import register


def smooth_field(shape: tuple[int, int], scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """A zero-mean, unit-variance Gaussian random field with correlation length ``scale_px``
    (smoothed white noise on a grid ``scale_px / 2`` coarser, upsampled bilinearly)."""
    step = max(float(scale_px) / 2.0, 1.0)
    coarse = [int(math.ceil(n / step)) + 2 for n in shape]
    field = ndimage.gaussian_filter(rng.standard_normal(coarse), 1.0, mode="wrap")
    rows, cols = (np.arange(n) / step + 0.5 for n in shape)
    field = ndimage.map_coordinates(field, np.meshgrid(rows, cols, indexing="ij"), order=1)
    std = field.std()
    return field / std if std > 0 else field


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Pixels' signed distance to the mask boundary: > 0 outside, < 0 inside (±1 next to it)."""
    return ndimage.distance_transform_edt(~mask) - ndimage.distance_transform_edt(mask)


def _disk(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius * radius


def _probability(p: float) -> float:
    return min(max(float(p), 0.0), 1.0)


@register("mask_noise", "none")
class ExactMasks:
    """The exact instance mask and depth of the frame (no noise)."""

    strength = 0.0

    def corrupt(self, window: Any, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(depth_mm, mask)`` of the window, unchanged."""
        return window.depth, window.mask


@register("mask_noise", "detector")
class DetectorNoise:
    """Mask errors of an instance segmenter and the artefacts of a depth sensor.

    Args:
        strength: Scales the boundary effects, the quantisation step and every probability
            below (0: exact masks and depth); fragment sizes and the cut fraction stay.
        prob: Probability that an object is corrupted at all (else it keeps its exact mask and
            depth): training on a mix keeps the accuracy on clean inputs.
        dilation: Mean boundary offset, a fraction of ``L`` (> 0 grows the mask).
        dilation_std: Its spread across objects (fraction of ``L``).
        shift: Standard deviation of the mask's shift along each image axis (fraction of ``L``).
        jag: Amplitude of the boundary's random waviness (fraction of ``L``).
        jag_scale: Correlation length of that waviness (fraction of ``L``).
        closing: Radius of a morphological closing (fraction of ``L``): fills holes and gaps.
        fragment_prob: Probability ``p`` of a false-positive fragment beside the object; a second
            one is drawn independently with probability ``p²``.
        fragment_size: Its radius, a fraction of ``L`` (each fragment draws 0.5–1 of it).
        cut_prob: Probability that a part of the object is missed (cut off along a line).
        cut_max: Largest missed fraction of the mask.
        flying: Fraction of the pixels at a depth discontinuity that become flying pixels
            (a depth between the two sides).
        flying_edge_m: Depth jump within a 3 × 3 neighbourhood that makes a discontinuity.
        holes: Fraction of pixels lost in blob-shaped holes.
        hole_scale_px: Correlation length of the holes (pixels).
        disparity_step: Disparity quantisation step (pixels of disparity).
        focal_baseline: Focal length × baseline (pixel·metre) turning depth into disparity.
    """

    def __init__(self, strength: float = 1.0, prob: float = 1.0, dilation: float = 0.04, dilation_std: float = 0.04,
                 shift: float = 0.03, jag: float = 0.03, jag_scale: float = 0.15, closing: float = 0.05,
                 fragment_prob: float = 0.3, fragment_size: float = 0.25, cut_prob: float = 0.15,
                 cut_max: float = 0.3, flying: float = 0.5, flying_edge_m: float = 0.03,
                 holes: float = 0.03, hole_scale_px: float = 3.0, disparity_step: float = 0.125,
                 focal_baseline: float = 43.5) -> None:
        if strength < 0:
            raise ValueError(f"strength={strength}; expected ≥ 0")
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f"prob={prob}; expected a probability in [0, 1]")
        self.strength, self.prob = float(strength), float(prob)
        self.dilation, self.dilation_std, self.shift = float(dilation), float(dilation_std), float(shift)
        self.jag, self.jag_scale, self.closing = float(jag), float(jag_scale), float(closing)
        self.fragment_prob, self.fragment_size = float(fragment_prob), float(fragment_size)
        self.cut_prob, self.cut_max = float(cut_prob), float(cut_max)
        self.flying, self.flying_edge_m = float(flying), float(flying_edge_m)
        self.holes, self.hole_scale_px = float(holes), float(hole_scale_px)
        self.disparity_step, self.focal_baseline = float(disparity_step), float(focal_baseline)

    def corrupt(self, window: Any, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(depth_mm, mask)`` of the window as the detector and the sensor would give them."""
        mask = window.mask
        if self.strength == 0 or not mask.any() or (self.prob < 1 and rng.uniform() >= self.prob):
            return window.depth, mask
        size, sdf = math.sqrt(float(mask.sum())), signed_distance(mask)
        mask = self.boundary(sdf, size, rng)
        mask = self.close(mask, size)
        mask = self.fragments(mask, sdf, size, rng)
        mask = self.cut(mask, rng)
        depth = self.flying_pixels(window.depth, rng)
        depth = self.drop_holes(depth, rng)
        return self.quantise(depth), mask

    # -- detector --------------------------------------------------------------------------------
    def boundary(self, sdf: np.ndarray, size: float, rng: np.random.Generator) -> np.ndarray:
        """The mask of signed distance ``sdf`` offset (dilated or eroded), shifted and with a
        wavy boundary."""
        s = self.strength
        dy, dx = rng.normal(0.0, s * self.shift * size, 2)
        if dy or dx:
            sdf = ndimage.shift(sdf, (dy, dx), order=1, mode="nearest")
        level = s * size * rng.normal(self.dilation, self.dilation_std)
        if self.jag > 0:
            level = level + s * self.jag * size * smooth_field(sdf.shape, self.jag_scale * size, rng)
        return sdf < level

    def close(self, mask: np.ndarray, size: float) -> np.ndarray:
        """Holes and gaps narrower than the closing's radius filled."""
        radius = int(round(self.strength * self.closing * size))
        if radius < 1:
            return mask
        padded = np.pad(mask, radius + 1)
        closed = ndimage.binary_closing(padded, _disk(radius))
        return closed[radius + 1: -radius - 1, radius + 1: -radius - 1] | mask

    def fragments(self, mask: np.ndarray, sdf: np.ndarray, size: float, rng: np.random.Generator) -> np.ndarray:
        """Up to two false-positive blobs added, centred at most ``L / 2`` outside the exact
        mask (of signed distance ``sdf``)."""
        p = _probability(self.strength * self.fragment_prob)
        count = int(rng.uniform() < p) + int(rng.uniform() < p * p)
        if count == 0:
            return mask
        near = np.argwhere((sdf > 0) & (sdf <= 0.5 * size))
        if len(near) == 0:
            return mask
        v, u = np.indices(mask.shape)
        out = mask.copy()
        for _ in range(count):
            cv, cu = near[rng.integers(len(near))]
            a, b = self.fragment_size * size * rng.uniform(0.5, 1.0, 2)
            theta = rng.uniform(0, math.pi)
            dv, du = v - cv, u - cu
            x, y = du * math.cos(theta) + dv * math.sin(theta), -du * math.sin(theta) + dv * math.cos(theta)
            out |= (x / max(a, 1.0)) ** 2 + (y / max(b, 1.0)) ** 2 <= 1.0
        return out

    def cut(self, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """With probability ``cut_prob``, the part of the mask beyond a random line removed."""
        if rng.uniform() >= _probability(self.strength * self.cut_prob) or not mask.any():
            return mask
        fraction = rng.uniform(0.0, min(self.cut_max, 0.9))
        theta = rng.uniform(0, 2 * math.pi)
        v, u = np.nonzero(mask)
        proj = u * math.cos(theta) + v * math.sin(theta)
        keep = proj <= np.quantile(proj, 1.0 - fraction)
        out = np.zeros_like(mask)
        out[v[keep], u[keep]] = True
        return out

    # -- sensor ----------------------------------------------------------------------------------
    def flying_pixels(self, depth_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Pixels at depth discontinuities moved to a depth between the two sides."""
        p = _probability(self.strength * self.flying)
        if p == 0:
            return depth_mm
        z = depth_mm.astype(np.float64)
        valid = z > 0
        hi = ndimage.maximum_filter(z, 3)
        lo = ndimage.minimum_filter(np.where(valid, z, np.inf), 3)
        edge = valid & np.isfinite(lo) & (hi - lo > 1000.0 * self.flying_edge_m)
        fly = edge & (rng.uniform(size=z.shape) < p)
        out = z.copy()
        out[fly] = np.round(lo[fly] + rng.uniform(size=int(fly.sum())) * (hi[fly] - lo[fly]))
        return out.astype(np.uint16)

    def drop_holes(self, depth_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A fraction ``holes`` of the pixels, in blobs, set to no measurement."""
        fraction = _probability(self.strength * self.holes)
        if fraction == 0:
            return depth_mm
        field = smooth_field(depth_mm.shape, self.hole_scale_px, rng)
        return np.where(field > np.quantile(field, 1.0 - fraction), 0, depth_mm).astype(np.uint16)

    def quantise(self, depth_mm: np.ndarray) -> np.ndarray:
        """Depth rounded to the sensor's disparity steps (steps grow with depth²)."""
        step = self.strength * self.disparity_step
        if step <= 0:
            return depth_mm
        z = depth_mm.astype(np.float64) / 1000.0
        valid = z > 0
        disparity = self.focal_baseline / np.where(valid, z, 1.0)
        levels = np.maximum(np.round(disparity / step), 1.0) * step
        return np.where(valid, np.round(1000.0 * self.focal_baseline / levels), 0).astype(np.uint16)


@register("mask_noise", "lowres_mask")
class LowResMaskNoise:
    """A held-out model: a Mask R-CNN-style pasted mask and pixel-shifted depth.

    The exact mask's box gets each side moved by ``N(0, box_jitter × side)``; the mask is
    resampled on a ``resolution²`` grid over that box (RoIAlign with 2 × 2 samples per cell),
    pasted back by bilinear interpolation and thresholded at 0.5. Depth is read at pixels
    moved by ``N(0, depth_shift_px)`` (nearest pixel), and a fraction ``dropout`` is lost.

    Args:
        strength: Scales ``box_jitter``, ``depth_shift_px`` and ``dropout`` (0: exact).
        box_jitter: Box side noise, a fraction of the side.
        resolution: Mask head resolution (Mask R-CNN: 28).
        depth_shift_px: Pixel shift of the depth read-out.
        dropout: Fraction of depth pixels lost at random.
    """

    def __init__(self, strength: float = 1.0, box_jitter: float = 0.1, resolution: int = 28,
                 depth_shift_px: float = 0.8, dropout: float = 0.02) -> None:
        if strength < 0:
            raise ValueError(f"strength={strength}; expected ≥ 0")
        self.strength, self.box_jitter, self.resolution = float(strength), float(box_jitter), int(resolution)
        self.depth_shift_px, self.dropout = float(depth_shift_px), float(dropout)

    def corrupt(self, window: Any, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(depth_mm, mask)`` of the window as a Mask R-CNN head and a noisy read-out give them."""
        mask = window.mask
        if self.strength == 0 or not mask.any():
            return window.depth, mask
        return self._depth(window.depth, rng), self._paste(mask, rng)

    def _paste(self, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        v, u = np.nonzero(mask)
        box = np.array([v.min(), v.max() + 1, u.min(), u.max() + 1], np.float64)
        sides = np.array([box[1] - box[0], box[1] - box[0], box[3] - box[2], box[3] - box[2]])
        box = box + rng.normal(0.0, self.strength * self.box_jitter, 4) * sides
        if box[1] - box[0] < 2 or box[3] - box[2] < 2:
            return mask
        n = self.resolution
        # RoIAlign: 2 x 2 bilinear samples per cell, averaged
        gv = box[0] + (np.arange(2 * n) + 0.5) * (box[1] - box[0]) / (2 * n) - 0.5
        gu = box[2] + (np.arange(2 * n) + 0.5) * (box[3] - box[2]) / (2 * n) - 0.5
        samples = ndimage.map_coordinates(mask.astype(np.float64), np.meshgrid(gv, gu, indexing="ij"), order=1)
        soft = samples.reshape(n, 2, n, 2).mean((1, 3))
        pv, pu = np.indices(mask.shape, dtype=np.float64)
        cv = (pv + 0.5 - box[0]) / (box[1] - box[0]) * n - 0.5
        cu = (pu + 0.5 - box[2]) / (box[3] - box[2]) * n - 0.5
        inside = (cv >= -0.5) & (cv <= n - 0.5) & (cu >= -0.5) & (cu <= n - 0.5)
        pasted = ndimage.map_coordinates(soft, [cv, cu], order=1, mode="nearest")
        return inside & (pasted >= 0.5)

    def _depth(self, depth_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h, w = depth_mm.shape
        sigma = self.strength * self.depth_shift_px
        v, u = np.indices((h, w))
        sv = np.clip(np.round(v + rng.normal(0, sigma, (h, w))), 0, h - 1).astype(np.int64)
        su = np.clip(np.round(u + rng.normal(0, sigma, (h, w))), 0, w - 1).astype(np.int64)
        out = depth_mm[sv, su]
        drop = rng.uniform(size=(h, w)) < _probability(self.strength * self.dropout)
        return np.where(drop, 0, out).astype(np.uint16)


def build_mask_noise(spec: Any) -> Any:
    """A mask-noise model from a spec: a name, a mapping with ``name``, None (``none``) or a model."""
    from rfmpose import registry

    if spec is None:
        spec = "none"
    if hasattr(spec, "corrupt"):
        return spec
    return registry.build("mask_noise", spec)
