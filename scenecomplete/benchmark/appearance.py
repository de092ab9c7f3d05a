"""Printed object surfaces: a procedural, seeded albedo evaluated at each surface point.

Real objects are printed: labels wrapped around cans and bottles, graphics on the faces of
cardboard boxes, text, caps of another colour. A segmenter that relies on each object having
one flat colour looks perfect on flat-coloured renders and fails on real frames, so the printed
appearance gives every object several colours with sharp boundaries inside its silhouette.

A :class:`PrintedTexture` is a function of the object-frame position of a surface point (no UV
map: the YCB meshes' own coordinates are enough), so it is exact, deterministic and cheap, and
it moves with the object. Coordinates: the object's *main axis* is the longest side of its
bounding box in the object frame (upright YCB containers: ``z``); ``t`` is the position along
it and ``s`` the position around it, either as arc length (a *wrapped* label) or as the
coordinate along one of the two other axes (a *face* label, projected through the object,
which prints the two opposite faces of a box).

Ground truth never depends on the appearance: textures only change the colour of pixels
already assigned to an object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _hash01(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Uniform ``[0, 1)`` per pair of integer cell indices, decorrelated by ``seed`` (splitmix64)."""
    with np.errstate(over="ignore"):
        x = a.astype(np.int64).astype(np.uint64) * _GOLDEN
        x ^= b.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        x ^= np.uint64(seed & 0xFFFFFFFFFFFFFFFF)
        x ^= x >> np.uint64(30)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return (x >> np.uint64(11)).astype(np.float64) / float(2**53)


@dataclass(frozen=True)
class Text:
    """Lines of greeked text: characters as solid blocks, words separated by spaces.

    Lengths in metres in the label's ``(s, t)`` coordinates.
    """

    char_height_m: float
    char_width_m: float
    line_pitch_m: float
    """Distance between the tops of consecutive lines."""
    rgb: tuple[float, float, float]
    seed: int
    """Picks the word breaks and line lengths."""
    inset: float
    """Fraction of the label's half size left blank around the text."""


@dataclass(frozen=True)
class Stripes:
    """Parallel stripes across a label."""

    period_m: float
    duty: float
    """Fraction of each period in the stripe colour."""
    along_t: bool
    """Stripes change along the main axis (horizontal bands on an upright can) or around it."""
    rgb: tuple[float, float, float]


@dataclass(frozen=True)
class Label:
    """A rectangle of colour in ``(s, t)`` coordinates, with optional stripes and text.

    Attributes:
        wrapped: ``s`` is arc length around the main axis (else the coordinate along
            ``face_axis``, the label printed through the object).
        face_axis: for a face label, the object-frame axis ``s`` runs along (0, 1 or 2).
        centre_m: ``(s, t)`` of the label's centre; ``t`` from the bounding box's low end.
        half_size_m: ``(s, t)`` half extents; a wrapped label at least half the circumference
            wide goes all the way round.
        rgb: its colour, 0-255.
    """

    wrapped: bool
    face_axis: int
    centre_m: tuple[float, float]
    half_size_m: tuple[float, float]
    rgb: tuple[float, float, float]
    stripes: Stripes | None = None
    text: Text | None = None


