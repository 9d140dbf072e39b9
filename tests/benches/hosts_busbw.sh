#!/usr/bin/env bash
# All-reduce busbw between two simulated hosts (zenoh over a veth pair) and inside one
# (iceoryx2), W = 2, with the bench peer of joyra-worker; beside it, where PyTorch is
# installed, torch.distributed Gloo between the same two hosts
# (benches/peers/gloo_allreduce.py), and memcpy (numpy.copyto). By hand, as root, never in CI:
#   cargo build --release -p joyra-worker --bin joyra-allreduce-peer
#   bash tests/benches/hosts_busbw.sh [target/release/joyra-allreduce-peer] [MiB list]
# busbw = bytes · 2(W−1)/W / seconds (the median of the timed calls); W = 2 makes it bytes/s.
set -euo pipefail
peer=${1:-target/release/joyra-allreduce-peer}
mib=${2:-1,16,64,256}
tag=jb-$$
out=$(mktemp -d)
cleanup() {
    ip netns del "$tag-a" 2>/dev/null || true
    ip netns del "$tag-b" 2>/dev/null || true
    rm -rf "$out"
}
trap cleanup EXIT
ip netns add "$tag-a"
ip netns add "$tag-b"
ip link add eth0 netns "$tag-a" type veth peer name eth0 netns "$tag-b"
ip -n "$tag-a" addr add 10.78.0.1/24 dev eth0
ip -n "$tag-b" addr add 10.78.0.2/24 dev eth0
for ns in "$tag-a" "$tag-b"; do
    ip -n "$ns" link set eth0 up
    ip -n "$ns" link set lo up
done
common=(--world 2 --bench-mib "$mib" --iters 5 --max-len $((256 << 18)) --deadline-ms 120000)
# zenoh between the hosts.
ip netns exec "$tag-b" "$peer" --transport zenoh --group z --rank 1 --addrs 10.78.0.1,10.78.0.2 \
    "${common[@]}" --out "$out/z1.jsonl" >/dev/null &
ip netns exec "$tag-a" "$peer" --transport zenoh --group z --rank 0 --addrs 10.78.0.1,10.78.0.2 \
    "${common[@]}" --out "$out/z0.jsonl" >/dev/null
wait
# iceoryx2 inside one host.
"$peer" --transport iceoryx2 --group "i$$" --rank 1 "${common[@]}" --out "$out/i1.jsonl" >/dev/null &
"$peer" --transport iceoryx2 --group "i$$" --rank 0 "${common[@]}" --out "$out/i0.jsonl" >/dev/null
wait
gloo=$(dirname "$0")/../../benches/peers/gloo_allreduce.py
if python3 -c "import torch" 2>/dev/null; then
    g=(--world 2 --addr 10.78.0.1 --port 29511 --mib "$mib" --iters 5)
    ip netns exec "$tag-b" python3 "$gloo" --rank 1 "${g[@]}" --out "$out/g1.jsonl" &
    ip netns exec "$tag-a" python3 "$gloo" --rank 0 "${g[@]}" --out "$out/g0.jsonl"
    wait
fi
python3 "$gloo" --memcpy --mib "$mib" --iters 5 --out "$out/m0.jsonl"
python3 - "$out" <<'PY'
import json, os, statistics, sys
d = sys.argv[1]
print("| transport | MiB | median s | busbw GB/s |")
print("| --- | --- | --- | --- |")
runs = [("zenoh, 2 hosts", "z0.jsonl"), ("iceoryx2, 1 host", "i0.jsonl"),
        ("Gloo, 2 hosts", "g0.jsonl"), ("memcpy (bytes copied / s)", "m0.jsonl")]
for name, f in runs:
    if not os.path.exists(f"{d}/{f}"):
        continue
    for line in open(f"{d}/{f}"):
        r = json.loads(line)
        s = statistics.median(r["seconds"])
        print(f"| {name} | {r['mib']} | {s:.4f} | {r['mib'] * 2**20 / s / 1e9:.2f} |")
PY
