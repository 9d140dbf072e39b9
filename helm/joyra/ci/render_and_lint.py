#!/usr/bin/env python3
"""Render and lint the joyra Helm chart offline, validate every manifest strictly, and check the
job spec it embeds with `joyra job validate`.

Needs PyPI `helm-python-sdk` (the Helm v4 SDK, no helm binary) and `kubernetes-validate`:
    pip install helm-python-sdk kubernetes-validate
    python3 helm/joyra/ci/render_and_lint.py [--kube-version 1.30.0] [--out DIR] [--joyra BIN]
It renders four configurations (the defaults, 4 pods x 2 ranks, TLS on, client mode through the
router), and exits non-zero, naming the configuration, file and problem, on any lint message
of severity warning or worse, any schema violation, a missing manifest, a container without
the hardening the chart promises, or an embedded job spec that `joyra job validate` refuses.
The defaults' job spec must equal examples/cluster.toml (so that example schedules on them).
`joyra` is $JOYRA_BIN, else $CARGO_TARGET_DIR (or target)/release/joyra, else `joyra` on PATH (CI builds it first).

    python3 helm/joyra/ci/render_and_lint.py --emit-json VALUES.json [--name N --namespace NS]
prints the manifests rendered with those values as one JSON list and checks nothing
(tests/tests/chart.rs runs what it prints).
"""
import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import tomllib

import helm_python
import yaml

CHART = pathlib.Path(__file__).resolve().parent.parent
REPO = CHART.parent.parent

CONFIGS = {
    "defaults": {},
    "4x2": {"worker": {"pods": 4, "ranksPerPod": 2}},
    "tls": {"tls": {"enabled": True}},
    "router": {"coordinator": {"mode": "router"}, "worker": {"mode": "client"}},
}


def render(values: dict, name: str = "joyra", namespace: str = "ml") -> dict:
    """The chart's templates rendered with `values`: file name -> text."""
    return helm_python.Chart.load(str(CHART)).render(values, name=name, namespace=namespace)


def manifests(rendered: dict) -> list:
    """The YAML documents of the rendered templates, as (file name, document)."""
    docs = []
    for name, text in sorted(rendered.items()):
        if not name.endswith(".yaml") or not text.strip():
            continue
        for d in yaml.safe_load_all(text):
            if d:
                docs.append((name, d))
    return docs


def joyra_bin() -> str | None:
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR") or REPO / "target")
    for cand in (os.environ.get("JOYRA_BIN"), str(target / "release" / "joyra")):
        if cand and pathlib.Path(cand).is_file():
            return cand
    return shutil.which("joyra")


def pod_specs(docs):
    """(kind/name, pod template spec) of every workload."""
    for _, d in docs:
        if d["kind"] in ("StatefulSet", "Job", "Deployment"):
            yield f"{d['kind']}/{d['metadata']['name']}", d["spec"]["template"]["spec"]


def check_hardening(docs, problems):
    for where, spec in pod_specs(docs):
        psc = spec.get("securityContext") or {}
        if not psc.get("runAsNonRoot") or not psc.get("runAsUser"):
            problems.append(f"{where}: the pod must run as a non-root user (securityContext)")
        for c in spec["containers"]:
            at = f"{where} container {c['name']}"
            sc = c.get("securityContext") or {}
            if not sc.get("readOnlyRootFilesystem"):
                problems.append(f"{at}: readOnlyRootFilesystem must be true")
            if sc.get("allowPrivilegeEscalation") is not False:
                problems.append(f"{at}: allowPrivilegeEscalation must be false")
            if "ALL" not in ((sc.get("capabilities") or {}).get("drop") or []):
                problems.append(f"{at}: capabilities must drop ALL")
            r = c.get("resources") or {}
            if not r.get("requests") or not r.get("limits"):
                problems.append(f"{at}: resources need requests and limits")
            mounts = {m["mountPath"] for m in c.get("volumeMounts") or []}
            if "/tmp" not in mounts:
                problems.append(f"{at}: a writable /tmp (the root filesystem is read-only)")
            if c["name"] in ("coordinator", "worker"):
                for probe in ("livenessProbe", "readinessProbe"):
                    cmd = " ".join(((c.get(probe) or {}).get("exec") or {}).get("command") or [])
                    if "joyra health" not in cmd and not cmd.startswith("joyra health"):
                        problems.append(f"{at}: {probe} must run `joyra health`, has {cmd!r}")


