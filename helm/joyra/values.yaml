# joyra chart values (docs/cluster.md has them in a table). Render offline:
#   python3 helm/joyra/ci/render_and_lint.py

# The image the Dockerfile at the repository's root builds (`docker build -t REPO:TAG .`).
image:
  repository: joyra
  tag: "0.1.0"
  pullPolicy: IfNotPresent
imagePullSecrets: []

# The zenoh key namespace (several deployments may share one network).
namespace: joyra
# RUST_LOG of every process.
logLevel: "info,zenoh=warn"
# The writable /tmp of every pod (the root filesystem is read-only; iceoryx2 keeps its node
# files in /tmp/iceoryx2).
tmpSizeLimit: 1Gi

coordinator:
  # The zenoh port the coordinator listens on; workers and clients connect to its Service.
  port: 7447
  # zenoh mode: "peer" (workers in peer mode connect to each other directly and the
  # coordinator carries control traffic only), or "router" (with worker.mode "client": every
  # byte goes through the coordinator, for networks where pods cannot reach each other).
  mode: peer
  # Wait this long for a replacement worker before re-forming with fewer (ms).
  replacementGraceMs: 3000
  # Evaluate a succeeded job's final checkpoint here (the spec's [evaluation]).
  evaluate: true
  # Users who may cancel and read every job (`joyra coordinator --admin`).
  admins: []
  # Seconds Kubernetes waits after SIGTERM (the coordinator stops between two ticks).
  termGraceSecs: 30
  # The journal (redb) lives on its own ReadWriteOnce volume so a restarted pod carries on.
  journal:
    size: 1Gi
    storageClassName: ""
  # The coordinator also runs the job-end evaluation (the simulated G1) in a thread.
  resources:
    requests: { cpu: "1", memory: 2Gi }
    limits: { cpu: "2", memory: 8Gi }
  nodeSelector: {}
  tolerations: []

worker:
  # Worker pods (StatefulSet replicas); pod N is <release>-worker-N, its host for rank order.
  pods: 2
  # Ranks (processes) per pod, sharing the pod's /dev/shm (iceoryx2); ids <pod>-0 … <pod>-K.
  # pods × ranksPerPod is the job's W and must be a power of two.
  ranksPerPod: 4
  # zenoh mode: "peer" (each rank listens on the pod IP at port + its index; partners
  # connect directly) or "client" (of the coordinator as router, coordinator.mode "router").
  mode: peer
  # The first rank's listening port (rank k listens on port + k).
  port: 7448
  # The training loop: "model" (the VLA) or "synthetic" (a control-plane rehearsal).
  runner: model
  # SIGTERM: each rank finishes its step, commits a checkpoint and exits within this (s).
  termGraceSecs: 30
  # What Kubernetes waits beyond termGraceSecs before SIGKILL (process exit, log flush).
  termGraceMarginSecs: 5
  # Voluntary disruptions (drains) may take this many worker pods at once (PDB).
  maxUnavailable: 1
  # iceoryx2 shared memory: /dev/shm as a memory-backed emptyDir (counts against memory).
  shm:
    sizeLimit: 4Gi
  # Per pod (all its ranks): the base model at 4 ranks.
  resources:
    requests: { cpu: "8", memory: 24Gi }
    limits: { cpu: "8", memory: 32Gi }
  nodeSelector: {}
  tolerations: []
  # Empty: spread worker pods over nodes where possible.
  affinity: {}

# Shared storage mounted at /data in every pod: datasets, runs, checkpoints.
data:
  # An existing PersistentVolumeClaim (ReadWriteMany) to use instead of creating one.
  existingClaim: ""
  claim:
    create: true
    size: 100Gi
    # A class that provides ReadWriteMany (NFS, CephFS, EFS, Filestore, Azure Files …).
    storageClassName: ""
    accessModes: [ReadWriteMany]
  # Fill `dir` with the simulated world's four sources before the job is submitted.
  generate:
    enabled: true
    dir: /data/datasets/joyra
    tasks: all
    setting: both
    episodes: 2
    seed: 10000
    # Image side in pixels and wrist cameras: what the job's model config reads (base: 128,
    # three cameras).
    size: 128
    wristCameras: true
    resources:
      requests: { cpu: "2", memory: 2Gi }
      limits: { cpu: "4", memory: 4Gi }

# Mutual TLS and access control (docs/security.md): a Secret holding what
# `joyra keys cluster --out <mountPath>` wrote (ca.pem and NAME.pem/.key/.json5 of the
# coordinator, the worker identity and the client identity), mounted at mountPath.
tls:
  enabled: false
  secretName: joyra-tls
  mountPath: /etc/joyra/tls
  # The worker identity every worker pod uses (worker identities are a role).
  workerIdentity: worker
  # The client identity the submit container and the coordinator's probes use.
  clientIdentity: client

# Only this release's pods reach the coordinator and the workers (plus these peers, e.g. a
# namespaceSelector of the clients' namespace, for the coordinator).
networkPolicy:
  enabled: true
  extraFrom: []

# The liveness and readiness probes (`joyra health`).
probes:
  timeoutMs: 5000
  timeoutSeconds: 10
  periodSeconds: 15
  failureThreshold: 4

podSecurityContext:
  runAsNonRoot: true
  runAsUser: 10001
  runAsGroup: 10001
  fsGroup: 10001
  seccompProfile: { type: RuntimeDefault }
securityContext:
  allowPrivilegeEscalation: false
  readOnlyRootFilesystem: true
  privileged: false
  capabilities: { drop: [ALL] }

# The job the chart submits once the data is there, mounted at /etc/joyra/job/job.toml.
# A template: `{{ include "joyra.worldSize" . }}` is worker.pods × worker.ranksPerPod.
# With the defaults it is examples/cluster.toml (the offline check holds them equal).
job:
  submitOnStart: true
  spec: |
    # A cluster job: the `base` model on 8 workers (2 pods × 4 ranks).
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

    [[stages]]
    loss = "nll_flow"
    steps = 30000
    global_batch = 256
    micro_batches = 8
    alpha = 0.5
    lr = { peak = 2e-4, warmup_steps = 1000, floor = 2e-5 }
    [stages.mixture]
    weights = { web = 0.0, human = 0.15, sim = 0.45, real = 0.4 }
    schedules = { web = [[0, 0.0], [10000, 0.1]] }

    [[stages]]
    loss = "flow"
    steps = 10000
    global_batch = 256
    micro_batches = 8
    lr = { peak = 1e-4, warmup_steps = 500, floor = 1e-5 }
    mixture = { weights = { real = 1.0 } }

    [checkpoint]
    dir = "/data/checkpoints/base-cluster"
    every_steps = 500
    keep_last = 3
    keep_best = 2
    best_metric = "loss"

    [evaluation]
    trials = 20
    setting = "hard"

    [promotion]
    min_success = 0.6
    beat_promoted_by = 0.02

    [workers]
    count = {{ include "joyra.worldSize" . }}
    min_count = {{ .Values.worker.ranksPerPod }}
    collective_deadline_ms = 30000
    step_timeout_ms = 600000
    max_restarts = 20
    priority = 0
    queue_timeout_ms = 3600000
