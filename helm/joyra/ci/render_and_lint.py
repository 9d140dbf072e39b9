#!/usr/bin/env python3
"""Render and lint the joyra Helm chart offline, then validate every manifest strictly.

Needs PyPI `helm-python-sdk` (the Helm v4 SDK, no helm binary) and `kubernetes-validate`:
    pip install helm-python-sdk kubernetes-validate
    python3 helm/joyra/ci/render_and_lint.py [--kube-version 1.30.0] [--out DIR]
Exits non-zero, naming the file and the problem, on any lint message of severity warning or
worse, any schema violation, or a manifest the chart's contract requires that is missing.
"""
import argparse
import pathlib
import subprocess
import sys
import tempfile

import helm_python
import yaml

CHART = pathlib.Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kube-version", default="1.30.0")
    ap.add_argument("--out", default=None, help="keep the rendered manifests here")
    args = ap.parse_args()

    lint = helm_python.chart.lint(str(CHART), strict=True, kube_version=args.kube_version)
    messages = lint.get("messages") or []
    bad = [m for m in messages if str(m.get("severity", "")).lower() not in ("info", "1", "")]
    for m in messages:
        print(f"lint: {m}", file=sys.stderr)
    if bad or lint.get("errors"):
        print(f"lint failed: {bad or lint.get('errors')}", file=sys.stderr)
        return 1

    chart = helm_python.Chart.load(str(CHART))
    failures = 0
    for replicas in (1, 4):
        rendered = chart.render({"worker": {"replicas": replicas}}, name="joyra", namespace="ml")
        out = pathlib.Path(args.out or tempfile.mkdtemp(prefix="joyra-chart-")) / f"w{replicas}"
        out.mkdir(parents=True, exist_ok=True)
        docs = []
        for name, text in sorted(rendered.items()):
            if not name.endswith(".yaml") or not text.strip():
                continue
            path = out / pathlib.Path(name).name
            path.write_text(text)
            for d in yaml.safe_load_all(text):
                if d:
                    docs.append((path, d))
            r = subprocess.run(
                [sys.executable, "-m", "kubernetes_validate", "--strict", "-k", args.kube_version, str(path)],
                capture_output=True, text=True,
            )
            if r.returncode != 0:
                failures += 1
                print(f"{path}: kubernetes-validate failed:\n{r.stdout}{r.stderr}", file=sys.stderr)
        kinds = {(d["kind"], d["metadata"]["name"]) for _, d in docs}
        want = {
            ("StatefulSet", "joyra-coordinator"), ("StatefulSet", "joyra-worker"),
            ("Service", "joyra-coordinator"), ("Service", "joyra-worker"), ("ConfigMap", "joyra-job"),
        }
        if not want <= kinds:
            failures += 1
            print(f"missing manifests: {sorted(want - kinds)}", file=sys.stderr)
        for path, d in docs:
            if d["kind"] == "StatefulSet" and d["metadata"]["name"] == "joyra-worker":
                spec = d["spec"]["template"]["spec"]
                shm = [v for v in spec["volumes"] if v["name"] == "dshm"]
                if not shm or shm[0]["emptyDir"].get("medium") != "Memory" or not shm[0]["emptyDir"].get("sizeLimit"):
                    failures += 1
                    print(f"{path}: /dev/shm must be emptyDir {{medium: Memory, sizeLimit}}", file=sys.stderr)
                if d["spec"]["replicas"] != replicas:
                    failures += 1
                    print(f"{path}: replicas {d['spec']['replicas']} != {replicas}", file=sys.stderr)
        print(f"rendered {len(docs)} manifests with {replicas} worker(s) into {out}: "
              f"{'ok' if failures == 0 else 'FAILED'}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
