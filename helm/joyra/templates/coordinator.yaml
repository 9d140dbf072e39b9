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
        checksum/job: {{ .Values.job.spec | sha256sum }}
    spec:
      containers:
        - name: coordinator
          image: "{{ .Values.image.repository }}:{{ .Values.image.tag }}"
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          args:
            - coordinator
            - --mode={{ .Values.coordinator.mode }}
            - --listen=tcp/0.0.0.0:{{ .Values.coordinator.port }}
            - --namespace={{ .Values.namespace }}
            - --state-dir=/var/lib/joyra
            - --replacement-grace-ms={{ .Values.coordinator.replacementGraceMs }}
            - --storage-root=/data
          ports:
            - name: zenoh
              containerPort: {{ .Values.coordinator.port }}
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          resources:
            {{- toYaml .Values.coordinator.resources | nindent 12 }}
          volumeMounts:
            - name: journal
              mountPath: /var/lib/joyra
            - name: job
              mountPath: /etc/joyra
              readOnly: true
            - name: data
              mountPath: /data
        {{- if .Values.job.submitOnStart }}
        - name: submit
          image: "{{ .Values.image.repository }}:{{ .Values.image.tag }}"
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command: ["/bin/sh", "-c"]
          args:
            - >-
              joyra job submit /etc/joyra/job.toml --namespace={{ .Values.namespace }}
              --connect=tcp/127.0.0.1:{{ .Values.coordinator.port }} --timeout-ms=60000
              && exec sleep infinity
          resources:
            requests: { cpu: 10m, memory: 32Mi }
            limits: { cpu: 100m, memory: 64Mi }
          volumeMounts:
            - name: job
              mountPath: /etc/joyra
              readOnly: true
            - name: data
              mountPath: /data
        {{- end }}
      volumes:
        - name: job
          configMap:
            name: {{ include "joyra.fullname" . }}-job
        {{- include "joyra.dataVolume" . | nindent 8 }}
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
