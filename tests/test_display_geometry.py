"""The numpy side of the display: capsules, figure layout, font and overlay (no GL needed)."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.display import DisplayError, Scene, font
from appliance.display.figure import capsule_mesh, capsule_vertices, layout_figure
from appliance.display.overlay import build_overlay
from display_helpers import TPOSE_HEIGHT, TPOSE_NAMES, TPOSE_PARENTS, tpose


def test_capsule_vertices_lie_at_radius_from_the_bone():
    mesh = capsule_mesh()
    rng = np.random.default_rng(3)
    p0 = rng.normal(size=(20, 3)).astype(np.float32) * 50
    p1 = p0 + rng.normal(size=(20, 3)).astype(np.float32) * 30
    p1[0] = p0[0]  # a ball
    radii = rng.uniform(1, 5, size=20).astype(np.float32)
    verts = capsule_vertices(mesh, p0, p1, radii)
    position, normal = verts[..., :3], verts[..., 3:]
    # Distance from each vertex to its bone segment equals the radius.
    axis = p1 - p0
    t = np.einsum("bvc,bc->bv", position - p0[:, None], axis) / np.maximum((axis ** 2).sum(1), 1e-12)[:, None]
    closest = p0[:, None] + np.clip(t, 0, 1)[..., None] * axis[:, None]
    distance = np.linalg.norm(position - closest, axis=2)
    assert np.allclose(distance, radii[:, None], rtol=1e-3, atol=1e-3)
    assert np.allclose(np.linalg.norm(normal, axis=2), 1.0, atol=1e-5)
    # Normals point outwards: from the closest bone point to the vertex.
    assert np.all(np.einsum("bvc,bvc->bv", normal, position - closest) > 0)


def test_capsule_triangles_face_outwards():
    mesh = capsule_mesh()
    verts = capsule_vertices(mesh, np.float32([[0, 0, 0]]), np.float32([[0, 10, 0]]), np.float32([2]))[0]
    a, b, c = (verts[mesh.triangles[:, k], :3] for k in range(3))
    face_normal = np.cross(b - a, c - a)
    centroid = (a + b + c) / 3
    axis_point = np.stack([np.zeros(len(a)), np.clip(centroid[:, 1], 0, 10), np.zeros(len(a))], axis=1)
    big = np.linalg.norm(face_normal, axis=1) > 1e-6  # pole fans have degenerate triangles
    assert np.all(np.einsum("tc,tc->t", face_normal[big], (centroid - axis_point)[big]) > 0)


def test_tpose_layout_has_torso_limbs_and_head():
    layout = layout_figure(tpose(), TPOSE_PARENTS, TPOSE_HEIGHT, TPOSE_NAMES)
    assert layout.head == TPOSE_NAMES.index("Head")
    radius = {(TPOSE_NAMES[s], TPOSE_NAMES[e]): r for s, e, r in zip(layout.starts, layout.ends, layout.radii)}
    assert radius[("Spine", "Chest")] > radius[("LeftArm", "LeftForeArm")]
    assert radius[("LeftUpLeg", "LeftLeg")] > radius[("LeftForeArm", "LeftHand")] * 0.9
    colors = {TPOSE_NAMES[e]: tuple(c) for e, c in zip(layout.ends, layout.colors)}
    assert colors["LeftHand"] != colors["RightHand"]
    assert colors["LeftHand"] == colors["LeftFoot"]
    assert len(layout.shadow_joints) >= 8


def test_head_is_found_without_names():
    layout = layout_figure(tpose(), TPOSE_PARENTS, TPOSE_HEIGHT, None)
    assert layout.head == TPOSE_NAMES.index("Head")


def test_rigging_helpers_are_not_drawn_but_their_children_are():
    names = list(TPOSE_NAMES) + ["L_RibsTwist", "NeckTwist01", "HeadTop"]
    parents = np.concatenate([TPOSE_PARENTS, [2, 2, 18]])
    positions = np.concatenate([tpose(), np.float32([[8, 138, 6], [0, 145, 0], [0, 170, 0]])])
    layout = layout_figure(positions, parents, TPOSE_HEIGHT, names)
    ends = [names[e] for e in layout.ends]
    assert "L_RibsTwist" not in ends
    assert "NeckTwist01" in ends and "HeadTop" in ends


def test_finger_bones_are_thin():
    names = list(TPOSE_NAMES) + ["LeftHandIndex1", "LeftHandIndex2"]
    parents = np.concatenate([TPOSE_PARENTS, [7, 17]])
    positions = np.concatenate([tpose(), np.float32([[76, 142, 0], [79, 142, 0]])])
    layout = layout_figure(positions, parents, TPOSE_HEIGHT, names)
    finger = layout.radii[list(layout.ends).index(18)]
    assert 0 < finger < 0.01 * TPOSE_HEIGHT


def test_every_printable_character_has_a_glyph():
    for code in range(32, 127):
        bitmap = font.glyph_bitmap(chr(code))
        assert bitmap.shape == (font.GLYPH_HEIGHT, font.GLYPH_WIDTH)
        assert bitmap.any() == (chr(code) != " ")
    atlas = font.atlas()
    top, left = font.cell_origin(font.SOLID_CODE)
    assert np.all(atlas[top:top + font.CELL_HEIGHT, left:left + font.CELL_WIDTH] == 255)
    assert np.array_equal(font.char_codes("é\n"), [ord("?"), ord("?")])


def test_overlay_grows_with_text_and_halted_message():
    shape = font.atlas().shape
    quiet = build_overlay(1280, 720, "", 0.0, 0.0, None, shape)
    status = build_overlay(1280, 720, "song.wav 30 fps", 0.5, 0.5, None, shape)
    halted = build_overlay(1280, 720, "song.wav", 0.5, 0.5, "no sensor: hid://057e:0306", shape)
    assert len(quiet) < len(status) < len(halted)
    assert np.all(status[:, 0] >= 0) and np.all(status[:, 0] <= 1280)
    # A status line too long for the screen is cut, not drawn off the edge.
    long = build_overlay(1280, 720, "x" * 500, 0.5, 0.5, None, shape)
    assert long[:, 0].max() <= 1280


def test_scene_checks_shapes_and_order():
    good = Scene(tpose(), TPOSE_PARENTS, TPOSE_HEIGHT)
    assert good.checked().positions.dtype == np.float32
    with pytest.raises(DisplayError, match=r"positions: expected shape \(J, 3\)"):
        Scene(np.zeros((4, 2)), np.array([-1, 0, 1, 2]), 1.0).checked()
    with pytest.raises(DisplayError, match="parents: expected shape"):
        Scene(np.zeros((4, 3)), np.array([-1, 0, 1]), 1.0).checked()
    with pytest.raises(DisplayError, match="parents must come before their children"):
        Scene(np.zeros((3, 3)), np.array([-1, 2, 0]), 1.0).checked()
    with pytest.raises(DisplayError, match="figure_height"):
        Scene(np.zeros((3, 3)), np.array([-1, 0, 1]), 0.0).checked()
    with pytest.raises(DisplayError, match="NaN"):
        Scene(np.full((3, 3), np.nan), np.array([-1, 0, 1]), 1.0).checked()
