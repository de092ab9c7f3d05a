"""Printed objects and varied cameras: more colours per object, same ground truth, real views."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from scenecomplete.benchmark.appearance import printed_texture
from scenecomplete.benchmark.render import FLOOR, TABLE
from scenecomplete.benchmark.run import default_set_root
from scenecomplete.benchmark.scenes import SceneConfig, generate_scene
from scenecomplete.errors import ConfigError

SEEDS = (0, 1, 2, 3)
RESOLUTION = (320, 240)
PRINTED = SceneConfig(appearance="printed")
VARIED = SceneConfig(camera="varied")
# shade()'s default light and ambient: dividing them out leaves each pixel's albedo.
LIGHT = np.array([-0.3, -0.6, -1.0]) / np.linalg.norm([-0.3, -0.6, -1.0])
AMBIENT = 0.35


@pytest.fixture(scope="module")
def pairs():
    """Each seed rendered flat and printed (3 objects, 320x240)."""
    return {
        seed: (
            generate_scene(seed, n_objects=3, resolution=RESOLUTION),
            generate_scene(seed, n_objects=3, resolution=RESOLUTION, config=PRINTED),
        )
        for seed in SEEDS
    }


@pytest.fixture(scope="module")
def varied():
    """Six seeds with varied cameras at 160x120 (the view kind does not depend on resolution)."""
    return [generate_scene(seed, n_objects=3, resolution=(160, 120), config=VARIED) for seed in range(6)]


def _albedo(scene, mask: np.ndarray) -> np.ndarray:
    """``(K, 3)`` colour of the pixels in ``mask`` with the Lambert shading divided out."""
    intensity = AMBIENT + (1.0 - AMBIENT) * np.clip(scene.normals[mask].astype(np.float64) @ LIGHT, 0.0, 1.0)
    return scene.rgb[mask].astype(np.float64) / intensity[:, None]


def _surface_colours(scene, mask: np.ndarray, radius: float = 40.0, share: float = 0.02) -> int:
    """How many distinct surface colours cover at least ``share`` of the mask: repeatedly the
    densest coarse colour bin's mean, and everything within ``radius`` levels of it, removed."""
    rest = _albedo(scene, mask)
    total, count = len(rest), 0
    for _ in range(12):
        if len(rest) < share * total:
            break
        keys, inverse, counts = np.unique(np.floor(rest / 20.0), axis=0, return_inverse=True, return_counts=True)
        centre = rest[inverse.ravel() == int(np.argmax(counts))].mean(axis=0)
        near = np.linalg.norm(rest - centre, axis=1) <= radius
        count += int(near.sum() >= share * total)
        rest = rest[~near]
    return count


def _off_base_fraction(scene, mask: np.ndarray) -> float:
    albedo = _albedo(scene, mask)
    return float(np.mean(np.linalg.norm(albedo - np.median(albedo, axis=0), axis=1) > 40.0))


def test_printed_objects_have_more_colours_than_flat_ones(pairs):
    flat_counts, printed_counts, printed_off = [], [], []
    for flat, printed in pairs.values():
        for obj in flat.objects:
            if obj.visible_mask.sum() < 150:
                continue
            flat_counts.append(_surface_colours(flat, obj.visible_mask))
            printed_counts.append(_surface_colours(printed, obj.visible_mask))
            assert _off_base_fraction(flat, obj.visible_mask) < 0.02, obj.name
            printed_off.append(_off_base_fraction(printed, obj.visible_mask))
    assert len(flat_counts) >= 8
    assert max(flat_counts) == 1, "a flat object is one colour under any shading"
    assert np.mean(printed_counts) >= 2.5 and max(printed_counts) >= 4
    # Measured: 0.06-1.0 per object, mean 0.33; every printed object shows some print.
    assert min(printed_off) > 0.03 and np.mean(printed_off) > 0.15


def test_printed_is_deterministic(pairs):
    again = generate_scene(1, n_objects=3, resolution=RESOLUTION, config=PRINTED)
    assert np.array_equal(again.rgb, pairs[1][1].rgb)
    assert np.array_equal(again.depth, pairs[1][1].depth)


