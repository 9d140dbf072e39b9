"""A robot the Rust code has never heard of, and a scripted task for it.

The robot: a 4-D arm (xyz in metres + a gripper opening 0..1) and one 32x32 camera, at
10 Hz. The task: reach the red marker, close the gripper on it. The marker's place in the
image says where the target is, so a policy has something to read from the pixels.
"""

import numpy as np

import joyra

SIZE = 32
FRAMES = 24
HZ = 10.0

JOB = """
name = "toy-arm"
seed = 3
run_dir = "run"

[model]
config = "tiny"
overrides = {{ backbone.n_cameras = 1 }}

[data]
root = "data"
sources = [{{ name = "real" }}]

[[stages]]
loss = "flow"
steps = {steps}
global_batch = 8
micro_batches = 2
lr = {{ peak = 1e-3, warmup_steps = 2, floor = 1e-4 }}
mixture = {{ weights = {{ real = 1.0 }} }}

[checkpoint]
every_steps = {steps}
keep_last = 1

[workers]
count = 1
"""


def toy_arm():
    """The declared embodiment: x, y, z on the right arm's pose slots, the gripper on its own."""
    return joyra.Embodiment(
        "toy_arm",
        action=[
            ("x", "right_arm_pose.x", "m"),
            ("y", "right_arm_pose.y", "m"),
            ("z", "right_arm_pose.z", "m"),
            ("gripper", "right_gripper", "0..1"),
        ],
        cameras=[joyra.Camera("front", SIZE, SIZE)],
        control_hz=HZ,
    )


def frame(target, hand):
    """The camera's view: grey table, red marker at the target, blue dot at the hand."""
    img = np.full((SIZE, SIZE, 3), 90, np.uint8)

    def px(p):
        u = int(np.clip((p[0] + 0.3) / 0.6 * (SIZE - 1), 0, SIZE - 1))
        v = int(np.clip((p[1] + 0.3) / 0.6 * (SIZE - 1), 0, SIZE - 1))
        return v, u

    v, u = px(target)
    img[max(v - 2, 0):v + 2, max(u - 2, 0):u + 2] = (220, 30, 30)
    v, u = px(hand)
    img[max(v - 1, 0):v + 1, max(u - 1, 0):u + 1] = (30, 30, 220)
    return img


def demo(seed):
    """One scripted episode: (images, state, action, subtask) per frame."""
    rng = np.random.default_rng(seed)
    target = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 0.05])
    hand = np.array([0.0, 0.0, 0.25])
    grip = 1.0
    out = []
    for k in range(FRAMES):
        state = np.array([*hand, grip], np.float32)
        step = np.clip(target - hand, -0.04, 0.04)
        nxt = hand + step
        close = np.linalg.norm(target - hand) < 0.02 or k >= FRAMES - 4
        g = 0.0 if close else 1.0
        action = np.array([*nxt, g], np.float32)
        sub = "close the gripper" if close else "reach the marker"
        out.append(({"front": frame(target, hand)}, state, action, sub))
        hand, grip = nxt, g
    return out


def write_demos(data_dir, n, seed0=0):
    """Write `n` episodes under `data_dir/real/` with EpisodeWriter."""
    real = data_dir / "real"
    real.mkdir(parents=True, exist_ok=True)
    emb = toy_arm()
    for i in range(n):
        with joyra.EpisodeWriter(real / f"ep{i:03d}.mcap", emb, "pick up the red marker",
                                 task="marker", seed=seed0 + i) as w:
            for images, state, action, sub in demo(seed0 + i):
                w.add_frame(images=images, state=state, action=action, subtask=sub)
    return real
