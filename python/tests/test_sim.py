"""SimG1 as a gymnasium environment, driven by a Policy: the same episode as `joyra policy eval`."""

import json

import numpy as np
import pytest

import joyra
from conftest import joyra_cli


@pytest.fixture(scope="session")
def g1_policy(tmp_path_factory, keys):
    """A tiny G1 policy: sim demos (`joyra data generate`), 8 steps of train_local, export."""
    root = tmp_path_factory.mktemp("g1")
    out = joyra_cli("data", "generate", "--source", "sim", "--episodes", "1", "--seed", "10000",
                    "--size", "16", "--embodiments", "g1_gripper", "--out", root / "data" / "sim")
    assert out.returncode == 0, out.stderr
    spec = root / "job.toml"
    spec.write_text("""
name = "g1"
seed = 5
run_dir = "run"
[model]
config = "tiny"
[data]
root = "data"
sources = [{ name = "sim" }]
[[stages]]
loss = "flow"
steps = 8
global_batch = 8
micro_batches = 2
lr = { peak = 1e-3, warmup_steps = 2, floor = 1e-4 }
mixture = { weights = { sim = 1.0 } }
[checkpoint]
every_steps = 8
keep_last = 1
[workers]
count = 1
""")
    status = joyra.train_local(spec)
    policy_dir = root / "policy"
    joyra.export_policy(status["last_checkpoint"], policy_dir, keys[0])
    return policy_dir


def run_episode(policy, sim, task, eval_seed, trial_seed):
    """The control loop of `joyra policy eval`, in Python."""
    policy.reset(noise_seed=joyra.eval_noise_seed(task, eval_seed, trial_seed))
    obs, info = sim.reset(seed=trial_seed)
    queue, nxt, executed = [], 0, 0
    for _ in range(sim.max_ticks):
        if nxt >= len(queue) or executed >= policy.n_action_steps:
            queue = policy.act(obs["images"], obs["state"], obs["instruction"])
            nxt, executed = 0, 0
        action = queue[nxt]
        nxt, executed = nxt + 1, executed + 1
        policy.executed(obs["state"], action)
        obs, reward, terminated, truncated, info = sim.step(action)
        if terminated or truncated:
            break
    return info


def test_sim_g1_with_a_policy_matches_joyra_eval(g1_policy, keys, tmp_path):
    task, seed = "cup", 0
    results = joyra.evaluate(g1_policy, keys[1], tasks=[task], trials=1, seed=seed)
    trial = results["tasks"][0]["trials"][0] if "tasks" in results else None
    assert trial is not None, json.dumps(results)[:2000]
    policy = joyra.Policy.load(g1_policy, keys[1], embodiment="g1_gripper")
    sim = joyra.SimG1.for_policy(policy, task, "easy")
    info = run_episode(policy, sim, task, seed, trial["seed"])
    assert info["success"] == trial["success"]
    assert info["tick"] == trial["ticks"]
    assert info["score"] == pytest.approx(trial["score"])
    # The CLI's report says the same.
    out = joyra_cli("policy", "eval", g1_policy, "--key", keys[1], "--tasks", task,
                    "--setting", "easy", "--trials", "1", "--seed", seed, "--out", tmp_path / "r",
                    "--no-record")
    assert out.returncode == 0, out.stderr
    cli = json.loads((tmp_path / "r" / "results.json").read_text())
    assert cli["tasks"][0]["trials"][0]["success"] == info["success"]


def test_sim_g1_api_and_gymnasium(tmp_path):
    sim = joyra.SimG1("cup", "easy", image_size=32)
    obs, info = sim.reset(seed=3)
    assert obs["state"].shape == (14,) and obs["images"]["head"].shape == (32, 32, 3)
    assert set(info) >= {"rubric", "score", "success", "tick"}
    obs2, reward, terminated, truncated, info = sim.step(obs["state"])
    assert info["tick"] == 1 and not terminated and not truncated
    assert sim.render().shape == (32, 32, 3) and sim.render().dtype == np.uint8
    with pytest.raises(ValueError, match="frame 1: action: want shape"):
        sim.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="unknown|task"):
        joyra.SimG1("nope")
    gym = pytest.importorskip("gymnasium")
    env = gym.make("joyra/SimG1-cup-easy")
    obs, info = env.reset(seed=1)
    obs, r, term, trunc, info = env.step(obs["state"])
    assert "rubric" in info and env.render().shape == (64, 64, 3)
