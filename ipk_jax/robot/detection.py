"""Target detection in a tip-camera frame (docs/method.md §3, §7): the OpenCV counterpart of `project`.

Pipeline on a BGR frame: HSV colour threshold (red wraps around hue 0, so it takes two hue
ranges) -> morphological opening (specks) and closing (the specular highlight) -> external
contours -> each blob is tested for size (`min_area`), roundness (`circularity` = 4πA/P²) and
how well it fills its enclosing circle (`fill`, rejects squares, whose circularity is 0.79) ->
the largest valid blob is the target.

Units are the simulator's: `w, l = pixel_scale * (centroid - image centre)`, with `l` growing
downwards (image rows), and `h = 100 * (distance - reference distance)`. Pixel coordinates are
OpenCV's (the centre of pixel (i, j) is at (i, j)), so the image centre of a W x H frame is
((W - 1) / 2, (H - 1) / 2), which is where MuJoCo's pinhole projection puts the optical axis.

Distance from apparent size: a sphere of angular radius α seen at angle θ off the optical axis
images to an ellipse of area-equivalent radius r ≈ f·α / cos^1.5(θ) (tangential magnification
f/(d cosθ), radial f/(d cos²θ)). With α ≈ R/d and one calibration (radius r0 px of the target
straight ahead at a known distance d0) this gives d = r0·d0 / (r·cos^1.5 θ); f (`focal_px`) is
only needed for θ. Residual model error is O(α²), well below pixel quantisation here.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from ipk_jax.envs.camera import CameraConfig

_CAMERA = CameraConfig()


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Colour, shape and size calibration of the target detector."""

    hue_ranges: tuple[int, ...] = (0, 10, 170, 180)
    """Pairs (low, high) of OpenCV hues (0..180) that count as the target colour; red needs two
    ranges because it wraps around hue 0."""
    saturation: tuple[int, int] = (120, 255)
    """Accepted saturation range (0..255)."""
    value: tuple[int, int] = (40, 255)
    """Accepted value (brightness) range (0..255); the shaded side of the sphere is dark."""
    kernel: int = 5
    """Size in px of the elliptic structuring element of the opening/closing; < 2 disables it."""
    min_area: float = 30.0
    """Smallest blob area in px² that can be the target."""
    circularity: float = 0.75
    """Smallest 4πA/P² of a valid blob (1 for a disc; a 2:1 rectangle has 0.70)."""
    fill: float = 0.7
    """Smallest ratio of blob area to its minimum enclosing circle's area (a disc ~1, a square 0.64)."""
    edge_level: float = 80.0
    """The target's apparent size is its soft area: each pixel within 2 px of the blob counts by how
    much its strongest colour channel (the target's) exceeds the other two, as a share of this
    (0..255), at most 1. An edge pixel that blends target and background then counts by its share
    of target whatever the background, where a thresholded mask keeps or drops it by the
    background's colour: h was biased by +1.0 along the simulator's routes that way, and is within
    0.2 on average this way (docs/robot.md, "The detected height")."""
    calib_radius_px: float = 19.97
    """Apparent (area-equivalent) radius in px of the target straight ahead at `calib_distance`
    (default: measured on the simulator's rendered frames; `calibrate_size` measures it)."""
    calib_distance: float = 2.6
    """The known camera-target distance of the size calibration (model units)."""
    reference_distance: float | None = None
    """Distance of h = 0; None uses `calib_distance`. The host loop passes each episode's own
    reference (the distance at its start), as the simulator does."""
    focal_px: float = _CAMERA.focal_px
    """Focal length in px (for the off-axis angle of the size model); default: the tip camera's."""
    pixel_scale: float = _CAMERA.pixel_scale
    """Observation units per pixel."""

    def __post_init__(self):
        if len(self.hue_ranges) == 0 or len(self.hue_ranges) % 2:
            raise ValueError(f"detector.hue_ranges must hold (low, high) pairs, got {self.hue_ranges}")
        for lo, hi in zip(self.hue_ranges[::2], self.hue_ranges[1::2]):
            if not 0 <= lo <= hi <= 180:
                raise ValueError(f"detector.hue_ranges: need 0 <= low <= high <= 180, got ({lo}, {hi})")
        for name in ("saturation", "value"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi <= 255:
                raise ValueError(f"detector.{name} must be 0 <= low <= high <= 255, got {(lo, hi)}")
        if not 0 < self.edge_level <= 255:
            raise ValueError(f"detector.edge_level must be in (0, 255], got {self.edge_level}")
        if self.min_area <= 0:
            raise ValueError(f"detector.min_area must be > 0, got {self.min_area}")
        for name in ("circularity", "fill"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"detector.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("calib_radius_px", "calib_distance", "focal_px", "pixel_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"detector.{name} must be > 0, got {getattr(self, name)}")

    @property
    def reference(self) -> float:
        return self.calib_distance if self.reference_distance is None else self.reference_distance


@dataclasses.dataclass(frozen=True)
class Detection:
    """The target as the detector sees it, in the simulator's units."""

    w: float
    l: float
    h: float
    distance: float
    radius_px: float
    """Radius of a disc of the blob's soft area (`soft_area`)."""
    centroid: tuple[float, float]
    """(x, y) in px, OpenCV pixel coordinates."""
    area: float
    """Blob area in px (pixel count of the filled contour)."""
    circularity: float
    touches_border: bool
    """The blob reaches the image border (it may be cut off: w, l, h are then less reliable)."""


def colour_mask(frame_bgr: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """uint8 mask (255 = target colour) after the opening and closing.

    The frame must be HxWx3 uint8 BGR (0..255): any other dtype is refused, naming it, rather than
    cast (a float image in 0..1 would become all black, a uint16 one wrap around: the target would
    silently be "lost")."""
    frame_bgr = np.asarray(frame_bgr)
    if frame_bgr.dtype != np.uint8:
        hint = " (scale 0..1 floats by 255 first)" if np.issubdtype(frame_bgr.dtype, np.floating) else ""
        raise ValueError(f"expected a uint8 BGR frame (0..255), got dtype {frame_bgr.dtype}{hint}")
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 BGR frame, got shape {frame_bgr.shape}")
    hsv = cv2.cvtColor(np.ascontiguousarray(frame_bgr), cv2.COLOR_BGR2HSV)
    (s_lo, s_hi), (v_lo, v_hi) = config.saturation, config.value
    mask = np.zeros(hsv.shape[:2], np.uint8)
    for lo, hi in zip(config.hue_ranges[::2], config.hue_ranges[1::2]):
        mask |= cv2.inRange(hsv, (int(lo), int(s_lo), int(v_lo)), (int(hi), int(s_hi), int(v_hi)))
    if config.kernel >= 2:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (config.kernel, config.kernel))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    return mask


@dataclasses.dataclass(frozen=True)
class Blob:
    """One candidate blob and the measures its validity is judged on."""

    area: float
    centroid: tuple[float, float]
    circularity: float
    fill: float
    touches_border: bool
    box: tuple[int, int, int, int] = (0, 0, 0, 0)
    """(x, y, width, height) of its bounding rectangle in the frame."""
    region: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    """Its filled contour within `box` (uint8, 255 inside)."""

    def valid(self, config: DetectorConfig) -> bool:
        return self.area >= config.min_area and self.circularity >= config.circularity and self.fill >= config.fill


def blobs(frame_bgr: np.ndarray, config: DetectorConfig) -> list[Blob]:
    """Every external blob of the target colour, largest first (valid or not)."""
    mask = colour_mask(frame_bgr, config)
    height, width = mask.shape
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for contour in contours:
        x, y, bw, bh = cv2.boundingRect(contour)
        # Area and centroid from the pixels of the filled contour (holes filled): the polygon
        # through boundary pixel centres would be half a pixel short all round.
        region = np.zeros((bh, bw), np.uint8)
        cv2.drawContours(region, [contour], -1, 255, thickness=cv2.FILLED, offset=(-x, -y))
        m = cv2.moments(region, binaryImage=True)
        if m["m00"] <= 0:
            continue
        area = float(m["m00"])
        centroid = (x + m["m10"] / m["m00"], y + m["m01"] / m["m00"])
        perimeter = cv2.arcLength(contour, True)
        poly_area = cv2.contourArea(contour)
        circularity = 4.0 * math.pi * poly_area / perimeter**2 if perimeter > 0 else 0.0
        _, enclosing = cv2.minEnclosingCircle(contour)
        fill = area / (math.pi * (enclosing + 0.5) ** 2)
        touches = x <= 0 or y <= 0 or x + bw >= width or y + bh >= height
        out.append(Blob(area, centroid, min(circularity, 1.0), min(fill, 1.0), touches, (x, y, bw, bh), region))
    out.sort(key=lambda b: b.area, reverse=True)
    return out


def soft_area(frame_bgr: np.ndarray, blob: Blob, config: DetectorConfig, grow: int = 2) -> float:
    """The blob's soft area in px² (`DetectorConfig.edge_level`): over the pixels within `grow` px of
    its filled contour, the excess of its dominant channel over the other two / edge_level, in [0, 1]."""
    x, y, bw, bh = blob.box
    height, width = frame_bgr.shape[:2]
    x0, y0, x1, y1 = max(0, x - grow), max(0, y - grow), min(width, x + bw + grow), min(height, y + bh + grow)
    inside = np.zeros((y1 - y0, x1 - x0), np.uint8)
    inside[y - y0 : y - y0 + bh, x - x0 : x - x0 + bw] = blob.region
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
    near = cv2.dilate(inside, k) > 0
    pixels = frame_bgr[y0:y1, x0:x1].astype(np.float32)
    dominant = int(np.argmax(pixels[inside > 0].mean(axis=0)))
    others = np.delete(pixels, dominant, axis=-1).max(axis=-1)
    share = np.clip((pixels[..., dominant] - others) / config.edge_level, 0.0, 1.0)
    return float(share[near].sum())


def off_axis_cos(dx_px: float, dy_px: float, focal_px: float) -> float:
    return focal_px / math.sqrt(focal_px**2 + dx_px**2 + dy_px**2)


def detect(
    frame_bgr: np.ndarray, config: DetectorConfig = DetectorConfig(), reference_distance: float | None = None
) -> Detection | None:
    """The target in a BGR frame, or None when no blob passes the tests.

    `reference_distance` (default `config.reference`) is the distance of h = 0. A frame that is
    not HxWx3 uint8 raises ValueError naming its dtype or shape (see `colour_mask`).
    """
    frame_bgr = np.asarray(frame_bgr)
    height, width = frame_bgr.shape[:2]
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    for blob in blobs(frame_bgr, config):  # largest first: the first valid one is the largest valid
        if not blob.valid(config):
            continue
        px, py = blob.centroid
        radius = math.sqrt(soft_area(frame_bgr, blob, config) / math.pi)
        cos_theta = off_axis_cos(px - cx, py - cy, config.focal_px)
        distance = config.calib_radius_px * config.calib_distance / (radius * cos_theta**1.5)
        ref = config.reference if reference_distance is None else reference_distance
        return Detection(
            w=config.pixel_scale * (px - cx),
            l=config.pixel_scale * (py - cy),
            h=100.0 * (distance - ref),
            distance=distance,
            radius_px=radius,
            centroid=(px, py),
            area=blob.area,
            circularity=blob.circularity,
            touches_border=blob.touches_border,
        )
    return None


def calibrate_size(
    frame_bgr: np.ndarray, known_distance: float, config: DetectorConfig = DetectorConfig()
) -> DetectorConfig:
    """The config with its size calibration measured on a frame of the target at `known_distance`
    (anywhere in the image: the off-axis factor is taken out)."""
    if known_distance <= 0:
        raise ValueError(f"known_distance must be > 0, got {known_distance}")
    found = detect(frame_bgr, config)
    if found is None:
        raise ValueError("size calibration: no target found in the frame")
    height, width = frame_bgr.shape[:2]
    cos_theta = off_axis_cos(
        found.centroid[0] - (width - 1) / 2.0, found.centroid[1] - (height - 1) / 2.0, config.focal_px
    )
    return dataclasses.replace(
        config, calib_radius_px=found.radius_px * cos_theta**1.5, calib_distance=float(known_distance)
    )
