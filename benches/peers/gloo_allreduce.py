#!/usr/bin/env python3
"""One rank of a torch.distributed Gloo all-reduce benchmark, beside joyra's bench peer.

By hand only, never in CI (it needs PyTorch). Same output as `joyra-allreduce-peer
--bench-mib`: rank 0 writes one JSON line per size, {"mib": M, "seconds": [...]}, the wall
time of each timed all-reduce of M MiB of float32 after a one-element call that lines the
ranks up. busbw = bytes * 2(W-1)/W / seconds.

    python3 benches/peers/gloo_allreduce.py --rank R --world 2 --addr 10.78.0.1 \
        --port 29500 --mib 1,16,64,256 --iters 5 --out gloo.jsonl
    python3 benches/peers/gloo_allreduce.py --memcpy --mib 1,16,64,256 --out memcpy.jsonl

`--memcpy` times numpy.copyto of the same sizes instead (one process): the memory-bandwidth
ceiling of a same-host transport.
"""

import argparse
import json
import os
import time

WARMUP = 2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rank", type=int, default=0)
    p.add_argument("--world", type=int, default=2)
    p.add_argument("--addr", default="127.0.0.1", help="rank 0's address")
    p.add_argument("--port", type=int, default=29500)
    p.add_argument("--mib", default="1,16,64,256")
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--memcpy", action="store_true")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    sizes = [int(m) for m in a.mib.split(",") if m]
    lines = []
    if a.memcpy:
        import numpy as np

        for mib in sizes:
            src = np.random.default_rng(0).random(mib * 2**18, dtype=np.float32)
            dst = np.empty_like(src)
            times = []
            for i in range(a.iters + WARMUP):
                t = time.perf_counter()
                np.copyto(dst, src)
                if i >= WARMUP:
                    times.append(time.perf_counter() - t)
            lines.append({"mib": mib, "seconds": times})
    else:
        import torch
        import torch.distributed as dist

        torch.set_num_threads(a.threads)
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "eth0")
        dist.init_process_group(
            "gloo",
            init_method=f"tcp://{a.addr}:{a.port}",
            rank=a.rank,
            world_size=a.world,
        )
        one = torch.zeros(1)
        for mib in sizes:
            buf = torch.rand(mib * 2**18, dtype=torch.float32)
            times = []
            for i in range(a.iters + WARMUP):
                dist.all_reduce(one)
                t = time.perf_counter()
                dist.all_reduce(buf)
                if i >= WARMUP:
                    times.append(time.perf_counter() - t)
                buf.mul_(0.5)
            lines.append({"mib": mib, "seconds": times})
        dist.destroy_process_group()
    if a.rank == 0:
        with open(a.out, "w") as f:
            for line in lines:
                f.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