def arg(args, flag):
    for a in args:
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def check_config(label, values, docs, out, problems, joyra):
    kinds = {(d["kind"], d["metadata"]["name"]) for _, d in docs}
    want = {
        ("StatefulSet", "joyra-coordinator"), ("StatefulSet", "joyra-worker"),
        ("Service", "joyra-coordinator"), ("Service", "joyra-worker"), ("ConfigMap", "joyra-job"),
        ("PersistentVolumeClaim", "joyra-data"), ("Job", "joyra-data-1"),
        ("PodDisruptionBudget", "joyra-worker"), ("NetworkPolicy", "joyra-coordinator"),
    }
    if not want <= kinds:
        problems.append(f"missing manifests: {sorted(want - kinds)}")
    check_hardening(docs, problems)
    w = values.get("worker", {})
    pods, ranks = w.get("pods", 2), w.get("ranksPerPod", 4)
    tls = values.get("tls", {}).get("enabled", False)
    for _, d in docs:
        if d["kind"] == "StatefulSet" and d["metadata"]["name"] == "joyra-worker":
            spec = d["spec"]["template"]["spec"]
            shm = [v for v in spec["volumes"] if v["name"] == "dshm"]
            if not shm or shm[0]["emptyDir"].get("medium") != "Memory" or not shm[0]["emptyDir"].get("sizeLimit"):
                problems.append("worker: /dev/shm must be emptyDir {medium: Memory, sizeLimit}")
            if d["spec"]["replicas"] != pods:
                problems.append(f"worker: replicas {d['spec']['replicas']} != {pods}")
            c = spec["containers"][0]
            if arg(c["args"], "--ranks") != str(ranks):
                problems.append(f"worker: --ranks is {arg(c['args'], '--ranks')}, want {ranks}")
            grace = int(arg(c["args"], "--term-grace-secs") or 0)
            if spec.get("terminationGracePeriodSeconds", 30) < grace:
                problems.append(f"worker: terminationGracePeriodSeconds below --term-grace-secs {grace}")
            if arg(c["args"], "--runner") != "model":
                problems.append("worker: --runner must be model by default")
        if tls and d["kind"] == "StatefulSet":
            spec = d["spec"]["template"]["spec"]
            if not any("secret" in v for v in spec["volumes"]):
                problems.append(f"{d['metadata']['name']}: TLS on but no Secret volume")
            for c in spec["containers"]:
                text = " ".join(c.get("args") or [])
                if "--zenoh-config=" not in text or "tls/" not in text:
                    problems.append(f"{d['metadata']['name']}/{c['name']}: TLS on but no --zenoh-config / tls/ endpoint")
    cm = [d for _, d in docs if d["kind"] == "ConfigMap" and d["metadata"]["name"] == "joyra-job"]
    if not cm:
        return
    spec_path = out / "job.toml"
    spec_path.write_text(cm[0]["data"]["job.toml"])
    spec = tomllib.loads(spec_path.read_text())
    if spec["workers"]["count"] != pods * ranks:
        problems.append(f"job.toml: workers.count {spec['workers']['count']} != {pods} pods x {ranks} ranks")
    if joyra is None:
        problems.append("cannot validate the embedded job spec: no joyra binary (build it: "
                        "`cargo build --release -p joyra-coordinator --bin joyra`, or set JOYRA_BIN)")
    else:
        r = subprocess.run([joyra, "job", "validate", str(spec_path)], capture_output=True, text=True)
        if r.returncode != 0:
            problems.append(f"{spec_path}: joyra job validate refused it: {r.stderr.strip()}")
        else:
            print(f"  {label}: {r.stderr.strip().splitlines()[-1]}")
    if label == "defaults":
        example = tomllib.loads((REPO / "examples" / "cluster.toml").read_text())
        if example != spec:
            diff = sorted(k for k in set(example) | set(spec) if example.get(k) != spec.get(k))
            problems.append(f"examples/cluster.toml differs from the chart's default job in {diff}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kube-version", default="1.30.0")
    ap.add_argument("--out", default=None, help="keep the rendered manifests here")
    ap.add_argument("--emit-json", default=None, metavar="VALUES.json",
                    help="print the manifests rendered with these values as JSON; check nothing")
    ap.add_argument("--name", default="joyra")
    ap.add_argument("--namespace", default="ml")
    args = ap.parse_args()

    if args.emit_json:
        values = json.loads(pathlib.Path(args.emit_json).read_text())
        docs = manifests(render(values, name=args.name, namespace=args.namespace))
        json.dump([d for _, d in docs], sys.stdout)
        return 0

    lint = helm_python.chart.lint(str(CHART), strict=True, kube_version=args.kube_version)
    messages = lint.get("messages") or []
    bad = [m for m in messages if str(m.get("severity", "")).lower() not in ("info", "1", "")]
    for m in messages:
        print(f"lint: {m}", file=sys.stderr)
    if bad or lint.get("errors"):
        print(f"lint failed: {bad or lint.get('errors')}", file=sys.stderr)
        return 1

    joyra = joyra_bin()
    root = pathlib.Path(args.out or tempfile.mkdtemp(prefix="joyra-chart-"))
    failed = 0
    for label, values in CONFIGS.items():
        out = root / label
        out.mkdir(parents=True, exist_ok=True)
        problems = []
        rendered = render(values)
        for name, text in sorted(rendered.items()):
            if not name.endswith(".yaml") or not text.strip():
                continue
            path = out / pathlib.Path(name).name
            path.write_text(text)
            r = subprocess.run(
                [sys.executable, "-m", "kubernetes_validate", "--strict", "-k", args.kube_version, str(path)],
                capture_output=True, text=True,
            )
            if r.returncode != 0:
                problems.append(f"{path}: kubernetes-validate failed:\n{r.stdout}{r.stderr}")
        docs = manifests(rendered)
        check_config(label, values, docs, out, problems, joyra)
        for p in problems:
            print(f"{label}: {p}", file=sys.stderr)
        failed += bool(problems)
        print(f"rendered {len(docs)} manifests ({label}: {json.dumps(values)}) into {out}: "
              f"{'FAILED' if problems else 'ok'}")
    # Values the schema or the templates must refuse, each with its reason.
    for values, why in (
        ({"worker": {"pods": 3}}, "must be a power of two"),
        ({"worker": {"mode": "bogus"}}, "/worker/mode"),
        ({"worker": {"runner": "fast"}}, "/worker/runner"),
    ):
        try:
            render(values)
            print(f"{json.dumps(values)} rendered; it must be refused ({why})", file=sys.stderr)
            failed += 1
        except Exception as e:  # the SDK's render errors
            if why not in str(e):
                print(f"{json.dumps(values)}: refused without naming {why!r}: {e}", file=sys.stderr)
                failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
