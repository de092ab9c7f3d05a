"""Classical selection: render-and-compare scoring, physical terms, joint choice across objects."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from scenecomplete.backends.classical.select import (
    UNARY_TERMS,
    ClassicalSelectConfig,
    ClassicalSelector,
    SelectionError,
    select_scene,
)
from scenecomplete.geometry.render import render_meshes
from scenecomplete.geometry.transforms import look_at
from scenecomplete.model import CameraIntrinsics, Pose, RGBDFrame
from scenecomplete.stages.contracts import Candidate, Registration, SceneContext, Selector
from scenecomplete.stages.registry import load_backend_config

CAMERA = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
REGISTRATION = Registration(pose=Pose.identity(), fitness=1.0, rmse=0.001)

EVIDENCE_ONLY = ClassicalSelectConfig(hypothesis_prior=(0.0,))
"""The evidence terms alone, without the default preference for seed 0."""


LOOKING_DOWN = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.6], [0.0, 0.0, 0.0, 1.0]])
"""A camera 60 cm straight above the world origin."""


def box(extents, x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw_deg: float = 0.0) -> trimesh.Trimesh:
    """A box in the world frame (table top z = 0) with its bottom at height ``z``."""
    mesh = trimesh.creation.box(extents)
    transform = trimesh.transformations.rotation_matrix(np.radians(yaw_deg), [0.0, 0.0, 1.0])
    transform[:3, 3] = [x, y, z + extents[2] / 2]
    return mesh.apply_transform(transform)


class Tabletop:
    """Objects on a table seen by one camera, with RealSense-like depth noise."""

    def __init__(self, objects: list[trimesh.Trimesh], world_from_camera: np.ndarray, seed: int = 0) -> None:
        self.camera_from_world = np.linalg.inv(world_from_camera)
        table = box((1.5, 1.5, 0.03), z=-0.03)
        view = render_meshes([*objects, table], CAMERA, [self.camera_from_world] * (len(objects) + 1))
        noisy = view.depth + np.random.default_rng(seed).normal(0.0, 0.0015, view.depth.shape)
        depth = np.where(view.mask, np.round(noisy * 1000.0) / 1000.0, 0.0).astype(np.float32)
        up = self.camera_from_world[:3, :3] @ [0.0, 0.0, 1.0]
        plane = np.array([*up, -up @ self.camera_from_world[:3, 3]])
        self.context = SceneContext(
            frame=RGBDFrame(scene_id="select-test", rgb=view.rgb, depth=depth, intrinsics=CAMERA),
            table_plane=plane,
            masks=np.stack([view.instance == k for k in range(len(objects))]),
        )

    def candidate(self, object_index: int, hypothesis_index: int, world_mesh: trimesh.Trimesh) -> Candidate:
        placed = world_mesh.copy().apply_transform(self.camera_from_world)
        return Candidate(object_index, hypothesis_index, placed, REGISTRATION)


def scaled(mesh: trimesh.Trimesh, factor: float) -> trimesh.Trimesh:
    """The mesh scaled about its centre."""
    centre = mesh.bounds.mean(axis=0)
    return mesh.copy().apply_translation(-centre).apply_scale(factor).apply_translation(centre)


# ---------------------------------------------------------------------------- evidence


@pytest.fixture(scope="module")
def box_on_table():
    truth = box((0.07, 0.05, 0.10), yaw_deg=20.0)
    scene = Tabletop([truth], look_at([0.0, -0.45, 0.5], [0.0, 0.05, 0.0]))
    candidates = [
        scene.candidate(0, 0, scaled(truth, 1.25)),  # inflated: in front of what was seen
        scene.candidate(0, 1, truth),
        scene.candidate(0, 2, scaled(truth, 0.75)),  # shrunken: misses the measured surface
    ]
    return scene, candidates, select_scene(scene.context, candidates, EVIDENCE_ONLY)


def test_matching_hypothesis_beats_inflated_and_shrunken(box_on_table) -> None:
    _, _, selection = box_on_table
    assert selection.ranking[0][0] == 1
    assert set(selection.ranking[0]) == {0, 1, 2}
    terms = selection.terms
    assert terms[(0, 1)]["depth_inlier"] > 0.95
    assert terms[(0, 1)]["surface_in_free_space"] < 0.02 and terms[(0, 1)]["volume_in_free_space"] < 0.02
    assert terms[(0, 0)]["volume_in_free_space"] > 0.05  # the inflated box fills seen-empty space
    assert terms[(0, 0)]["surface_in_free_space"] > 0.2
    assert terms[(0, 2)]["depth_inlier"] < 0.5  # the shrunken box leaves the measured surface
    assert terms[(0, 2)]["floating"] > 0.0  # ... and hovers above the table


def test_scores_terms_and_ranking_agree(box_on_table) -> None:
    _, _, selection = box_on_table
    ranked_scores = [selection.scores[(0, h)] for h in selection.ranking[0]]
    assert ranked_scores == sorted(ranked_scores, reverse=True)
    for key, terms in selection.terms.items():
        assert set(UNARY_TERMS) <= set(terms)
        assert {"unary", "penetration", "floating", "supports_others", "score"} <= set(terms)
        assert terms["score"] == selection.scores[key]
        for name in UNARY_TERMS:
            assert 0.0 <= terms[name] <= 1.0


def test_default_prior_keeps_seed_zero_unless_the_evidence_clearly_disagrees(box_on_table) -> None:
    scene, candidates, evidence_only = box_on_table
    default = select_scene(scene.context, candidates, ClassicalSelectConfig())
    assert {key: terms["prior"] for key, terms in default.terms.items()} == {(0, 0): 2.0, (0, 1): 0.0, (0, 2): 0.0}
    gap = evidence_only.scores[(0, 1)] - evidence_only.scores[(0, 0)]
    assert gap > 0
    # The inflated seed 0 loses on evidence alone; with the prior it wins exactly when the gap is smaller.
    assert (default.ranking[0][0] == 0) == (gap < 2.0)


def test_below_table_is_penalised(box_on_table) -> None:
    scene, _, _ = box_on_table
    truth = box((0.07, 0.05, 0.10), yaw_deg=20.0)
    sunk = box((0.07, 0.05, 0.16), z=-0.06, yaw_deg=20.0)  # same visible part, reaching 6 cm into the table
    selection = select_scene(
        scene.context, [scene.candidate(0, 0, sunk), scene.candidate(0, 1, truth)], EVIDENCE_ONLY
    )
    assert selection.terms[(0, 0)]["below_table"] > 0.3
    assert selection.ranking[0] == [1, 0]


# ---------------------------------------------------------------------------- support


def test_floating_hypothesis_loses_to_a_supported_one() -> None:
    # Seen straight from above, only the top face shows: a thin slab at the top explains the
    # image exactly as well as the whole box; only support tells them apart.
    truth = box((0.06, 0.06, 0.08))
    slab = box((0.06, 0.06, 0.01), z=0.07)
    scene = Tabletop([truth], LOOKING_DOWN)
    selection = select_scene(
        scene.context, [scene.candidate(0, 0, slab), scene.candidate(0, 1, truth)], EVIDENCE_ONLY
    )
    slab_terms, box_terms = selection.terms[(0, 0)], selection.terms[(0, 1)]
    assert slab_terms["depth_inlier"] == pytest.approx(box_terms["depth_inlier"], abs=0.02)
    assert slab_terms["floating"] == 1.0 and box_terms["floating"] == 0.0
    assert selection.ranking[0] == [1, 0]


def test_resting_on_another_object_is_support() -> None:
    bottom = box((0.12, 0.10, 0.05))
    top = box((0.06, 0.05, 0.06), z=0.05)
    scene = Tabletop([bottom, top], look_at([0.0, -0.45, 0.5], [0.0, 0.0, 0.0]))
    selection = select_scene(
        scene.context, [scene.candidate(0, 0, bottom), scene.candidate(1, 0, top)], EVIDENCE_ONLY
    )
    assert selection.terms[(1, 0)]["floating"] == 0.0
    assert selection.terms[(0, 0)]["supports_others"] == 1.0  # without it the top box would float
    assert selection.terms[(0, 0)]["penetration"] < 0.01


# ---------------------------------------------------------------------------- joint choice


@pytest.fixture(scope="module")
def occluded_pair():
    """A box in front of a bigger one, seen from below the front box's top. The front box's
    hidden back is unconstrained by the image: its "long" hypothesis runs into the rear box but
    fits the visible face exactly, while the right one sits 4 mm too far back."""
    front = box((0.08, 0.06, 0.10), y=0.0)
    rear = box((0.12, 0.08, 0.16), y=0.12)
    scene = Tabletop([front, rear], look_at([0.0, -0.5, 0.08], [0.0, 0.1, 0.05]))
    long = box((0.08, 0.16, 0.10), y=0.05)  # front face where the front box's is, back at y = 0.13
    slightly_back = box((0.08, 0.06, 0.10), y=0.004)
    candidates = [
        scene.candidate(0, 0, long),
        scene.candidate(0, 1, slightly_back),
        scene.candidate(1, 0, rear),
        scene.candidate(1, 1, scaled(rear, 0.8)),
    ]
    return scene, candidates


def test_joint_choice_resolves_interpenetrating_best_unaries(occluded_pair) -> None:
    scene, candidates = occluded_pair
    selection = select_scene(scene.context, candidates, EVIDENCE_ONLY)
    terms = selection.terms
    # Alone, each object would take hypothesis 0, and those two interpenetrate ...
    assert terms[(0, 0)]["unary"] > terms[(0, 1)]["unary"]
    assert terms[(1, 0)]["unary"] > terms[(1, 1)]["unary"]
    # ... so the scene takes the front box that leaves room for the rear one.
    assert selection.ranking[0] == [1, 0]
    assert selection.ranking[1][0] == 0
    assert terms[(0, 0)]["penetration"] > 0.2  # given the rear box's choice
    assert terms[(0, 1)]["penetration"] < 0.01


def test_iterated_conditional_modes_agrees_with_exhaustive_search(occluded_pair) -> None:
    scene, candidates = occluded_pair
    exhaustive = select_scene(scene.context, candidates, EVIDENCE_ONLY)
    iterated = select_scene(scene.context, candidates, ClassicalSelectConfig(exhaustive_limit=1, hypothesis_prior=(0.0,)))
    assert iterated.ranking == exhaustive.ranking
    assert iterated.scores == pytest.approx(exhaustive.scores)


# ---------------------------------------------------------------------------- contract


def test_backend_from_the_registry(box_on_table) -> None:
    scene, candidates, _ = box_on_table
    selector = load_backend_config("select", "classical").build()
    assert isinstance(selector, ClassicalSelector) and isinstance(selector, Selector)
    expected = select_scene(scene.context, candidates, ClassicalSelectConfig())
    assert selector.select(scene.context, candidates).ranking == expected.ranking


def test_object_without_candidates_is_left_out(box_on_table) -> None:
    scene, _, _ = box_on_table
    assert select_scene(scene.context, [], EVIDENCE_ONLY).ranking == {}


def test_unknown_object_is_an_error(box_on_table) -> None:
    scene, candidates, _ = box_on_table
    stray = Candidate(5, 0, candidates[0].mesh_in_camera, REGISTRATION)
    with pytest.raises(SelectionError, match="object 5"):
        select_scene(scene.context, [stray], EVIDENCE_ONLY)


def test_duplicate_hypothesis_is_an_error(box_on_table) -> None:
    scene, candidates, _ = box_on_table
    with pytest.raises(SelectionError, match="given twice"):
        select_scene(scene.context, [candidates[0], candidates[0]], EVIDENCE_ONLY)


@pytest.mark.slow
def test_five_objects_four_hypotheses_each_within_a_second_and_a_half() -> None:
    objects = [
        box((0.07, 0.05, 0.10), x=-0.15, y=0.05, yaw_deg=20.0),
        box((0.06, 0.06, 0.14), x=0.10, y=0.14, yaw_deg=-10.0),
        box((0.09, 0.07, 0.05), x=0.0, y=0.0),
        box((0.05, 0.05, 0.08), x=-0.04, y=0.16, yaw_deg=45.0),
        box((0.08, 0.04, 0.12), x=0.16, y=-0.03, yaw_deg=70.0),
    ]
    scene = Tabletop(objects, look_at([0.0, -0.45, 0.5], [0.0, 0.05, 0.0]))
    candidates = []
    for k, mesh in enumerate(objects):
        # Generated-mesh-like density (a few thousand faces), and 4 variants of each.
        dense = mesh.subdivide().subdivide().subdivide()
        for h, factor in enumerate((1.0, 1.15, 0.85, 1.05)):
            candidates.append(scene.candidate(k, h, scaled(dense, factor)))
    start = time.perf_counter()
    selection = select_scene(scene.context, candidates, EVIDENCE_ONLY)
    elapsed = time.perf_counter() - start
    assert all(selection.ranking[k][0] == 0 for k in range(5))
    assert elapsed < 1.5


def test_weights_are_a_softmax_of_the_scores_per_object(box_on_table) -> None:
    scene, candidates, selection = box_on_table
    weights = [selection.weights[(0, h)] for h in range(3)]
    assert sum(weights) == pytest.approx(1.0)
    scores = np.array([selection.scores[(0, h)] for h in range(3)])
    expected = np.exp(scores - scores.max()) / np.exp(scores - scores.max()).sum()  # temperature 1
    assert weights == pytest.approx(expected.tolist())
    assert all(selection.terms[(0, h)]["weight"] == selection.weights[(0, h)] for h in range(3))
    hot = select_scene(scene.context, candidates, ClassicalSelectConfig(hypothesis_prior=(0.0,), temperature=100.0))
    assert max(hot.weights.values()) - min(hot.weights.values()) < 0.05


def test_one_sample_is_the_selected_scene(box_on_table) -> None:
    _, _, selection = box_on_table
    assert len(selection.samples) == 1
    assert selection.samples[0].choice == {0: selection.ranking[0][0]}
    assert selection.samples[0].weight == 1.0
