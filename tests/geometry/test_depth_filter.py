"""The ingest depth filter: one test per effect, bad input, and the filter in the frame's key."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from scenecomplete.errors import InputError
from scenecomplete.geometry.depth_filter import DepthFilterParams, filter_depth
from scenecomplete.model import CameraIntrinsics, RGBDFrame
from scenecomplete.pipeline.config import load_pipeline_config
from scenecomplete.pipeline.ingest import ingest_frame
from scenecomplete.pipeline.steps import load_frame, step_digest
from scenecomplete.pipeline.table import frame_inputs, segmentation_inputs
from scenecomplete.storage import ArtifactStore

FX = 600.0
HEIGHT, WIDTH = 120, 200


def sensor_noise(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """D435-like axial noise (0.5 mm + 1.5 mm/m^2 z^2, Ahn et al. 2019) and 1 mm depth units."""
    sigma = 0.0005 + 0.0015 * depth**2
    noisy = depth + rng.normal(size=depth.shape) * sigma
    return np.where(depth > 0, np.round(noisy * 1000.0) / 1000.0, 0.0).astype(np.float32)


def box_before_wall(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisy depth of a box at 0.7 m before a wall at 1.0 m, and the box's (H, W) mask."""
    box = np.zeros((HEIGHT, WIDTH), dtype=bool)
    box[30:90, 50:130] = True
    depth = np.where(box, 0.7, 1.0)
    return sensor_noise(depth, rng), box


