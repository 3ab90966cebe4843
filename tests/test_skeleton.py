"""Skeleton roles, families, scale and up axis across naming conventions."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.motion import figure_height, find_joint, load_bvh, skeleton_family, to_y_up, up_axis
from appliance.motion.skeleton import split_side


@pytest.mark.parametrize("name, expected", [
    ("LeftHand", ("left", "hand")), ("mixamorig:RightFoot", ("right", "foot")),
    ("CC_Base_L_Hand", ("left", "hand")), ("lHand", ("left", "hand")), ("rFoot", ("right", "foot")),
    ("hand_l", ("left", "hand")), ("Head", (None, "head")), ("LowerBack", (None, "lowerback")),
    ("leg", (None, "leg")),
])
def test_split_side(name, expected):
    assert split_side(name) == expected


def test_roles_and_families_of_both_shared_skeletons(salsa_bvh, modern_bvh):
    salsa, modern = load_bvh(salsa_bvh), load_bvh(modern_bvh)
    assert salsa.joint_names[find_joint(salsa, "left_hand")] == "lHand"
    assert salsa.joint_names[find_joint(salsa, "right_foot")] == "rFoot"
    assert modern.joint_names[find_joint(modern, "left_hand")] == "CC_Base_L_Hand"
    assert modern.joint_names[find_joint(modern, "head")] == "CC_Base_Head"
    assert skeleton_family(salsa).startswith("daz-43-")
    assert skeleton_family(modern).startswith("cc_base-100-")
    assert skeleton_family(salsa) != skeleton_family(modern)
    with pytest.raises(KeyError, match="no joint for role"):
        find_joint(salsa.slice(0, 1).__class__(**{**salsa.__dict__, "joint_names": ["a"] * salsa.num_joints}), "left_hand")


def test_scale_and_up_axis(salsa_bvh, modern_bvh):
    salsa, modern = load_bvh(salsa_bvh), load_bvh(modern_bvh)
    assert up_axis(salsa) == 1 and up_axis(modern) == 1
    assert 1.0 < figure_height(salsa) < 2.2          # metres
    assert 100.0 < figure_height(modern) < 220.0     # centimetres


def test_z_up_motion_is_turned_y_up(salsa_bvh):
    from appliance.motion import quaternions as quat
    motion = load_bvh(salsa_bvh).slice(0, 50)
    # Make a Z-up copy: rotate the whole world +90 degrees about X (Y -> Z) and the skeleton with it.
    q = quat.from_axis_angle(np.array([1.0, 0, 0]), np.array(np.pi / 2))
    from dataclasses import replace
    offsets = quat.qrot(q, motion.offsets)
    rotations = motion.rotations.copy()
    # Conjugating every local rotation by q keeps the pose while the rest pose stands along Z.
    rotations = quat.qmul(quat.qmul(q, rotations), quat.qinv(q))
    z_up = replace(motion, offsets=offsets, rotations=rotations,
                   root_translation=quat.qrot(q, motion.root_translation),
                   end_site_offsets=quat.qrot(q, motion.end_site_offsets))
    assert up_axis(z_up) == 2
    back = to_y_up(z_up)
    np.testing.assert_allclose(back.world_positions(), motion.world_positions(), atol=1e-9)
