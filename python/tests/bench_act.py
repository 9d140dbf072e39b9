"""Policy.act's overhead over the Rust call it wraps, in µs (a figure, not a test).

    python python/tests/bench_act.py
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

import joyra  # noqa: E402
import toy  # noqa: E402


def main(n=200):
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        toy.write_demos(root / "data", 4)
        (root / "job.toml").write_text(toy.JOB.format(steps=4))
        st = joyra.train_local(root / "job.toml")
        sk, pk = joyra.generate_keys(root / "keys")
        joyra.export_policy(st["last_checkpoint"], root / "policy", sk)
        policy = joyra.Policy.load(root / "policy", pk, embodiment=toy.toy_arm())
        images, state, _, _ = toy.demo(0)[0]
        for _ in range(10):
            policy.act(images, state, "pick")
        # Interleaved rounds, the best of each: the machine is shared and noisy.
        rust, py = [], []
        for _ in range(7):
            rust.append(policy.time_rust_act(images, state, "pick", n))
            t0 = time.perf_counter()
            for i in range(n):
                policy.reset(noise_seed=i)
                policy.act(images, state, "pick")
            py.append((time.perf_counter() - t0) * 1e6 / n)
        rust_us, py_us = min(rust), min(py)
        print(f"Rust Policy::act {rust_us:.1f} µs, joyra.Policy.act {py_us:.1f} µs, "
              f"overhead {py_us - rust_us:.1f} µs per call ({n} calls, 1 camera 32x32, 4-D)")
        assert np.isfinite(py_us)


if __name__ == "__main__":
    main()