@dataclass(frozen=True, eq=False)
class PrintedTexture:
    """A printed object's albedo as a function of world-frame surface points.

    Attributes:
        world_to_object: ``(4, 4)`` the object's inverse pose, so the print moves with it.
        low, high: ``(3,)`` the object-frame bounding box, metres.
        main_axis: the bounding box's longest axis (0, 1, 2).
        base_rgb: the colour of everything not printed over, 0-255.
        cap: ``(fraction, rgb)``: the top ``fraction`` of the main axis in another colour (a
            lid, a cap, a handle), or None.
        labels: painted in order, later over earlier.
    """

    world_to_object: np.ndarray
    low: np.ndarray
    high: np.ndarray
    main_axis: int
    base_rgb: tuple[float, float, float]
    cap: tuple[float, tuple[float, float, float]] | None
    labels: tuple[Label, ...]

    @property
    def radius_m(self) -> float:
        """Mean half extent across the main axis: the radius wrapped labels are measured on."""
        extent = self.high - self.low
        others = [a for a in range(3) if a != self.main_axis]
        return max(0.5 * float(np.mean(extent[others])), 1e-3)

    def albedo(self, points_world: np.ndarray) -> np.ndarray:
        """``(K, 3)`` float64 albedo colour, 0-255, at ``(K, 3)`` world-frame surface points (metres)."""
        points = np.asarray(points_world, dtype=np.float64) @ self.world_to_object[:3, :3].T + self.world_to_object[:3, 3]
        centre = 0.5 * (self.low + self.high)
        t = points[:, self.main_axis] - self.low[self.main_axis]
        length = float(self.high[self.main_axis] - self.low[self.main_axis])
        b, c = [a for a in range(3) if a != self.main_axis]
        radius = self.radius_m
        arc = np.arctan2(points[:, c] - centre[c], points[:, b] - centre[b]) * radius
        circumference = 2.0 * np.pi * radius

        rgb = np.empty((len(points), 3), dtype=np.float64)
        rgb[:] = self.base_rgb
        if self.cap is not None:
            fraction, cap_rgb = self.cap
            rgb[t > (1.0 - fraction) * length] = cap_rgb
        for label in self.labels:
            s0, t0 = label.centre_m
            hs, ht = label.half_size_m
            if label.wrapped:
                ds = np.mod(arc - s0 + 0.5 * circumference, circumference) - 0.5 * circumference
            else:
                ds = points[:, label.face_axis] - centre[label.face_axis] - s0
            dt = t - t0
            inside = (np.abs(ds) <= hs) & (np.abs(dt) <= ht)
            if not inside.any():
                continue
            ds, dt = ds[inside], dt[inside]
            colour = np.broadcast_to(np.asarray(label.rgb, dtype=np.float64), (len(ds), 3)).copy()
            if label.stripes is not None:
                along = dt if label.stripes.along_t else ds
                on = np.mod(along / label.stripes.period_m, 1.0) < label.stripes.duty
                colour[on] = label.stripes.rgb
            if label.text is not None:
                colour[_text_mask(label.text, ds, dt, hs, ht)] = label.text.rgb
            rgb[inside] = colour
        return rgb


def _text_mask(text: Text, ds: np.ndarray, dt: np.ndarray, hs: float, ht: float) -> np.ndarray:
    """Which of a label's points (offsets ``ds``, ``dt`` from its centre, metres) are ink."""
    left, top = -hs * (1.0 - text.inset), ht * (1.0 - text.inset)
    width, height = 2.0 * hs * (1.0 - text.inset), 2.0 * ht * (1.0 - text.inset)
    x, y = ds - left, top - dt  # reading order: left to right, top (high t) down
    in_block = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    row = np.floor(y / text.line_pitch_m).astype(np.int64)
    column = np.floor(x / text.char_width_m).astype(np.int64)
    in_line = np.mod(y, text.line_pitch_m) < text.char_height_m
    # A gap between characters, a space before ~1 in 5 of them, and ragged line ends.
    in_char = np.mod(x, text.char_width_m) < 0.78 * text.char_width_m
    not_space = _hash01(row, column, text.seed) >= 0.2
    line_length = 0.45 + 0.55 * _hash01(row, np.full_like(row, -1), text.seed)
    return in_block & in_line & in_char & not_space & (x < line_length * width)


_PRINT_COLOURS: tuple[tuple[int, int, int], ...] = (
    (200, 30, 35), (40, 160, 60), (35, 75, 200), (235, 205, 40), (240, 130, 25), (125, 50, 160),
    (40, 190, 200), (210, 50, 150), (120, 75, 40), (245, 150, 170), (240, 240, 235), (25, 25, 30),
    (180, 180, 185), (150, 20, 30), (20, 60, 110), (250, 230, 150),
)
"""Inks and paper colours of labels: the base palette plus darker and paler shades."""


def _luminance(rgb) -> float:
    r, g, b = rgb
    return 0.299 * r + 0.587 * g + 0.114 * b


