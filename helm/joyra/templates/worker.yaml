# Workers: one pod per rank slot. The worker id is the pod name (joyra-worker-N, from the
# StatefulSet ordinal); the coordinator assigns ranks host-major from the ids it sees.
apiVersion: v1
kind: Service
metadata:
  name: {{ include "joyra.fullname" . }}-worker
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/instance: {{ .Release.Name }}
    app.kubernetes.io/component: worker
  ports:
    - name: zenoh
      port: {{ .Values.coordinator.port }}
      protocol: TCP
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
  replicas: {{ .Values.worker.replicas }}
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
    spec:
      containers:
        - name: worker
          image: "{{ .Values.image.repository }}:{{ .Values.image.tag }}"
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command: ["/bin/sh", "-c"]
          # The pod name (…-worker-N) is the worker id; N is the StatefulSet ordinal. Pods do not
          # share /dev/shm, so each pod is its own "host" for rank ordering (iceoryx2 levels).
          args:
            - >-
              exec joyra worker --id="${POD_NAME}" --host="${POD_NAME}"
              --mode={{ .Values.worker.mode }}
              {{- if eq .Values.worker.mode "peer" }} --listen=tcp/${POD_IP}:7448{{ end }}
              --connect={{ include "joyra.coordinatorEndpoint" . }}
              --namespace={{ .Values.namespace }}
              --runner={{ .Values.worker.runner }}
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: NODE_NAME
              valueFrom:
                fieldRef:
                  fieldPath: spec.nodeName
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
          resources:
            {{- toYaml .Values.worker.resources | nindent 12 }}
          volumeMounts:
            - name: dshm
              mountPath: /dev/shm
            - name: data
              mountPath: /data
      volumes:
        # iceoryx2 needs a /dev/shm large enough for its segments.
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: {{ .Values.worker.shm.sizeLimit }}
        {{- include "joyra.dataVolume" . | nindent 8 }}
