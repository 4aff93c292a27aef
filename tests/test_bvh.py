"""BVH parsing and writing: real files, awkward formatting, malformed files, round trips."""

from __future__ import annotations

import numpy as np
import pytest

from gesture_jax import bvh
from gesture_jax.errors import BvhError

SMALL = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 10 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Chest
\t{
\t\tOFFSET 0 5 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 3 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.05
1 2 3 4 5 6 7 8 9
-1 -2 -3 -4 -5 -6 -7 -8 -9.5
"""


def _write(tmp_path, text, name="clip.bvh", newline="\n"):
    path = tmp_path / name
    path.write_bytes(text.replace("\n", newline).encode())
    return path


def _frame_rows(path, first_line, count):
    """Frame values parsed independently: plain float split of the raw lines."""
    lines = path.read_text().splitlines()
    return np.array(
        [[float(v) for v in lines[i].split()] for i in range(first_line, first_line + count)]
    )


def test_real_zeggs_file(real_data):
    path = real_data / "067_Speech_2_x_1_0.bvh"
    clip = bvh.read(path)
    ends = [j for j in clip.joints if j.is_end_site]
    assert len(clip.joints) - len(ends) == 75 and len(ends) == 21
    root = clip.joints[0]
    assert root.name == "Hips" and root.parent == -1
    assert root.channels == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Yrotation",
        "Xrotation",
    )
    np.testing.assert_allclose(root.offset, [0.0, 87.035881, 0.0])
    zyx = ("Zrotation", "Yrotation", "Xrotation")
    assert all(j.channels == zyx for j in clip.joints[1:] if not j.is_end_site)
    assert all(j.channels == () for j in ends)
    assert "HeadEnd_End" in clip.joint_names and "LeftHandThumb4_End" in clip.joint_names
    assert clip.joints[clip.joint_index("HeadEnd_End")].parent == clip.joint_index("HeadEnd")
    assert clip.num_frames == 2065 and clip.values.shape == (2065, 6 + 74 * 3)
    assert clip.fps == pytest.approx(30.0)
    lines = path.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    np.testing.assert_array_equal(clip.values[[0, 1, 2]], _frame_rows(path, first, 3))
    np.testing.assert_array_equal(clip.values[-1], _frame_rows(path, first + 2064, 1)[0])


def test_real_cmu_file(real_data):
    clip = bvh.read(real_data / "cmu_example.bvh")
    assert clip.num_frames == 75 and clip.fps == pytest.approx(120.0, rel=1e-4)
    assert sum(not j.is_end_site for j in clip.joints) == 31
    assert clip.joints[0].offset.tolist() == [0.0, 0.0, 0.0]
    assert clip.values[0, :3].tolist() == [34.0924, 14.783, 2.9468]
    # parents always precede children, and every End Site hangs off a real joint
    assert all(-1 <= j.parent < i for i, j in enumerate(clip.joints))
    assert all(not clip.joints[j.parent].is_end_site for j in clip.joints[1:])


def test_round_trip_real_file(real_data, tmp_path):
    clip = bvh.read(real_data / "067_Speech_2_x_1_0.bvh")
    out = tmp_path / "sub" / "copy.bvh"
    bvh.write(clip, out)
    again = bvh.read(out)
    assert clip.same_skeleton(again) == []
    assert again.joint_names == clip.joint_names
    assert [j.channels for j in again.joints] == [j.channels for j in clip.joints]
    assert again.frame_time == clip.frame_time
    assert np.abs(again.values - clip.values).max() <= 1e-6
    # a second pass is byte-for-byte stable, and no temporary file is left behind
    out2 = tmp_path / "sub" / "copy2.bvh"
    bvh.write(again, out2)
    assert out2.read_bytes() == out.read_bytes()
    assert sorted(p.name for p in out.parent.iterdir()) == ["copy.bvh", "copy2.bvh"]


def test_small_file_contents(tmp_path):
    clip = bvh.read(_write(tmp_path, SMALL))
    assert clip.joint_names == ["Hips", "Chest", "Chest_End"]
    assert clip.parents.tolist() == [-1, 0, 1]
    assert [j.is_end_site for j in clip.joints] == [False, False, True]
    np.testing.assert_array_equal(clip.offsets, [[0, 10, 0], [0, 5, 0], [0, 3, 0]])
    assert clip.channel_starts.tolist() == [0, 6, 9]
    assert clip.frame_time == 0.05 and clip.fps == 20.0
    np.testing.assert_array_equal(clip.values[1], [-1, -2, -3, -4, -5, -6, -7, -8, -9.5])


def test_crlf_tabs_and_odd_layout(tmp_path):
    text = (
        "HIERARCHY\n  ROOT   Root Node {\n\t OFFSET\t1.5  -2 \t3e-1\n"
        "CHANNELS 4 zrotation Xposition XROTATION Yposition\n"
        "\tJOINT A\n{\nOFFSET 1 0 0\nCHANNELS 1 Yrotation\n"
        "End Site\n{\nOFFSET 1 0 0\n}\nEnd Site\n{\nOFFSET 0 1 0\n}\n}\n"
        "JOINT A_End\n{\nOFFSET 0 0 1\nCHANNELS 0\nEnd Site\n{\nOFFSET 0 0 2\n}\n}\n"
        "}\n\n MOTION \nFrames:\t3\nFrame Time:   0.0333333\n"
        "1\t2 3 4 5\n  6 7 8 9 10  \n\n11 12 13 14 15\n\n"
    )
    clip = bvh.read(_write(tmp_path, text, newline="\r\n"))
    assert clip.joint_names == ["Root Node", "A", "A_End1", "A_End2", "A_End", "A_End_End"]
    assert clip.joints[0].channels == ("Zrotation", "Xposition", "Xrotation", "Yposition")
    assert clip.joints[1].channels == ("Yrotation",) and clip.joints[4].channels == ()
    np.testing.assert_allclose(clip.joints[0].offset, [1.5, -2.0, 0.3])
    assert clip.parents.tolist() == [-1, 0, 1, 1, 0, 4]
    np.testing.assert_array_equal(clip.values[:, 4], [5, 10, 15])
    # the written form reads back the same
    bvh.write(clip, tmp_path / "out.bvh")
    again = bvh.read(tmp_path / "out.bvh")
    assert clip.same_skeleton(again) == [] and again.joint_names == clip.joint_names
    np.testing.assert_allclose(again.values, clip.values, atol=1e-6)


def test_two_end_sites_get_unique_names(tmp_path):
    extra = "\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 1 0 0\n\t\t}\n"
    text = SMALL.replace("\t\tEnd Site\n", extra + "\t\tEnd Site\n", 1)
    clip = bvh.read(_write(tmp_path, text))
    assert clip.joint_names == ["Hips", "Chest", "Chest_End", "Chest_End1"]


MALFORMED = {
    "values per frame": (SMALL.replace("7 8 9\n", "7 8\n"), "line 19", "expected 9 values"),
    "frame count": (SMALL.replace("Frames: 2", "Frames: 3"), "line 20", "truncated motion section"),
    "too many frames": (SMALL.replace("Frames: 2", "Frames: 1"), "line 20", "too many frames"),
    "bad number": (SMALL.replace("-7 -8", "-7 abc"), "line 20", "not a number: 'abc'"),
    "nan value": (SMALL.replace("-7 -8", "-7 nan"), "line 20", "not finite"),
    "bad offset": (
        SMALL.replace("OFFSET 0 5 0", "OFFSET 0 x 0"),
        "line 8",
        "OFFSET value is not a number",
    ),
    "unknown channel": (
        SMALL.replace("3 Zrotation Xrotation", "3 Zrot Xrotation"),
        "line 9",
        "unknown channel name 'Zrot'",
    ),
    "short channel list": (
        SMALL.replace("CHANNELS 3", "CHANNELS 4"),
        "line 9",
        "lists only 3 channel names",
    ),
    "missing close brace": (
        SMALL.replace("\t}\n}\nMOTION", "\t}\nMOTION"),
        "line 15",
        "unbalanced braces",
    ),
    "extra close brace": (
        SMALL.replace("}\nMOTION", "}\n}\nMOTION"),
        "line 16",
        "unbalanced braces",
    ),
    "truncated motion": (SMALL[: SMALL.index("-5 -6")], "line 20", "expected 9 values"),
    "missing frame time": (
        SMALL.replace("Frame Time: 0.05\n", ""),
        "line 18",
        "missing 'Frame Time:'",
    ),
    "zero frame time": (
        SMALL.replace("Frame Time: 0.05", "Frame Time: 0"),
        "line 18",
        "must be positive",
    ),
    "missing motion": (SMALL[: SMALL.index("MOTION")], "line 15", "missing MOTION"),
    "no hierarchy": ("ROOT Hips\n{\n}\n", "line 1", "expected HIERARCHY"),
    "missing offset": (SMALL.replace("\t\tOFFSET 0 5 0\n", ""), "line 13", "has no OFFSET"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_raise_bvh_error(tmp_path, case):
    text, where, what = MALFORMED[case]
    path = _write(tmp_path, text, name=f"bad_{case.replace(' ', '_')}.bvh")
    with pytest.raises(BvhError) as err:
        bvh.read(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ") and path.name in message
    assert where in message and what in message, message


def test_missing_file_is_a_bvh_error(tmp_path):
    with pytest.raises(BvhError, match="nope.bvh: cannot read file"):
        bvh.read(tmp_path / "nope.bvh")


def test_same_skeleton_lists_differences(tmp_path):
    a = bvh.read(_write(tmp_path, SMALL))
    assert a.same_skeleton(a) == []
    b = bvh.read(
        _write(
            tmp_path,
            SMALL.replace("OFFSET 0 5 0", "OFFSET 0 5.1 0")
            .replace("3 Zrotation Xrotation Yrotation", "3 Xrotation Yrotation Zrotation")
            .replace("JOINT Chest", "JOINT Torso"),
            name="b.bvh",
        )
    )
    diffs = a.same_skeleton(b)
    assert any("name 'Chest' vs 'Torso'" in d for d in diffs)
    assert any(
        "channels Zrotation Xrotation Yrotation vs Xrotation Yrotation Zrotation" in d
        for d in diffs
    )
    assert any("offset (0, 5, 0) vs (0, 5.1, 0)" in d for d in diffs)
    # within tolerance is the same skeleton
    c = bvh.read(
        _write(tmp_path, SMALL.replace("OFFSET 0 5 0", "OFFSET 0 5.00001 0"), name="c.bvh")
    )
    assert a.same_skeleton(c) == []
    short = bvh.read(
        _write(
            tmp_path,
            SMALL.replace("\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 3 0\n\t\t}\n", ""),
            name="d.bvh",
        )
    )
    assert a.same_skeleton(short) == ["node count differs: 3 vs 2", "only in the first: Chest_End"]


def test_clip_helpers(tmp_path):
    clip = bvh.read(_write(tmp_path, SMALL))
    new = clip.with_values(np.zeros((5, 9)), frame_time=0.01)
    assert new.num_frames == 5 and new.fps == pytest.approx(100.0) and new.joints == clip.joints
    with pytest.raises(ValueError, match=r"shape \(T, 9\)"):
        clip.with_values(np.zeros((5, 8)))
    assert clip.num_channels == 9 and clip.joint_index("Chest_End") == 2


def test_write_refuses_joints_out_of_file_order(tmp_path):
    clip = bvh.read(_write(tmp_path, SMALL))
    hips, chest, end = clip.joints
    shuffled = bvh.Clip(
        (hips, bvh.Joint("Leaf", 2, chest.offset, ()), chest), 0.05, np.zeros((1, 9))
    )
    with pytest.raises(ValueError):
        bvh.write(shuffled, tmp_path / "x.bvh")
    assert not (tmp_path / "x.bvh").exists()