def test_appearance_changes_colours_only(pairs):
    for flat, printed in pairs.values():
        assert not np.array_equal(flat.rgb, printed.rgb)
        assert np.array_equal(flat.depth, printed.depth)
        assert np.array_equal(flat.instance, printed.instance)
        assert np.array_equal(flat.camera_to_world, printed.camera_to_world)
        background = flat.instance < 0
        assert np.array_equal(flat.rgb[background], printed.rgb[background])
        for a, b in zip(flat.objects, printed.objects, strict=True):
            assert a.name == b.name and a.colour_name == b.colour_name
            assert np.array_equal(a.visible_mask, b.visible_mask)
            assert np.array_equal(a.amodal_mask, b.amodal_mask)
            assert np.array_equal(a.pose.as_matrix(), b.pose.as_matrix())
        assert printed.summary()["appearance"] == "printed"


def test_texture_moves_with_the_object():
    rng = np.random.default_rng(0)
    bounds = np.array([[-0.03, -0.03, 0.0], [0.03, 0.03, 0.12]])
    points = rng.uniform(bounds[0], bounds[1], size=(2000, 3))
    moved = np.eye(4)
    moved[:3, 3] = (0.4, -0.2, 0.0)
    still = printed_texture(bounds, np.eye(4), (200, 30, 35), np.random.default_rng(7))
    shifted = printed_texture(bounds, moved, (200, 30, 35), np.random.default_rng(7))
    assert np.array_equal(still.albedo(points), shifted.albedo(points + moved[:3, 3]))
    assert still.albedo(points).shape == (2000, 3)


def test_defaults_reproduce_the_flat_images_exactly():
    # Pinned with the generator before printed/varied existed (git 4c4edf8). A change here means
    # today's figures are no longer reproducible from `scenecomplete benchmark`.
    scene = generate_scene(0, n_objects=3, resolution=(160, 120))
    assert hashlib.sha256(scene.rgb.tobytes()).hexdigest() == (
        "d0fc918f664c9f17003903ade97279f0d22887830e1b7ee094ff4fc99cb39ea7"
    )
    assert hashlib.sha256(scene.depth.tobytes()).hexdigest() == (
        "0e625173291a308eb9ca4b58d7a19c80ff586f9ffc23ff677199ee460cc37c83"
    )
    assert scene.camera_view == "oblique" and not (scene.instance == FLOOR).any()


def test_varied_cameras_include_top_down_and_table_edge_views(varied):
    views = {scene.camera_view for scene in varied}
    assert {"top_down", "table_edge"} <= views
    for scene in varied:
        floor = scene.instance == FLOOR
        if scene.camera_view == "top_down":
            assert scene.camera_elevation_deg >= 70.0
        if scene.camera_view == "table_edge":
            assert floor.mean() > 0.05, "the floor is seen beyond the table's edge"
            # It lies 0.7 m under the table: farther away than any table pixel at this angle.
            assert np.median(scene.depth_exact[floor]) > np.max(scene.depth_exact[scene.instance == TABLE])
        camera = scene.intrinsics
        for obj in scene.objects:
            vertices = obj.mesh_in_camera().vertices
            assert (vertices[:, 2] > 0).all()
            u = camera.fx * vertices[:, 0] / vertices[:, 2] + camera.cx
            v = camera.fy * vertices[:, 1] / vertices[:, 2] + camera.cy
            assert (u > -0.5).all() and (u < camera.width - 0.5).all(), f"{obj.name} leaves the view"
            assert (v > -0.5).all() and (v < camera.height - 0.5).all(), f"{obj.name} leaves the view"
            assert obj.visible_fraction > 0.0


def test_table_edge_table_still_carries_every_object(varied):
    for scene in (s for s in varied if s.camera_view == "table_edge"):
        table_from_world = np.linalg.inv(scene.table_to_world)
        half = np.asarray(scene.table_size_m) / 2.0
        for obj in scene.objects:
            local = obj.mesh_in_world().vertices @ table_from_world[:3, :3].T + table_from_world[:3, 3]
            assert (np.abs(local[:, :2]) < half).all(), f"{obj.name} overhangs the moved table"


def test_set_names_keep_the_flat_set_apart(monkeypatch, tmp_path):
    monkeypatch.setenv("SCENECOMPLETE_CACHE", str(tmp_path))
    assert default_set_root("test").name == "default-v2"
    assert default_set_root("dev", "flat", "oblique").name == "dev-v2"
    assert default_set_root("dev", "printed", "varied").name == "dev-v2-printed-varied"
    assert default_set_root("test", "printed").name == "default-v2-printed"
    with pytest.raises(ConfigError, match="appearance"):
        default_set_root("test", "glossy")
    with pytest.raises(ConfigError, match="camera"):
        generate_scene(0, n_objects=1, resolution=(64, 48), config=SceneConfig(camera="fisheye"))  # type: ignore[arg-type]
