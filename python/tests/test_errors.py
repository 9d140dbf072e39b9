"""Bad input gets a clear exception naming what and where; nothing panics into Python."""

import shutil

import numpy as np
import pytest

import joyra
import toy


def writer(tmp_path):
    return joyra.EpisodeWriter(tmp_path / "ep.mcap", toy.toy_arm(), "pick")


GOOD_IMG = np.zeros((toy.SIZE, toy.SIZE, 3), np.uint8)
GOOD_VEC = np.zeros(4, np.float32)


@pytest.mark.parametrize("kwargs, message", [
    (dict(state=np.zeros(3, np.float32)), "frame 0: state: want shape (4,)"),
    (dict(state=np.array([0, np.nan, 0, 0], np.float32)), "frame 0: state: value 1 is NaN"),
    (dict(action=np.array(["a", "b", "c", "d"])), "frame 0: action: want a float32"),
    (dict(action=np.zeros((2, 2), np.float64)), "frame 0: action: want shape (4,)"),
    (dict(images={"front": np.zeros((toy.SIZE, toy.SIZE, 3), np.float32)}),
     "frame 0: images[\"front\"]: want a uint8"),
    (dict(images={"front": np.zeros((8, 8, 3), np.uint8)}), "is declared 32x32"),
    (dict(images={"front": np.zeros((toy.SIZE, toy.SIZE), np.uint8)}), "want shape (H, W, 3)"),
    (dict(images={}), "frame 0: images[\"front\"] is missing"),
    (dict(images={"front": GOOD_IMG, "back": GOOD_IMG}), "images[\"back\"]: no such camera"),
])
def test_bad_frames_name_the_field_and_frame(tmp_path, kwargs, message):
    w = writer(tmp_path)
    args = dict(images={"front": GOOD_IMG}, state=GOOD_VEC, action=GOOD_VEC)
    args.update(kwargs)
    with pytest.raises(ValueError) as e:
        w.add_frame(**args)
    assert message in str(e.value)


def test_the_frame_index_is_named(tmp_path):
    w = writer(tmp_path)
    w.add_frame(images={"front": GOOD_IMG}, state=GOOD_VEC, action=GOOD_VEC)
    with pytest.raises(ValueError, match="frame 1: action: value 0 is inf"):
        w.add_frame(images={"front": GOOD_IMG}, state=GOOD_VEC,
                    action=np.array([np.inf, 0, 0, 0]))


def test_bad_declarations_and_paths(tmp_path):
    with pytest.raises(ValueError, match="unknown slot"):
        joyra.Embodiment("a", action=["elbow"], cameras=[joyra.Camera("c", 8, 8)])
    with pytest.raises(ValueError, match="built-in"):
        joyra.Embodiment("g1_gripper", action=["right_gripper"], cameras=[joyra.Camera("c", 8, 8)])
    with pytest.raises(ValueError, match="both map to slot"):
        joyra.Embodiment("a", action=[("p", "right_gripper"), ("q", "right_gripper")],
                         cameras=[joyra.Camera("c", 8, 8)])
    with pytest.raises(ValueError, match="at least one camera"):
        joyra.Embodiment("a", action=["right_gripper"])
    with pytest.raises(FileNotFoundError):
        joyra.EpisodeWriter(tmp_path / "no" / "such" / "ep.mcap", toy.toy_arm(), "pick")
    with pytest.raises(ValueError, match=r"\.mcap"):
        joyra.EpisodeWriter(tmp_path / "ep.txt", toy.toy_arm(), "pick")
    with pytest.raises(ValueError, match="no frames"):
        writer(tmp_path).close()
    with pytest.raises(ValueError, match="job"):
        joyra.train_local(tmp_path / "missing.toml")


def test_an_exception_inside_the_block_discards_the_episode(tmp_path):
    with pytest.raises(RuntimeError):
        with writer(tmp_path) as w:
            w.add_frame(images={"front": GOOD_IMG}, state=GOOD_VEC, action=GOOD_VEC)
            raise RuntimeError("the robot fell over")
    assert not (tmp_path / "ep.mcap").exists()


def test_a_tampered_policy_is_refused(toy_run, keys, tmp_path):
    bad = tmp_path / "policy"
    shutil.copytree(toy_run["policy"], bad)
    weights = next(p for p in bad.iterdir() if p.suffix == ".safetensors")
    data = bytearray(weights.read_bytes())
    data[-5] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(joyra.VerificationError):
        joyra.Policy.load(bad, keys[1])
    # Another key does not verify it either.
    _, other = joyra.generate_keys(tmp_path / "other")
    with pytest.raises(joyra.VerificationError):
        joyra.Policy.load(toy_run["policy"], other)
    with pytest.raises(joyra.VerificationError):
        joyra.Policy.load(tmp_path / "nowhere", keys[1])
    assert issubclass(joyra.VerificationError, joyra.JoyraError)


def test_bad_observations_for_act(toy_run, keys):
    policy = joyra.Policy.load(toy_run["policy"], keys[1], embodiment=toy.toy_arm())
    with pytest.raises(ValueError, match="state: want shape"):
        policy.act({"front": GOOD_IMG}, np.zeros(7, np.float32), "pick")
    with pytest.raises(ValueError, match="images\\[\"front\"\\] is missing"):
        policy.act({"back": GOOD_IMG}, GOOD_VEC, "pick")
    with pytest.raises(ValueError, match="uint8"):
        policy.act({"front": GOOD_IMG.astype(np.float64)}, GOOD_VEC, "pick")
    with pytest.raises(ValueError, match="trained for"):
        joyra.Policy.load(toy_run["policy"], keys[1], embodiment="g1_gripper")
