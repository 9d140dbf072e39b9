"""End to end in Python only: a robot Rust has never heard of → demos → training → policy."""

import numpy as np

import joyra
import toy
from conftest import joyra_cli


def test_the_data_is_joyras_format(toy_run):
    idx = joyra.index_data(toy_run["root"] / "data")
    assert idx == {"episodes": 20, "samples": 20 * toy.FRAMES, "embodiments": ["toy_arm[6-8,13]"]}
    # The CLI reads the same files (when the binary is built).
    out = joyra_cli("data", "index", toy_run["root"] / "data")
    assert out.returncode == 0, out.stderr
    assert "toy_arm" in out.stdout


def test_train_local_trains_and_reports_progress(toy_run):
    st = toy_run["status"]
    assert st["state"] == "succeeded"
    assert st["last_checkpoint"].endswith("s1-000200")
    assert toy_run["progress"][-1] == (200, 200)


def test_policy_acts_in_the_robots_own_values(toy_run, keys):
    emb = toy.toy_arm()
    policy = joyra.Policy.load(toy_run["policy"], keys[1], embodiment=emb)
    assert policy.embodiments == ["toy_arm[6-8,13]"]
    assert policy.embodiment.action_names == ["x", "y", "z", "gripper"]
    assert policy.horizon == 4 and policy.n_cameras == 1
    policy.reset(noise_seed=1)
    chunks = []
    for images, state, action, _ in toy.demo(123)[:8]:
        chunk = policy.act(images, state, "pick up the red marker")
        assert chunk.shape == (policy.horizon, 4) and chunk.dtype == np.float32
        assert np.isfinite(chunk).all()
        policy.executed(state, chunk[0])
        chunks.append(chunk)
    c = np.concatenate(chunks)
    # The robot's own units, not normalised ones: the demos' hand height (0.05-0.25 m) and
    # gripper (0 closed, 1 open) come back as such.
    assert np.abs(c[:, :3]).max() < 1.0, c
    assert 0.0 < c[:, 2].mean() < 0.35, c
    assert -0.5 < c[:, 3].mean() < 1.5, c
    # Reset + the same noise seed: the same chunk.
    policy.reset(noise_seed=1)
    images, state, _, _ = toy.demo(123)[0]
    np.testing.assert_array_equal(policy.act(images, state, "pick up the red marker"), chunks[0])


def test_policy_without_embodiment_uses_the_unified_slots(toy_run, keys):
    policy = joyra.Policy.load(toy_run["policy"], keys[1])
    assert policy.embodiment.key == "toy_arm[6-8,13]"
    assert policy.embodiment.action_names == [
        "right_arm_pose.x", "right_arm_pose.y", "right_arm_pose.z", "right_gripper"]
    images, state, _, _ = toy.demo(3)[0]
    assert policy.act([images["front"]], state, "pick").shape == (4, 4)
