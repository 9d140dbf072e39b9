# joyra chart values. Render offline: python3 helm/joyra/ci/render_and_lint.py

image:
  repository: joyra
  tag: "0.1.0"
  pullPolicy: IfNotPresent

# The zenoh key namespace (several deployments may share one network).
namespace: joyra

coordinator:
  # The zenoh endpoint the coordinator listens on; workers and clients connect to it.
  port: 7447
  # zenoh mode of the coordinator: "router" lets workers run as clients of it.
  mode: router
  # Wait this long for a replacement worker before re-forming with fewer (ms).
  replacementGraceMs: 3000
  # The journal (redb) lives on this volume so a restarted pod carries jobs on.
  journal:
    size: 1Gi
    storageClassName: ""
  resources:
    requests: { cpu: 500m, memory: 512Mi }
    limits: { cpu: "1", memory: 1Gi }

worker:
  # Replicas of the worker StatefulSet; pod ordinal N gets worker id joyra-worker-N.
  replicas: 2
  # zenoh mode of workers: "client" of the coordinator's router (every gradient byte between
  # pods goes through the coordinator), or "peer": each worker listens on its pod IP and its
  # partners connect to it directly (they learn the address from the coordinator by gossip).
  mode: client
  # The training loop ("synthetic" until the model runner is wired in).
  runner: synthetic
  # iceoryx2 shared memory: /dev/shm as a memory-backed emptyDir. It must hold the largest
  # gradient bucket several times over (a too-small /dev/shm kills publishers with SIGBUS).
  shm:
    sizeLimit: 2Gi
  resources:
    requests: { cpu: "2", memory: 4Gi }
    limits: { cpu: "2", memory: 8Gi }

# Shared storage for datasets, runs and checkpoints, mounted at /data in every pod.
data:
  # An existing PersistentVolumeClaim (ReadWriteMany); empty = an emptyDir (testing only).
  existingClaim: ""

# The job spec mounted from a ConfigMap at /etc/joyra/job.toml (submit it with
# `joyra job submit /etc/joyra/job.toml --connect tcp/<release>-coordinator:7447`).
job:
  submitOnStart: true
  spec: |
    name = "base-cluster"
    seed = 1
    run_dir = "/data/runs/base-cluster"
    [model]
    config = "base"
    [data]
    root = "/data/datasets/joyra"
    sources = [{ name = "web" }, { name = "human" }, { name = "sim" }, { name = "real" }]
    [[stages]]
    loss = "nll"
    steps = 20000
    global_batch = 256
    micro_batches = 8
    lr = { peak = 3e-4, warmup_steps = 1000, floor = 3e-5 }
    mixture = { weights = { web = 0.3, human = 0.2, sim = 0.5 } }
    [workers]
    count = 2
    min_count = 1
