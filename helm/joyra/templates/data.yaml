{{- if and .Values.data.claim.create (not .Values.data.existingClaim) }}
# The shared storage every pod mounts at /data: datasets, runs, checkpoints, policy exports.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: {{ include "joyra.fullname" . }}-data
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
  annotations:
    # Kept on `helm uninstall`: the checkpoints outlive the release.
    helm.sh/resource-policy: keep
spec:
  accessModes:
    {{- toYaml .Values.data.claim.accessModes | nindent 4 }}
  {{- if .Values.data.claim.storageClassName }}
  storageClassName: {{ .Values.data.claim.storageClassName }}
  {{- end }}
  resources:
    requests:
      storage: {{ .Values.data.claim.size }}
{{- end }}
{{- if .Values.data.generate.enabled }}
---
# Generates the job's data with the simulated world (`joyra data generate`, all four sources)
# into data.generate.dir on the claim, indexes it, then marks it complete; the submit
# container waits for the mark. A claim that holds the mark already is left as it is. One
# Job per release revision (a Job's template cannot change); finished ones go after a day.
apiVersion: batch/v1
kind: Job
metadata:
  name: {{ include "joyra.fullname" . }}-data-{{ .Release.Revision }}
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: data
spec:
  backoffLimit: 3
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        {{- include "joyra.labels" . | nindent 8 }}
        app.kubernetes.io/component: data
    spec:
      restartPolicy: OnFailure
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        {{- include "joyra.podSecurityContext" . | nindent 8 }}
      containers:
        - name: generate
          {{- include "joyra.image" . | nindent 10 }}
          command: ["/bin/sh", "-c"]
          {{- $g := .Values.data.generate }}
          args:
            - >-
              set -e;
              out={{ $g.dir }};
              if [ -f "$out/.joyra-data-complete" ]; then echo "$out is complete already"; exit 0; fi;
              rm -rf "$out.partial"; mkdir -p "$out.partial";
              for s in web human sim real; do
              joyra data generate --quiet --source "$s" --out "$out.partial/$s"
              --tasks={{ $g.tasks }} --setting={{ $g.setting }} --episodes={{ $g.episodes }}
              --seed={{ $g.seed }} --size={{ $g.size }}{{ if $g.wristCameras }} --wrist-cameras{{ end }};
              done;
              joyra data index "$out.partial";
              rm -rf "$out"; mv "$out.partial" "$out";
              touch "$out/.joyra-data-complete"
          env:
            - name: RUST_LOG
              value: {{ .Values.logLevel | quote }}
          securityContext:
            {{- include "joyra.securityContext" . | nindent 12 }}
          resources:
            {{- toYaml $g.resources | nindent 12 }}
          volumeMounts:
            {{- include "joyra.commonMounts" . | nindent 12 }}
      volumes:
        {{- include "joyra.commonVolumes" . | nindent 8 }}
{{- end }}