def _pick_colour(rng: np.random.Generator, avoid: tuple[float, float, float]) -> tuple[float, float, float]:
    """A print colour unlike ``avoid``, jittered so colours do not repeat the palette exactly."""
    candidates = [c for c in _PRINT_COLOURS if np.abs(np.subtract(c, avoid)).sum() > 90]
    base = candidates[int(rng.integers(len(candidates)))]
    jitter = rng.uniform(-15.0, 15.0, size=3)
    r, g, b = (float(v) for v in np.clip(np.asarray(base, dtype=np.float64) + jitter, 0.0, 255.0))
    return r, g, b


def _contrast(rgb) -> tuple[float, float, float]:
    """Ink that reads on ``rgb``: near-black on light colours, near-white on dark ones."""
    return (20.0, 20.0, 25.0) if _luminance(rgb) > 120 else (245.0, 245.0, 240.0)


def printed_texture(
    bounds_object: np.ndarray,
    object_to_world: np.ndarray,
    base_rgb: tuple[int, int, int],
    rng: np.random.Generator,
) -> PrintedTexture:
    """Draw one object's print: 1-4 labels (wrapped or on faces), some striped, some with
    text, and a cap colour on some objects.

    Args:
        bounds_object: ``(2, 3)`` the mesh's bounding box in its object frame, metres.
        object_to_world: ``(4, 4)`` its pose.
        base_rgb: the object's named base colour, 0-255; it stays visible around the labels.
        rng: the only source of randomness.
    """
    low, high = np.asarray(bounds_object[0], dtype=np.float64), np.asarray(bounds_object[1], dtype=np.float64)
    extent = np.maximum(high - low, 1e-3)
    main = int(np.argmax(extent))
    others = [a for a in range(3) if a != main]
    base = (float(base_rgb[0]), float(base_rgb[1]), float(base_rgb[2]))
    radius = max(0.5 * float(np.mean(extent[others])), 1e-3)
    circumference = 2.0 * np.pi * radius
    length = float(extent[main])

    cap = None
    if rng.uniform() < 0.4:
        cap = (float(rng.uniform(0.08, 0.2)), _pick_colour(rng, base))
    labels = []
    previous = base
    for _ in range(int(rng.integers(1, 5))):
        wrapped = bool(rng.uniform() < 0.5)
        half_t = 0.5 * length * float(rng.uniform(0.15, 0.6))
        centre_t = float(rng.uniform(half_t, max(half_t, length - half_t)))
        face_axis = others[int(rng.integers(2))]
        if wrapped:
            # A third of wrapped labels go all the way round, like a can's.
            span = circumference if rng.uniform() < 0.35 else circumference * float(rng.uniform(0.25, 0.7))
            half_s, centre_s = 0.5 * span, float(rng.uniform(-np.pi, np.pi) * radius)
        else:
            # Kept inside the face, so the sides parallel to the projection stay unprinted.
            half_extent = 0.5 * float(extent[face_axis])
            half_s = half_extent * float(rng.uniform(0.3, 0.8))
            centre_s = float(rng.uniform(-1.0, 1.0)) * (half_extent * 0.9 - half_s)
        colour = _pick_colour(rng, previous)
        stripes = None
        if rng.uniform() < 0.3:
            stripes = Stripes(
                period_m=float(rng.uniform(0.006, 0.02)),
                duty=float(rng.uniform(0.3, 0.6)),
                along_t=bool(rng.uniform() < 0.6),
                rgb=_pick_colour(rng, colour),
            )
        text = None
        if rng.uniform() < 0.6:
            # From small print to headline letters (log-uniform 3-12 mm).
            char_height = float(np.exp(rng.uniform(np.log(0.003), np.log(0.012))))
            text = Text(
                char_height_m=char_height,
                char_width_m=char_height * float(rng.uniform(0.55, 0.8)),
                line_pitch_m=char_height * float(rng.uniform(1.4, 2.0)),
                rgb=_contrast(colour),
                seed=int(rng.integers(2**62)),
                inset=float(rng.uniform(0.1, 0.25)),
            )
        labels.append(Label(wrapped, face_axis, (centre_s, centre_t), (half_s, half_t), colour, stripes, text))
        previous = colour
    world_to_object = np.linalg.inv(np.asarray(object_to_world, dtype=np.float64))
    return PrintedTexture(world_to_object, low, high, main, base, cap, tuple(labels))


__all__ = ["Label", "PrintedTexture", "Stripes", "Text", "printed_texture"]
