apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "joyra.fullname" . }}-job
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
data:
  job.toml: |
    {{- .Values.job.spec | nindent 4 }}
