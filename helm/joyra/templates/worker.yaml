# Workers: a StatefulSet of pods, each one `joyra worker --ranks N` process that runs N ranks
# (ids <pod>-0 … <pod>-<N-1>, host <pod>): ranks of a pod all-reduce over iceoryx2 through the
# pod's memory-backed /dev/shm, pods over zenoh, directly (peer mode: each rank listens on the
# pod IP, port + its index). pods × ranks is the job's W (`joyra.worldSize`).
{{- $w := include "joyra.worldSize" . }}
{{- $proto := include "joyra.proto" . }}
apiVersion: v1
kind: Service
metadata:
  name: {{ include "joyra.fullname" . }}-worker
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/instance: {{ .Release.Name }}
    app.kubernetes.io/component: worker
  ports:
    {{- range $k := until (int .Values.worker.ranksPerPod) }}
    - name: zenoh-{{ $k }}
      port: {{ add $.Values.worker.port $k }}
      protocol: TCP
    {{- end }}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: {{ include "joyra.fullname" . }}-worker
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  serviceName: {{ include "joyra.fullname" . }}-worker
  replicas: {{ .Values.worker.pods }}
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/instance: {{ .Release.Name }}
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        {{- include "joyra.labels" . | nindent 8 }}
        app.kubernetes.io/component: worker
      annotations:
        joyra.dev/world-size: {{ $w | quote }}
    spec:
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        {{- include "joyra.podSecurityContext" . | nindent 8 }}
      # SIGTERM (a preemption, a drain): each rank finishes its step, commits a checkpoint
      # and exits 0 within --term-grace-secs; Kubernetes waits that long plus a margin.
      terminationGracePeriodSeconds: {{ add .Values.worker.termGraceSecs .Values.worker.termGraceMarginSecs }}
      {{- with .Values.worker.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.worker.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      affinity:
        {{- if .Values.worker.affinity }}
        {{- toYaml .Values.worker.affinity | nindent 8 }}
        {{- else }}
        # Spread worker pods over nodes where the scheduler can.
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/instance: {{ .Release.Name }}
                    app.kubernetes.io/component: worker
        {{- end }}
      containers:
        - name: worker
          {{- include "joyra.image" . | nindent 10 }}
          command: ["joyra"]
          # $(VAR) is expanded by Kubernetes from the env below.
          args:
            - worker
            - --ranks={{ .Values.worker.ranksPerPod }}
            - --id=$(POD_NAME)
            - --host=$(POD_NAME)
            - --mode={{ .Values.worker.mode }}
            {{- if eq .Values.worker.mode "peer" }}
            - --listen={{ $proto }}/$(POD_IP):{{ .Values.worker.port }}
            {{- end }}
            - --connect={{ include "joyra.coordinatorEndpoint" . }}
            - --namespace={{ .Values.namespace }}
            - --runner={{ .Values.worker.runner }}
            - --term-grace-secs={{ .Values.worker.termGraceSecs }}
            {{- if .Values.tls.enabled }}
            - --zenoh-config={{ .Values.tls.mountPath }}/{{ .Values.tls.workerIdentity }}.json5
            {{- end }}
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
            - name: HOSTNAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RUST_LOG
              value: {{ .Values.logLevel | quote }}
          ports:
            {{- range $k := until (int .Values.worker.ranksPerPod) }}
            - name: zenoh-{{ $k }}
              containerPort: {{ add $.Values.worker.port $k }}
              protocol: TCP
            {{- end }}
          # `joyra health` asks every rank of the pod: through the rank's own listener (peer
          # mode), or through the coordinator (client mode).
          {{- $probe := printf "exec joyra health --namespace=%s --timeout-ms=%d" .Values.namespace (int .Values.probes.timeoutMs) }}
          {{- range $k := until (int .Values.worker.ranksPerPod) }}
          {{- if eq $.Values.worker.mode "peer" }}
          {{- $probe = printf "%s --connect=%s/${POD_IP}:%d" $probe $proto (int (add $.Values.worker.port $k)) }}
          {{- end }}
          {{- $probe = printf "%s --id=${POD_NAME}-%d" $probe $k }}
          {{- end }}
          {{- if ne .Values.worker.mode "peer" }}
          {{- $probe = printf "%s --mode=client --connect=%s" $probe (include "joyra.coordinatorEndpoint" .) }}
          {{- end }}
          {{- if .Values.tls.enabled }}
          {{- $probe = printf "%s --zenoh-config=%s/%s.json5" $probe .Values.tls.mountPath .Values.tls.workerIdentity }}
          {{- end }}
          readinessProbe:
            exec:
              command: ["/bin/sh", "-c", {{ $probe | quote }}]
            initialDelaySeconds: 2
            periodSeconds: {{ .Values.probes.periodSeconds }}
            timeoutSeconds: {{ .Values.probes.timeoutSeconds }}
          livenessProbe:
            exec:
              command: ["/bin/sh", "-c", {{ $probe | quote }}]
            initialDelaySeconds: 10
            periodSeconds: {{ .Values.probes.periodSeconds }}
            timeoutSeconds: {{ .Values.probes.timeoutSeconds }}
            failureThreshold: {{ .Values.probes.failureThreshold }}
          securityContext:
            {{- include "joyra.securityContext" . | nindent 12 }}
          resources:
            {{- toYaml .Values.worker.resources | nindent 12 }}
          volumeMounts:
            {{- include "joyra.commonMounts" . | nindent 12 }}
            - name: dshm
              mountPath: /dev/shm
      volumes:
        # iceoryx2's segments: a memory-backed /dev/shm that holds the largest gradient bucket
        # several times over (too small a one kills publishers with SIGBUS). It counts
        # against the pod's memory limit.
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: {{ .Values.worker.shm.sizeLimit }}
        {{- include "joyra.commonVolumes" . | nindent 8 }}