def slanted_plane(distance: float, tilt_deg: float) -> np.ndarray:
    """Exact depth of a plane ``distance`` away on the optical axis, turned ``tilt_deg`` about x."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    tilt = np.radians(tilt_deg)
    normal = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    rays = np.stack([(u - WIDTH / 2) / FX, (v - HEIGHT / 2) / FX, np.ones_like(u)], axis=-1)
    # Points t * ray with normal . (t * ray - distance * e_z) = 0; depth is t (ray z is 1).
    return distance * normal[2] / (rays @ normal)


# ------------------------------------------------------------------------------ flying pixels


@pytest.mark.parametrize("band_px", [1, 2, 3])
def test_mixed_pixels_at_a_step_edge_are_removed_and_both_surfaces_kept(band_px):
    rng = np.random.default_rng(band_px)
    depth, box = box_before_wall(rng)
    # The band right of the box reads depths between the box and the wall, as a sensor's
    # matching window straddling the edge does.
    band = np.zeros_like(box)
    band[30:90, 130 : 130 + band_px] = True
    for offset in range(band_px):
        depth[30:90, 130 + offset] = 0.7 + 0.3 * (offset + 1) / (band_px + 1)

    filtered, removed = filter_depth(depth, FX)

    assert removed[band].mean() > 0.95
    lost_surface = int((removed & ~band).sum())
    assert lost_surface <= 2, f"{lost_surface} true surface pixels were removed"
    np.testing.assert_array_equal(filtered[~removed], depth[~removed])
    assert (filtered[removed] == 0).all()


def test_flying_pixel_test_can_be_switched_off():
    depth, _ = box_before_wall(np.random.default_rng(0))
    depth[30:90, 130] = 0.85
    _, removed = filter_depth(depth, FX, DepthFilterParams(remove_flying_pixels=False, speckle_max_pixels=0))
    assert not removed.any()


# ------------------------------------------------------------------------------ speckle


def test_isolated_speckle_is_removed_and_a_small_object_kept():
    rng = np.random.default_rng(1)
    depth = sensor_noise(np.full((HEIGHT, WIDTH), 1.0), rng)
    speckle = np.zeros(depth.shape, dtype=bool)
    for row, col, size, z in [(10, 10, 1, 0.62), (20, 160, 2, 0.81), (100, 30, 3, 1.35), (60, 100, 6, 0.55)]:
        speckle[row : row + size, col : col + size] = True
        depth[row : row + size, col : col + size] = z
    # A blob alone in a hole: valid depth, but nothing around it to agree with.
    depth[80:110, 140:190] = 0.0
    speckle[94:97, 164:167] = True
    depth[94:97, 164:167] = 1.0
    # A real object of 20 x 20 pixels is well above the speckle size.
    depth[30:50, 40:60] = 0.6

    filtered, removed = filter_depth(depth, FX)

    assert removed[speckle].all()
    assert int((removed & ~speckle).sum()) <= 2
    assert (filtered[30:50, 40:60] == depth[30:50, 40:60]).all()


# ------------------------------------------------------------------------------ noise-following threshold


@pytest.mark.parametrize("distance", [0.5, 1.5])
@pytest.mark.parametrize("tilt_deg", [0.0, 60.0])
def test_clean_noisy_plane_is_kept_at_near_and_far_range(distance, tilt_deg):
    depth = sensor_noise(slanted_plane(distance, tilt_deg), np.random.default_rng(int(distance * 10 + tilt_deg)))
    assert depth.min() > 0.2

    _, removed = filter_depth(depth, FX)

    # A fixed threshold tuned for 0.5 m would fragment the plane at 1.5 m, where the noise is 4x.
    assert removed.mean() < 0.001, f"removed {removed.mean():.2%} of a clean plane at {distance} m"


# ------------------------------------------------------------------------------ holes


def test_holes_stay_holes_and_nothing_else_changes():
    rng = np.random.default_rng(3)
    depth, _ = box_before_wall(rng)
    holes = rng.random(depth.shape) < 0.05
    holes[0:10, :] = True
    depth[holes] = 0.0
    depth[5, 5] = np.nan  # non-finite is no depth too
    depth[6, 6] = np.inf

    filtered, removed = filter_depth(depth, FX)

    assert filtered.dtype == np.float32 and filtered.shape == depth.shape and removed.shape == depth.shape
    assert (filtered[holes] == 0).all() and filtered[5, 5] == 0 and filtered[6, 6] == 0
    assert not removed[holes].any()
    kept = ~removed & np.isfinite(depth)
    np.testing.assert_array_equal(filtered[kept], depth[kept])
    assert ((filtered > 0) <= (np.nan_to_num(depth, posinf=0.0) > 0)).all()  # no depth invented


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "depth, fx, match",
    [
        (np.ones((4, 5, 1), np.float32), FX, r"depth: must be an \(H, W\) image"),
        (np.ones((4, 5), np.uint16), FX, "depth: must be float metres"),
        (-np.ones((4, 5), np.float32), FX, "depth: has negative values"),
        (np.ones((4, 5), np.float32), -600.0, "fx: focal length must be finite and > 0"),
        (np.ones((4, 5), np.float32), 0.0, "fx: focal length must be finite and > 0"),
        (np.ones((4, 5), np.float32), float("nan"), "fx: focal length must be finite and > 0"),
        (np.ones((4, 5), np.float32), "wide", "fx: expected a focal length"),
    ],
)
def test_bad_input_is_a_clear_error(depth, fx, match):
    with pytest.raises(InputError, match=match):
        filter_depth(depth, fx)


def test_params_are_checked():
    with pytest.raises(ValueError):
        DepthFilterParams(max_surface_angle_deg=90.0)
    with pytest.raises(ValueError):
        DepthFilterParams(noise_k=0.0)


# ------------------------------------------------------------------------------ ingest: the filter in the key


def _frame() -> RGBDFrame:
    depth, _ = box_before_wall(np.random.default_rng(4))
    depth[30:90, 130] = 0.85
    camera = CameraIntrinsics(fx=FX, fy=FX, cx=WIDTH / 2, cy=HEIGHT / 2, width=WIDTH, height=HEIGHT)
    return RGBDFrame("frame0", np.zeros((HEIGHT, WIDTH, 3), np.uint8), depth, camera)


def _ingest(overrides: dict[str, object]):
    config = load_pipeline_config(overrides=overrides)
    store = ArtifactStore(f"memory://ingest-{uuid.uuid4().hex}")
    ref = ingest_frame(store, _frame(), config.ingest)
    return ref, step_digest(config.stage("enumerate"), ref), store


def test_ingest_key_follows_the_filter_parameters():
    default, default_digest, store = _ingest({})
    again, again_digest, _ = _ingest({})
    tuned, tuned_digest, _ = _ingest({"ingest.depth_filter.noise_k": 4.0})
    off, off_digest, _ = _ingest({"ingest.filter_depth": False})

    assert again == default and again_digest == default_digest  # nothing changed: same keys
    assert tuned.depth.key != default.depth.key and tuned_digest != default_digest
    assert tuned.raw_depth == default.raw_depth  # the input itself is the same
    assert len({default_digest, tuned_digest, off_digest}) == 3
    assert off.ingest is None and off.raw_depth is None and off.depth == default.raw_depth
    assert default.ingest.params["noise_k"] == 3.0 and tuned.ingest.params["noise_k"] == 4.0
    # The stages read the filtered depth; the raw depth stays beside it.
    assert (store.get_array(default.depth)[30:90, 130] == 0).all()
    assert (store.get_array(default.raw_depth)[30:90, 130] == np.float32(0.85)).all()


def test_segmentation_reads_the_depth_as_read_and_the_other_stages_the_filtered_depth():
    ref, _, store = _ingest({})
    filtered, as_read = load_frame(store, ref), load_frame(store, ref, as_read=True)
    # The mixed pixels the filter removed are the jump a segmenter separates objects by.
    assert (filtered.depth[30:90, 130] == 0).all()
    assert (as_read.depth[30:90, 130] == np.float32(0.85)).all()
    # Their keys say which depth they read: enumerate and segment name the raw depth too.
    assert f"segmentation-depth:{ref.raw_depth.sha256}" in segmentation_inputs(ref)
    assert not any(item.startswith("segmentation-depth:") for item in frame_inputs(ref))
    # Without a filter there is one depth, and both spellings read it.
    off, _, off_store = _ingest({"ingest.filter_depth": False})
    assert np.array_equal(load_frame(off_store, off).depth, load_frame(off_store, off, as_read=True).depth)
    assert segmentation_inputs(off) == frame_inputs(off)
