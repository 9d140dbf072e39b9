# The coordinator: the zenoh endpoint workers and clients connect to, the job journal (redb
# on its own ReadWriteOnce volume), and, beside it, a container that submits the chart's job.
# Workers run as zenoh peers that listen on their pod IP: the coordinator tells them each
# other's listeners (gossip) and they connect directly, so gradients go pod to pod and the
# coordinator sees control traffic only (tests/tests/chart.rs measures it).
apiVersion: v1
kind: Service
metadata:
  name: {{ include "joyra.fullname" . }}-coordinator
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/instance: {{ .Release.Name }}
    app.kubernetes.io/component: coordinator
  ports:
    - name: zenoh
      port: {{ .Values.coordinator.port }}
      targetPort: zenoh
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: {{ include "joyra.fullname" . }}-coordinator
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: coordinator
spec:
  serviceName: {{ include "joyra.fullname" . }}-coordinator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/instance: {{ .Release.Name }}
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        {{- include "joyra.labels" . | nindent 8 }}
        app.kubernetes.io/component: coordinator
      annotations:
        checksum/job: {{ tpl .Values.job.spec . | sha256sum }}
    spec:
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        {{- include "joyra.podSecurityContext" . | nindent 8 }}
      # The coordinator leaves its loop between two ticks on SIGTERM (its journal is always
      # committed); a job-end evaluation in flight is journalled and re-run on restart.
      terminationGracePeriodSeconds: {{ .Values.coordinator.termGraceSecs }}
      {{- with .Values.coordinator.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.coordinator.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      containers:
        - name: coordinator
          {{- include "joyra.image" . | nindent 10 }}
          command: ["joyra"]
          args:
            - coordinator
            - --mode={{ .Values.coordinator.mode }}
            - --listen={{ include "joyra.proto" . }}/0.0.0.0:{{ .Values.coordinator.port }}
            - --namespace={{ .Values.namespace }}
            - --state-dir=/var/lib/joyra
            - --replacement-grace-ms={{ .Values.coordinator.replacementGraceMs }}
            - --storage-root=/data
            {{- if not .Values.coordinator.evaluate }}
            - --no-evaluate
            {{- end }}
            {{- range .Values.coordinator.admins }}
            - --admin={{ . }}
            {{- end }}
            {{- if .Values.tls.enabled }}
            - --zenoh-config={{ .Values.tls.mountPath }}/coordinator.json5
            {{- end }}
          env:
            - name: HOSTNAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RUST_LOG
              value: {{ .Values.logLevel | quote }}
          ports:
            - name: zenoh
              containerPort: {{ .Values.coordinator.port }}
              protocol: TCP
          # `joyra health` asks the coordinator's own health queryable over zenoh.
          readinessProbe:
            exec:
              command:
                - joyra
                - health
                - --namespace={{ .Values.namespace }}
                - --connect={{ include "joyra.proto" . }}/127.0.0.1:{{ .Values.coordinator.port }}
                - --id=coordinator
                - --timeout-ms={{ .Values.probes.timeoutMs }}
                {{- if .Values.tls.enabled }}
                - --zenoh-config={{ .Values.tls.mountPath }}/{{ .Values.tls.clientIdentity }}.json5
                {{- end }}
            initialDelaySeconds: 2
            periodSeconds: {{ .Values.probes.periodSeconds }}
            timeoutSeconds: {{ .Values.probes.timeoutSeconds }}
          livenessProbe:
            exec:
              command:
                - joyra
                - health
                - --namespace={{ .Values.namespace }}
                - --connect={{ include "joyra.proto" . }}/127.0.0.1:{{ .Values.coordinator.port }}
                - --id=coordinator
                - --timeout-ms={{ .Values.probes.timeoutMs }}
                {{- if .Values.tls.enabled }}
                - --zenoh-config={{ .Values.tls.mountPath }}/{{ .Values.tls.clientIdentity }}.json5
                {{- end }}
            initialDelaySeconds: 10
            periodSeconds: {{ .Values.probes.periodSeconds }}
            timeoutSeconds: {{ .Values.probes.timeoutSeconds }}
            failureThreshold: {{ .Values.probes.failureThreshold }}
          securityContext:
            {{- include "joyra.securityContext" . | nindent 12 }}
          resources:
            {{- toYaml .Values.coordinator.resources | nindent 12 }}
          volumeMounts:
            {{- include "joyra.commonMounts" . | nindent 12 }}
            - name: journal
              mountPath: /var/lib/joyra
            - name: job
              mountPath: /etc/joyra/job
              readOnly: true
        {{- if .Values.job.submitOnStart }}
        # Submits the chart's job once the data is there (idempotent: a restart answers with
        # the job the first submit created), then idles.
        - name: submit
          {{- include "joyra.image" . | nindent 10 }}
          command: ["/bin/sh", "-c"]
          args:
            - >-
              set -e;
              {{- if .Values.data.generate.enabled }}
              until [ -f {{ .Values.data.generate.dir }}/.joyra-data-complete ]; do
              echo "waiting for the data Job to fill {{ .Values.data.generate.dir }}"; sleep 5; done;
              {{- end }}
              joyra job submit /etc/joyra/job/job.toml --namespace={{ .Values.namespace }}
              --connect={{ include "joyra.proto" . }}/127.0.0.1:{{ .Values.coordinator.port }} --timeout-ms=60000
              {{- if .Values.tls.enabled }} --zenoh-config={{ .Values.tls.mountPath }}/{{ .Values.tls.clientIdentity }}.json5 --user={{ .Values.tls.clientIdentity }}{{ end }};
              exec sleep infinity
          env:
            - name: RUST_LOG
              value: {{ .Values.logLevel | quote }}
          securityContext:
            {{- include "joyra.securityContext" . | nindent 12 }}
          resources:
            requests: { cpu: 10m, memory: 32Mi }
            limits: { cpu: 200m, memory: 128Mi }
          volumeMounts:
            {{- include "joyra.commonMounts" . | nindent 12 }}
            - name: job
              mountPath: /etc/joyra/job
              readOnly: true
        {{- end }}
      volumes:
        - name: job
          configMap:
            name: {{ include "joyra.fullname" . }}-job
        {{- include "joyra.commonVolumes" . | nindent 8 }}
  volumeClaimTemplates:
    - metadata:
        name: journal
      spec:
        accessModes: ["ReadWriteOnce"]
        {{- if .Values.coordinator.journal.storageClassName }}
        storageClassName: {{ .Values.coordinator.journal.storageClassName }}
        {{- end }}
        resources:
          requests:
            storage: {{ .Values.coordinator.journal.size }}
